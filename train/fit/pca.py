"""``invoke pca``: per-object latent spaces from a data source's training instances, with the held-out
reconstruction error (the official ``extract_pca.py`` step and the error it prints).

* The space is fitted by :func:`hoi.latent_build.build_latent_space` on the **training** instances only.
* The split is the trainer's (:mod:`train.data.sources`): ``DIR/split.json`` when present, else a per-instance
  coin from (``seed``, instance id) with probability ``test_fraction`` of being held out. With the same
  ``seed`` and ``test_fraction`` as the train config's ``data:`` section, the latent space never sees
  an instance the trainer holds out.
* Held-out error per object, on its first ``test_per_object`` held-out instances in id order (200 in the
  official code): encode then decode their offsets ``x = D y`` and report

  - ``heldout_mean_abs_mm``: mean ``|x − x̂|`` over every offset coordinate, millimetres (the official
    figure). L1 has no Gram form, so the residual offsets are built ``batch`` instances at a time;
  - ``heldout_sq_l2``: mean over instances of ``Σ_ij ‖d_ij − d̂_ij‖²`` (m², the paper's eq. 4), in the
    factored form ``rᵀ G r`` (:func:`hoi.offsets.offset_loss`), never materialised;
  - ``heldout_rms_mm``: ``√(sq_l2 / (m·n))``, the RMS length of an offset's error, millimetres;
  - ``heldout_explained``: ``1 − sq_l2 / (the same error when decoding to the mean)``.

The report is written next to the latent file (``latent.safetensors`` → ``latent.report.json``) and
:func:`format_table` prints it.

``behave:ROOT`` and ``intercap:ROOT`` are read from their fits alone (:func:`train.data.sources.frame_instances`:
one instance per frame, the official split files, the training sources' body models and female-BEHAVE betas),
so they need neither images nor masks. The official step fits on its annotation lists, which hold every camera
view of a frame (the offsets are camera-independent, so views are duplicates), shuffles them with Python's
``random`` at seed 7 and keeps at most 30,000; here each frame counts once and ``build.max_instances`` (30,000)
caps the frames, drawn by ``build.anchors.seed``. Frames whose offsets are not finite are dropped, where the
official step puts another instance in their place.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import torch

from hoi.body import build_body_model
from hoi.config import Check, PositiveInt, Seed, config_to_dict
from hoi.datasets.suite import SuiteDataset
from hoi.instance import HOIInstance, default_gender
from hoi.io.atomic import atomic_write_json
from hoi.latent import LatentSpace
from hoi.latent_build import LatentBuildConfig, anchors_of, build_latent_space
from hoi.objects import load_object_mesh
from hoi.offsets import materialise_offsets, offset_loss, stack_anchors
from hoi.templates import TemplateLibrary
from train.data.sample import suite_split
from train.data.sources import frame_instances

__all__ = [
    "PcaConfig",
    "format_table",
    "heldout_errors",
    "read_instances",
    "run_pca",
    "split_ids",
]

KINDS = ("suite", "behave", "intercap")
DEFAULT_REAL_OUT = Path("out/pca")  # behave: / intercap: latent files: <kind>.safetensors here


@dataclass(frozen=True)
class PcaConfig:
    """``invoke pca``: the data source, the split, the body model and the build settings."""

    # The source as kind:PATH: suite:DIR (a dataset written by `invoke render`), behave:ROOT or intercap:ROOT
    # (the release downloads; the official splits: BEHAVE's split.json, StackFLOW's intercap_split.json).
    data: str = "suite:out/render"
    # latent file (.safetensors); default DIR/latent.safetensors for suite:, out/pca/<kind>.safetensors else
    out: Path | None = None
    # anny | smplh | smplx: the body model the instances were made with (behave: smplh, intercap: smplx)
    body: str = "anny"
    body_model_dir: Path | None = None  # folder with the SMPL-H / SMPL-X .npz model files
    # behave: the female subjects' betas, refit to the male SMPL-H as training does (male_refit) or as fitted
    behave_gender: Literal["male_refit", "fit_betas"] = "male_refit"
    behave_refit_cache: Path | None = None  # behave: the refit cache (default ROOT/smplh_betas_male.npz)
    intercap_split: Path | None = None  # intercap: StackFLOW's split file (default ROOT/intercap_split.json)
    templates: Path | None = None  # folder of <name>.ply overriding the dataset's recorded templates
    test_fraction: Annotated[float, Check(lambda f: 0 <= f < 1, "in [0, 1)")] = 0.1  # held out w/o split.json
    seed: Seed = 7  # split seed: use the train config's data.seed so both see the same split
    test_per_object: PositiveInt = 200  # held-out instances per object in the error (official: 200)
    batch: PositiveInt = 16  # held-out instances per dense chunk of the mean-|x − x̂| error
    build: LatentBuildConfig = field(default_factory=LatentBuildConfig)


# --- reading and splitting --------------------------------------------------------------------------------


def _parse(spec: str) -> tuple[str, Path]:
    kind, sep, path = spec.partition(":")
    if not sep or kind not in KINDS or not path:
        raise ValueError(
            f"data: {spec!r} is not supported; give suite:DIR (a dataset written by `invoke render`), "
            "behave:ROOT or intercap:ROOT"
        )
    return kind, Path(path).expanduser()


def read_instances(root: Path) -> dict[str, HOIInstance]:
    """``{instance id: world-frame instance}`` of the finished instances of a suite dataset."""

    ds = SuiteDataset(root)
    return {key: ds.instance(key) for key in ds.instance_ids()}


def split_ids(root: Path, ids: list[str], *, seed: int, test_fraction: float) -> tuple[list, list, str]:
    """(train ids, held-out ids, how) by the trainer's rule (:mod:`train.data.sources`), both sorted."""

    train, _ = suite_split(root, ids, "train", seed, test_fraction)
    test, note = suite_split(root, ids, "test", seed, test_fraction)
    known = set(ids)
    train, test = train & known, test & known
    if train & test:
        raise ValueError(f"{root / 'split.json'}: {len(train & test)} instance(s) are in both train and test")
    return sorted(train), sorted(test), note


