"""The evaluation folder's files: one ``samples.jsonl`` row per sample (appended; a torn last line is dropped
on resume), ``summary.json`` with its README-style tables, and the per-sample meshes' names.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from train.eval.keypoints import VISIBLE_BINS, detector_report

__all__ = [
    "MESH_DIR",
    "SAMPLES_FILE",
    "SUMMARY_FILE",
    "append_row",
    "format_summary",
    "mesh_file",
    "read_rows",
    "summarise",
    "truncate_torn_tail",
]

SAMPLES_FILE = "samples.jsonl"


SUMMARY_FILE = "summary.json"


MESH_DIR = "meshes"  # per-sample predicted meshes (final stage), for the report's overlays


def read_rows(path: Path) -> dict[str, dict]:
    """``samples.jsonl`` rows by sample id; a torn last line (a killed run) is dropped, a bad line elsewhere
    raises ValueError naming ``file:line``."""
    done: dict[str, dict] = {}
    if not path.is_file():
        return done
    lines = path.read_text(encoding="utf-8").splitlines()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if number == len(lines):
                break
            raise ValueError(f"{path}:{number}: not a JSON line") from None
        done[row["sample_id"]] = row
    return done


def append_row(path: Path, row: dict) -> None:
    with path.open("a", encoding="utf-8") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def truncate_torn_tail(path: Path) -> None:
    """Cut a torn last line (a run killed mid-append) so that the next append starts a line. One
    truncate call: rewriting the file instead would lose every row if this run were killed meanwhile."""
    if path.is_file():
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            os.truncate(path, data.rfind(b"\n") + 1)


def mesh_file(mesh_dir: Path, sample_id: str) -> Path:
    """``meshes/<sample id with / as __>.npz``: one sample's predicted meshes (see :func:`_save_meshes`)."""
    return Path(mesh_dir) / (sample_id.replace("/", "__") + ".npz")


def _stats(values: list[float]) -> dict:
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std()), "n": int(a.size)}


def _table(rows: list[dict]) -> dict:
    out: dict = {}
    for stage in ("init", "post"):
        if not rows or stage not in rows[0]:
            continue
        out[stage] = {
            align: {part: _stats([r[stage][align][part] for r in rows]) for part in ("human", "object")}
            for align in ("hoi", "none")
        }
    return out


def summarise(rows: list[dict], visible_threshold: float = 0.3) -> dict:
    """mean ± std (cm) for all rows and those with visible ratio > threshold, overall and per object."""
    by_object: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_object[r["object"]].append(r)
    visible = [r for r in rows if r["visible_ratio"] > visible_threshold]
    sec = {k: _stats([r["seconds"][k] for r in rows]) for k in ("inference", "postopt", "silhouette")}
    summary = {
        "samples": len(rows),
        "all": _table(rows),
        f"visible>{visible_threshold:g}": _table(visible),
        "per_object": {name: _table(rs) for name, rs in sorted(by_object.items())},
        "seconds_per_image": {k: v["mean"] for k, v in sec.items()},
    }
    detected = [r for r in rows if "keypoint_detector" in r]  # keypoints: detect on a set with a GT
    if detected:
        summary["keypoint_detector"] = detector_report(
            [r["keypoint_detector"] for r in detected], [r["visible_ratio"] for r in detected]
        )
    return summary


def format_summary(summary: dict) -> str:
    """The summary as the official README lays it out: SMPL / object Chamfer (cm, mean ± std), HOI-aligned
    and without alignment, for all samples and for visible ratio > the threshold (0.3), at the network mode and after
    post-optimisation; then seconds per image, the terms, and the detected keypoints' error where reported."""

    def cell(stats: dict) -> str:
        return f"{stats['mean']:6.2f} ± {stats['std']:5.2f}" if stats.get("n") else "      –       "

    lines = [
        f"{'visible':<12}{'stage':<7}{'HOI aligned SMPL':>18}{'object':>16}{'w/o aligned SMPL':>20}{'object':>16}"
    ]
    subsets = ["all", *(k for k in summary if k.startswith("visible>"))]  # the threshold is a setting
    for subset in subsets:
        for stage in ("init", "post"):
            block = summary.get(subset, {}).get(stage)
            if not block:
                continue
            hoi, raw = block["hoi"], block["none"]
            name = "optim" if stage == "post" else "mode"
            lines.append(
                f"{subset:<12}{name:<7}{cell(hoi['human']):>18}{cell(hoi['object']):>16}"
                f"{cell(raw['human']):>20}{cell(raw['object']):>16}"
            )
    sec = summary.get("seconds_per_image", {})
    lines.append("seconds per image: " + ", ".join(f"{k} {v:.3g}" for k, v in sec.items()))
    if "postopt_terms" in summary:
        lines.append(_terms_line(summary))
    if "keypoint_detector" in summary:
        lines.append(_detector_line(summary["keypoint_detector"]))
    missing = summary.get("missing") or {}
    if missing.get("count"):
        first = next(iter(missing["samples"].items()))
        lines.append(
            f"not evaluated: {missing['count']} samples lack a file (listed in summary.json), e.g. {first[0]}: {first[1]}"
        )
    return "\n".join(lines)


def _detector_line(report: dict) -> str:
    """The detected keypoints' error against the GT BODY_25, overall and by the object's visible ratio."""

    def px(stats: dict) -> str:
        if not stats["joints"]:
            return "no joint with a GT"
        error = "–" if stats["median_px"] is None else f"{stats['median_px']:.1f} / {stats['p90_px']:.1f} px"
        return f"{error}, {100 * stats['miss_rate']:.1f} %"

    bins = report.get("by_visible_ratio", {})
    by = "".join(
        f"; visible {name}: {px(bins[name])}" for name in VISIBLE_BINS if bins.get(name, {}).get("joints")
    )
    return f"keypoint detector vs GT, {report['joints']} joints (median / p90, missed): {px(report)}{by}"


def _terms_line(summary: dict) -> str:
    """Which post-optimisation terms ran, from which observations, and which were left out."""
    if summary.get("recipe") == "none":
        return "post-optimisation: none (the network mode)"
    ran = ", ".join(summary["postopt_terms"]) or "none"
    without = summary.get("without") or []
    left = f"; without {', '.join(without)}" if without else ""
    detected = ", detected keypoints" if summary.get("keypoints") == "detect" else ""
    return f"post-optimisation terms: {ran} ({summary.get('observations', '?')} observations{detected}{left})"
