"""The run report: ``report.html`` (one self-contained file) and ``report.md``, from plain inputs.

Inputs are plain Python: tables of numbers, per-sample error records, loss curves, overlay pictures and
meshes. The evaluator and the trainer produce them; this module only lays them out:

* tables like the official StackFLOW README's (rows model / visible / optim; columns "HOI aligned" and
  "w/o aligned", each SMPL / Object; Chamfer in cm as mean ± std), see :func:`readme_table`;
* error histograms and a per-object table from the per-sample records;
* loss curves, one panel per term (:func:`curves_from_jsonl` reads a trainer's ``log.jsonl``);
* overlays (best / median / worst, see :func:`pick_best_median_worst` and
  :func:`train.report.viewer.overlay_panel`);
* meshes as PLY and GLB beside the report and in an interactive three.js view inlined in the page.

PNGs are written beside the report (``report.md`` links them) and embedded in ``report.html`` as data
URIs, so the HTML opens offline from anywhere. Every file is written atomically.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hoi.io.atomic import atomic_write_bytes, atomic_write_text
from train.report.viewer import Mesh, overlay_meshes, overlay_panel, side_view, three_viewer_html, to_trimesh

__all__ = [
    "METRICS",
    "ReportTable",
    "curves_from_jsonl",
    "encode_png",
    "filter_visible",
    "format_cell",
    "mean_std",
    "object_table",
    "overlay_meshes",
    "overlay_panel",
    "pick_best_median_worst",
    "readme_table",
    "side_view",
    "table_md",
    "write_report",
]

# Per-sample metric keys (HOI-aligned and unaligned Chamfer, cm) and their labels.
METRICS = {
    "body_cm_aligned": "SMPL, HOI aligned",
    "object_cm_aligned": "Object, HOI aligned",
    "body_cm": "SMPL, w/o aligned",
    "object_cm": "Object, w/o aligned",
}
README_COLUMNS = (
    "model",
    "visible",
    "optim",
    ("HOI aligned", "SMPL"),
    ("HOI aligned", "Object"),
    ("w/o aligned", "SMPL"),
    ("w/o aligned", "Object"),
)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class ReportTable:
    """One table. ``columns``: a header per column, a string or a (group, name) pair; neighbouring pairs
    with the same group share a spanning header. ``rows``: cells, each a string, a number, a bool (√/×),
    None (–) or a (mean, std) pair (``4.72 ± 2.04``)."""

    title: str
    columns: Sequence[str | tuple[str, str]]
    rows: Sequence[Sequence[Any]]
    caption: str = ""

    def __post_init__(self):
        for i, row in enumerate(self.rows):
            if len(row) != len(self.columns):
                raise ValueError(
                    f"table {self.title!r}: row {i} has {len(row)} cells for {len(self.columns)} columns"
                )


def mean_std(values) -> tuple[float, float]:
    """(mean, population std) of the finite values; (nan, nan) when there are none."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return math.nan, math.nan
    return float(v.mean()), float(v.std())


def format_cell(cell: Any, digits: int = 2) -> str:
    """How a table cell is written (the same in HTML and Markdown)."""
    if cell is None:
        return "–"
    if isinstance(cell, bool | np.bool_):
        return "√" if cell else "×"
    if (
        isinstance(cell, tuple)
        and len(cell) == 2
        and all(isinstance(x, int | float | np.number) for x in cell)
    ):
        mean, std = cell
        return "–" if not math.isfinite(mean) else f"{mean:.{digits}f} ± {std:.{digits}f}"
    if isinstance(cell, float | np.floating):
        return "–" if not math.isfinite(cell) else f"{cell:.{digits}f}"
    return str(cell)


def readme_table(
    title: str, rows: Sequence[tuple[str, str, bool, Sequence[Mapping[str, Any]]]], caption: str = ""
) -> ReportTable:
    """A table laid out like the StackFLOW README's: one row per (model, visible, optim, samples).

    ``samples`` are the per-sample records of that row (already filtered by visibility, see
    :func:`filter_visible`); each cell is the mean ± std over them of one metric of :data:`METRICS`, cm.
    """
    body = [
        [model, visible, optim, *(mean_std(s.get(k) for s in samples) for k in METRICS)]
        for model, visible, optim, samples in rows
    ]
    return ReportTable(title, README_COLUMNS, body, caption or "Chamfer distance, cm, mean ± std.")


def filter_visible(samples: Sequence[Mapping[str, Any]], threshold: float) -> list[Mapping[str, Any]]:
    """The samples with ``visible_ratio ≥ threshold`` (the README's "visible > 0.3" rows): the official
    evaluation drops frames whose ratio is below 0.3 (docs/method.md §8), and NaN, so a ratio of exactly 0.3 stays."""
    return [s for s in samples if float(s["visible_ratio"]) >= threshold]