def _split_instances(cfg: PcaConfig, kind: str, root: Path, body):
    """(instances by id, train ids, held-out ids, how they were split, the source's templates)."""
    if kind == "suite":
        insts = read_instances(root)
        if not insts:
            raise ValueError(f"data: {root} has no finished instances; render some first")
        train_ids, test_ids, how = split_ids(
            root, sorted(insts), seed=cfg.seed, test_fraction=cfg.test_fraction
        )
        if not train_ids:
            raise ValueError(
                f"data: {root}: no training instances after the split ({how}); lower test_fraction"
            )
        return insts, train_ids, test_ids, how, TemplateLibrary.load(root)
    kw = dict(body=body, intercap_split=cfg.intercap_split, behave_gender=cfg.behave_gender,
              refit_cache=cfg.behave_refit_cache)  # fmt: skip
    train, test = (frame_instances(cfg.data, split, **kw) for split in ("train", "test"))
    if not train.instances:
        raise ValueError(f"data: {cfg.data}: the training split has no frame with both fits")
    clash = set(train.instances) & set(test.instances)
    if clash:
        raise ValueError(f"data: {cfg.data}: {len(clash)} frame(s) are in both the train and the test split")
    insts = {**train.instances, **test.instances}
    how = (
        "; ".join(train.notes)
        + f"; one instance per frame ({len(train.instances)} train, {len(test.instances)} test)"
    )
    return insts, sorted(train.instances), sorted(test.instances), how, train.templates


def _templates(cfg: PcaConfig, recorded, names: list[str]) -> dict:
    if cfg.templates is not None:
        if not Path(cfg.templates).is_dir():
            raise ValueError(
                f"templates: {cfg.templates} is not a folder; give a folder of <object>.ply files"
            )
        return {n: load_object_mesh(Path(cfg.templates) / f"{n}.ply", name=n) for n in names}
    return recorded.subset(names)


def _latent_path(cfg: PcaConfig, kind: str, root: Path) -> Path:
    default = root / "latent.safetensors" if kind == "suite" else DEFAULT_REAL_OUT / f"{kind}.safetensors"
    out = Path(cfg.out) if cfg.out is not None else default
    if out.is_dir() or out.suffix != ".safetensors":
        raise ValueError(f"out: {out} must be a .safetensors file name")
    return out


# --- the held-out error -------------------------------------------------------------------------------------


def heldout_errors(
    space: LatentSpace, h: torch.Tensor, o: torch.Tensor, label: int, *, batch: int = 16
) -> dict:
    """Reconstruction errors of h (B, m, 3), o (B, n, 3) (pelvis frame, metres) through object ``label``.

    Returns the figures of the module docstring (B ≥ 1); float64 throughout.
    """
    h, o = h.double(), o.double()
    m, n = space.m, o.shape[1]
    labels = torch.full((h.shape[0],), label, dtype=torch.long)
    y = stack_anchors(h, o)
    y_hat = space.decode(space.encode(h, o, labels), labels)
    sq = offset_loss(y, y_hat, m)  # (B,) Σ_ij ‖d_ij − d̂_ij‖², factored
    sq_mean = offset_loss(y, space.mean[labels].double(), m)  # the same, decoding every γ to 0
    abs_sum = sum(
        float(materialise_offsets(y[s : s + batch] - y_hat[s : s + batch], m).abs().sum())
        for s in range(0, len(y), batch)
    )
    mean_sq = float(sq.mean())
    return {
        "heldout_mean_abs_mm": 1000.0 * abs_sum / (len(y) * m * n * 3),
        "heldout_sq_l2": mean_sq,
        "heldout_rms_mm": 1000.0 * (mean_sq / (m * n)) ** 0.5,
        "heldout_explained": 1.0 - mean_sq / max(float(sq_mean.mean()), 1e-300),
    }