def object_table(samples: Sequence[Mapping[str, Any]]) -> ReportTable:
    """Per-object mean ± std of each metric, with the sample count."""
    names = sorted({str(s["object"]) for s in samples})
    rows = []
    for name in names:
        group = [s for s in samples if str(s["object"]) == name]
        rows.append([name, len(group), *(mean_std(s.get(k) for s in group) for k in METRICS)])
    columns = ["object", "samples", *(tuple(label.split(", ")[::-1]) for label in METRICS.values())]
    return ReportTable("Per object", columns, rows, "Chamfer distance, cm, mean ± std.")


def pick_best_median_worst(
    samples: Sequence[Mapping[str, Any]], key: str = "object_cm_aligned"
) -> list[tuple[str, Mapping[str, Any]]]:
    """[("best", s), ("median", s), ("worst", s)] by ``key`` (lower is better); ties keep input order."""
    ranked = sorted((s for s in samples if math.isfinite(float(s[key]))), key=lambda s: float(s[key]))
    if not ranked:
        raise ValueError(f"no sample has a finite {key!r}")
    return [("best", ranked[0]), ("median", ranked[(len(ranked) - 1) // 2]), ("worst", ranked[-1])]


# Bookkeeping fields of a trainer record: numbers, but not curves anyone reads as a loss.
_NOT_CURVES = frozenset({"step", "epoch", "batch", "time", "world_size", "eta_s"})


def curves_from_jsonl(path: str | Path, *, raw: bool = False) -> dict[str, list[tuple[float, float]]]:
    """Loss curves from a trainer's ``log.jsonl`` (:class:`train.fit.trainer.Trainer` writes one JSON object per
    line: ``{"kind": "train", "step", "losses": {term: value}, "lr", "grad_norm", …}``, and ``{"kind": "val",
    "step", "metrics": {"val/term": value}}``).

    Returns {term: [(step, value), ...]}: the weighted terms of ``losses`` (and their ``raw/`` values when
    ``raw``), the validation ``metrics`` as they are named, and ``lr`` and ``grad_norm``. A record without
    those dicts gives its numeric top-level fields but the bookkeeping ones (step, epoch, batch, time, …).
    Lines without a ``step`` are skipped. A malformed line raises ValueError naming file:line.
    """
    path = Path(path)
    curves: dict[str, list[tuple[float, float]]] = {}
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{number}: not JSON ({err.msg})") from None
        if not isinstance(record, dict):
            raise ValueError(f"{path}:{number}: expected a JSON object, got {type(record).__name__}")
        if "step" not in record:
            continue
        step = record["step"]
        if isinstance(step, bool) or not isinstance(step, int | float):
            raise ValueError(f"{path}:{number}: field 'step' must be a number, got {step!r}")
        nested = {k: record[k] for k in ("losses", "metrics") if isinstance(record.get(k), dict)}
        values = {k: v for part in nested.values() for k, v in part.items()}
        if nested:
            values.update({k: record[k] for k in ("lr", "grad_norm") if k in record})
        else:
            values = {k: v for k, v in record.items() if k not in _NOT_CURVES}
        for term, value in values.items():
            if not raw and term.startswith("raw/"):
                continue
            if isinstance(value, int | float) and not isinstance(value, bool):
                curves.setdefault(term, []).append((float(step), float(value)))
    return curves


# ----------------------------------------------------------------------------------------------------------
# Figures (matplotlib, Agg)


def _pyplot():
    import matplotlib  # lazy: matplotlib takes seconds to import; only the report's plots need it

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt  # lazy: matplotlib takes seconds to import; only the report's plots need it

    return plt


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    _pyplot().close(fig)
    return buf.getvalue()


def _histograms(samples: Sequence[Mapping[str, Any]]) -> bytes | None:
    keys = [k for k in METRICS if any(k in s for s in samples)]
    if not keys:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.0), squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        v = np.asarray([float(s[key]) for s in samples if key in s], dtype=np.float64)
        v = v[np.isfinite(v)]
        ax.hist(v, bins=min(30, max(5, len(v) // 3)), color="#4477aa", edgecolor="white")
        if len(v):
            ax.axvline(v.mean(), color="#cc3311", lw=1.5, label=f"mean {v.mean():.2f}")
            ax.legend(fontsize=8)
        ax.set_title(METRICS[key], fontsize=10)
        ax.set_xlabel("Chamfer, cm")
    axes[0][0].set_ylabel("samples")
    fig.tight_layout()
    return _png(fig)


Curves = Mapping[str, Sequence[tuple[float, float]]]


def _series(curves: Curves | Mapping[str, Curves]) -> dict[str, Curves]:
    """{run label: {term: points}}: one run's curves come as {term: points}, several as {label: {term: …}}."""
    if curves and all(isinstance(v, Mapping) for v in curves.values()):
        return dict(curves)  # type: ignore[arg-type]
    return {"": curves}  # type: ignore[dict-item]


def _curve_figure(curves: Curves | Mapping[str, Curves]) -> bytes | None:
    runs = _series(curves)
    terms = list(dict.fromkeys(t for run in runs.values() for t in run if len(run[t])))
    if not terms:
        return None
    plt = _pyplot()
    cols = min(3, len(terms))
    rows = math.ceil(len(terms) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 2.8 * rows), squeeze=False)
    for ax in axes.flat[len(terms) :]:
        ax.axis("off")
    colours = ("#4477aa", "#ee6677", "#228833", "#ccbb44")
    for ax, term in zip(axes.flat, terms, strict=False):
        finite = []
        for (label, run), colour in zip(runs.items(), colours * len(runs), strict=False):
            if not run.get(term):
                continue
            step, value = np.asarray(run[term], dtype=np.float64).reshape(-1, 2).T
            ax.plot(step, value, lw=1.2, color=colour, label=label or None)
            finite.extend(value[np.isfinite(value)])
        # Losses spanning decades read better on a log axis; only possible when all are positive.
        if finite and min(finite) > 0 and max(finite) / min(finite) > 50:
            ax.set_yscale("log")
        ax.set_title(term, fontsize=10)
        ax.set_xlabel("step")
        if len(runs) > 1:
            ax.legend(fontsize=7)
    fig.tight_layout()
    return _png(fig)


def encode_png(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB → PNG bytes."""

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"overlay image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise RuntimeError("cv2.imencode failed on an overlay image")
    return buf.tobytes()


# ----------------------------------------------------------------------------------------------------------
# Layout


def _header_rows(columns: Sequence[str | tuple[str, str]]) -> tuple[list[tuple[str, int, int]], list[str]]:
    """HTML: first header row as (text, colspan, rowspan) and the second row's names."""
    top, sub = [], []
    i = 0
    while i < len(columns):
        col = columns[i]
        if isinstance(col, tuple):
            j = i
            while j < len(columns) and isinstance(columns[j], tuple) and columns[j][0] == col[0]:
                sub.append(columns[j][1])
                j += 1
            top.append((col[0], j - i, 1))
            i = j
        else:
            top.append((col, 1, 2))
            i += 1
    return top, sub


def _table_html(table: ReportTable) -> str:
    esc = html.escape
    top, sub = _header_rows(table.columns)
    two = bool(sub)
    head = "".join(f'<th colspan="{c}" rowspan="{r if two else 1}">{esc(t)}</th>' for t, c, r in top)
    head = f"<tr>{head}</tr>" + (f"<tr>{''.join(f'<th>{esc(s)}</th>' for s in sub)}</tr>" if two else "")
    body = "".join(
        "<tr>" + "".join(f"<td>{esc(format_cell(c))}</td>" for c in row) + "</tr>" for row in table.rows
    )
    caption = f"<p class='caption'>{esc(table.caption)}</p>" if table.caption else ""
    return (
        f"<h3>{esc(table.title)}</h3>\n<table><thead>{head}</thead><tbody>{body}</tbody></table>{caption}\n"
    )


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def table_md(table: ReportTable) -> str:
    """A :class:`ReportTable` as a Markdown section (title, table, caption)."""
    names = [" ".join(c) if isinstance(c, tuple) else c for c in table.columns]
    lines = [f"### {table.title}", "", "| " + " | ".join(_md_cell(n) for n in names) + " |"]
    lines.append("|" + "---|" * len(names))
    lines += ["| " + " | ".join(_md_cell(format_cell(c)) for c in row) + " |" for row in table.rows]
    if table.caption:
        lines += ["", table.caption]
    return "\n".join(lines) + "\n"


_CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1200px;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.5em 0}th,td{border:1px solid #ccc;padding:.25em .6em;text-align:center}
th{background:#f0f0f0}img{max-width:100%;height:auto;border:1px solid #ddd}.caption{color:#555;font-size:.9em}
figure{display:inline-block;margin:.5em}figcaption{text-align:center;color:#444}
.viewer3d canvas{display:block;border:1px solid #ddd;max-width:100%}
"""


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _check_name(name: str, what: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"{what} name {name!r} is not a plain file name (letters, digits, _ . -)")
    return name


@dataclass
class _Page:
    """HTML and Markdown built side by side, so the two say the same."""

    html: list[str] = field(default_factory=list)
    md: list[str] = field(default_factory=list)

    def section(self, title: str) -> None:
        self.html.append(f"<h2>{html.escape(title)}</h2>\n")
        self.md.append(f"## {title}\n")

    def figure(self, out_dir: Path, file: str, png: bytes, caption: str) -> None:
        atomic_write_bytes(out_dir / file, png)
        cap = html.escape(caption)
        self.html.append(
            f'<figure><img src="{_data_uri(png)}" alt="{cap}"><figcaption>{cap}</figcaption></figure>\n'
        )
        self.md.append(f"![{caption}]({file})\n")


def _note_paragraphs(notes: str | Sequence[str] | None) -> list[str]:
    if notes is None:
        return []
    return [notes] if isinstance(notes, str) else [str(n) for n in notes]


def write_report(
    out_dir: str | Path,
    *,
    title: str,
    tables: Sequence[ReportTable],
    samples: Sequence[Mapping[str, Any]],
    curves: Curves | Mapping[str, Curves] | None = None,
    overlays: Sequence[Mapping[str, Any]] | None = None,
    meshes: Mapping[str, Mesh] | None = None,
    notes: str | Sequence[str] | None = None,
) -> tuple[Path, Path]:
    """Write ``report.html``, ``report.md`` and their PNG / PLY / GLB files into ``out_dir``.

    ``samples``: per-sample dicts with ``sample_id``, ``object``, ``visible_ratio`` and the Chamfer metrics
    of :data:`METRICS` (cm); ``curves``: {term: [(step, value)]}, or {run label: {term: …}} to overlay several
    runs; ``overlays``: [{"label", "image" (H, W, 3)
    uint8 RGB}]; ``meshes``: {name: (vertices (V, 3), faces (F, 3), rgb)}; ``notes``: paragraphs shown under
    the title (a summary). Returns (html path, md path).
    """
    # Check what can be checked before anything is written, so bad input leaves nothing behind.
    mesh_files = {_check_name(name, "mesh"): to_trimesh(mesh, name) for name, mesh in (meshes or {}).items()}
    overlay_pngs = [encode_png(item["image"]) for item in overlays or []]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    page = _Page()
    for text in _note_paragraphs(notes):
        page.html.append(f"<p>{html.escape(text)}</p>\n")
        page.md.append(text + "\n")

    if tables:
        page.section("Results")
        for table in tables:
            page.html.append(_table_html(table))
            page.md.append(table_md(table))

    if samples:
        page.section(f"Errors over {len(samples)} samples")
        if any("object" in s for s in samples):
            per_object = object_table(samples)
            page.html.append(_table_html(per_object))
            page.md.append(table_md(per_object))
        png = _histograms(samples)
        if png is not None:
            page.figure(out, "errors_hist.png", png, "Chamfer distance per sample")

    if curves:
        png = _curve_figure(curves)
        if png is not None:
            page.section("Training curves")
            page.figure(out, "loss_curves.png", png, "Loss per term")

    names = []
    if overlays:
        page.section("Reconstructions")
        for i, item in enumerate(overlays):
            label = str(item["label"])
            slug = re.sub(r"[^A-Za-z0-9_-]+", "_", label).strip("_") or "overlay"
            names.append(f"overlay_{i:02d}_{slug}.png")
            page.figure(out, names[-1], overlay_pngs[i], label)
    # Overlays are named by their sample and error: a rewritten report leaves none of an earlier one behind.
    for stale in set(out.glob("overlay_[0-9][0-9]_*.png")) - {out / n for n in names}:
        stale.unlink()

    if meshes:
        _mesh_section(page, out, mesh_files, meshes)
    return _write_pages(out, title, page)


def _mesh_section(page: _Page, out: Path, mesh_files: Mapping[str, Any], meshes: Mapping[str, Mesh]) -> None:
    """The "Meshes" section: each mesh as PLY and GLB files, their links and the interactive viewer."""
    page.section("Meshes")
    links_html, links_md = [], []
    for name, tm in mesh_files.items():
        for ext in ("ply", "glb"):
            atomic_write_bytes(out / f"{name}.{ext}", tm.export(file_type=ext))
        links_html.append(f'{html.escape(name)}: <a href="{name}.ply">PLY</a> · <a href="{name}.glb">GLB</a>')
        links_md.append(f"- {name}: [PLY]({name}.ply) · [GLB]({name}.glb)")
    page.html.append("<p>" + "<br>".join(links_html) + "</p>\n")
    page.html.append(three_viewer_html(dict(meshes)))
    page.md.append("\n".join(links_md) + "\n\nThe interactive 3D view is in report.html.\n")


def _write_pages(out: Path, title: str, page: _Page) -> tuple[Path, Path]:
    """Write the collected page as ``report.md`` and ``report.html``; returns (html path, md path)."""
    esc_title = html.escape(title)
    document = (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{esc_title}</title>'
        f"<style>{_CSS}</style></head>\n<body>\n<h1>{esc_title}</h1>\n"
        + "".join(page.html)
        + "</body></html>\n"
    )
    html_path, md_path = out / "report.html", out / "report.md"
    atomic_write_text(md_path, f"# {title}\n\n" + "\n".join(page.md))
    atomic_write_text(html_path, document)
    return html_path, md_path