# --- the step ----------------------------------------------------------------------------------------------------


def _check_k(fit: dict[str, dict], k: int, root: Path) -> None:
    """Refuse a space in which an object has k = 0 (one training instance): its offsets would be one fixed
    mean, and the model trained on it could not place that object by anything it sees."""
    flat = sorted(name for name, row in fit.items() if row["k"] == 0)
    if flat:
        raise ValueError(
            f"data: {root}: {flat} {'has' if len(flat) == 1 else 'have'} one training instance each, so "
            f"{'its' if len(flat) == 1 else 'their'} latent space would have k = 0 (one fixed mean); render "
            f"more instances of {'it' if len(flat) == 1 else 'them'} (k = {k} needs {k + 1})"
        )


def run_pca(cfg: PcaConfig) -> dict:
    """Fit on the training instances, save the latent space, measure the held-out error; returns the report
    (also written as JSON next to the latent file)."""

    kind, root = _parse(cfg.data)
    out = _latent_path(cfg, kind, root)
    need = {"behave": "smplh", "intercap": "smplx"}.get(kind)
    if need is not None and cfg.body != need:
        raise ValueError(
            f"body: {kind}: instances are {need.upper().replace('SMPL', 'SMPL-')} fits, the body is {cfg.body!r}; "
            f"give --body {need} --body-model-dir DIR (the folder with the {need.upper()}_*.npz files)"
        )
    body = build_body_model(cfg.body, model_dir=cfg.body_model_dir, gender=default_gender(cfg.body))
    insts, train_ids, test_ids, how, recorded = _split_instances(cfg, kind, root, body)
    train = [insts[k] for k in train_ids]
    names = sorted({i.object_name for i in train})
    templates = _templates(cfg, recorded, names)
    space, fit = build_latent_space(train, body, templates, cfg.build)
    _check_k(fit, cfg.build.k, root)
    out.parent.mkdir(parents=True, exist_ok=True)
    space.save(out)

    objects = {}
    for name in sorted({i.object_name for i in insts.values()}):
        held = [insts[k] for k in test_ids if insts[k].object_name == name][: cfg.test_per_object]
        row = {"train": sum(i.object_name == name for i in train), "test": len(held)}
        if name in space.object_names:
            row |= {"k": fit[name]["k"], "explained_variance": fit[name]["explained_variance"]}
        if held and name in space.object_names:
            label = space.label(name)
            q = space.object_anchors[label].numpy()
            h, o = anchors_of(body, held, space.body_anchor_indices.numpy(), q, batch=cfg.build.batch)
            row |= heldout_errors(space, h, o, label, batch=cfg.batch)
        objects[name] = row
    report = {
        "data": cfg.data,
        "latent": str(out),
        "split": how,
        "anchors": {"m": space.m, "n": space.n},
        "objects": objects,
        "train_ids": train_ids,
        "test_ids": test_ids,
        "config": config_to_dict(cfg),
    }
    report_path = out.with_suffix(".report.json")
    atomic_write_json(report_path, report)
    return report | {"report": str(report_path)}


def format_table(report: dict) -> str:
    """The per-object table ``invoke pca`` prints."""
    cols = (
        "train",
        "test",
        "k",
        "heldout_mean_abs_mm",
        "heldout_rms_mm",
        "heldout_sq_l2",
        "heldout_explained",
    )
    heads = ("train", "test", "k", "|x−x̂| mm", "rms mm", "sq-L2 m²", "explained")
    lines = [f"{'object':<14}" + "".join(f"{h:>12}" for h in heads)]
    for name, row in report["objects"].items():
        cells = [row.get(c) for c in cols]
        lines.append(
            f"{name:<14}"
            + "".join(
                f"{'–':>12}" if v is None else f"{v:>12d}" if isinstance(v, int) else f"{v:>12.4g}"
                for v in cells
            )
        )
    lines.append(f"split: {report['split']}; {report['anchors']['m']} × {report['anchors']['n']} anchors")
    lines.append(f"wrote {report['latent']} and {report.get('report', '')}")
    return "\n".join(lines)
