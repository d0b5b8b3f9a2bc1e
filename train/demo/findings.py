"""The demo's findings: each comparison of :data:`COMPARISONS` (ours against its baseline, expected lower)
as the mean paired difference over every (training seed, test view), with a 95 % bootstrap interval that
resamples test instances and seeds (:mod:`train.eval.intervals`), its status, and the lines the report states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hoi.instance import sample_seed
from train.demo.config import DemoConfig, eval_folder
from train.eval.intervals import cluster_bootstrap, verdict
from train.eval.results import SAMPLES_FILE, read_rows

__all__ = [
    "COMPARISONS",
    "VISIBILITY_BINS",
    "Comparison",
    "comparisons",
    "finding_lines",
    "interval_cell",
    "paired_views",
    "setup_note",
]

# Visible-ratio bins of the silhouette's comparison: (suffix, low, high), low ≤ ratio < high; the top bin
# takes 1.0 too.
VISIBILITY_BINS = (("low_visibility", 0.0, 0.5), ("mid_visibility", 0.5, 0.8), ("high_visibility", 0.8, 1.0))


@dataclass(frozen=True)
class Comparison:
    """Ours against a baseline on one metric part (``human`` | ``object``); lower is better. ``visible``:
    only the test views whose object's visible ratio lies in [low, high) (the top bin includes 1)."""

    part: str
    baseline: tuple[str, str]  # (model, recipe)
    ours: tuple[str, str]
    visible: tuple[float, float] | None = None


def _silhouette_bins() -> dict[str, Comparison]:
    base, ours = ("augmented", "paper"), ("augmented", "paper_silhouette")
    return {f"silhouette_vs_paper_object_{name}": Comparison("object", base, ours, (lo, hi))
            for name, lo, hi in VISIBILITY_BINS}  # fmt: skip


COMPARISONS: dict[str, Comparison] = {
    "postopt_vs_none_smpl": Comparison("human", ("augmented", "none"), ("augmented", "paper")),
    "postopt_vs_none_object": Comparison("object", ("augmented", "none"), ("augmented", "paper")),
    "both_vs_offset_only": Comparison("object", ("augmented", "offset_only"), ("augmented", "paper")),
    "both_vs_2d3d_only": Comparison("object", ("augmented", "2d3d_only"), ("augmented", "paper")),
    "augmented_vs_real_only_smpl": Comparison("human", ("captured", "paper"), ("augmented", "paper")),
    "augmented_vs_real_only_object": Comparison("object", ("captured", "paper"), ("augmented", "paper")),
    "silhouette_vs_paper_object": Comparison(
        "object", ("augmented", "paper"), ("augmented", "paper_silhouette")
    ),
    **_silhouette_bins(),
    "silhouette_vs_offset_only_object": Comparison(
        "object", ("augmented", "offset_only"), ("augmented", "offset_only_silhouette")
    ),
    # Table 5 at the network mode, before the post-optimisation pulls both models towards what the
    # observations say.
    "augmented_vs_real_only_smpl_mode": Comparison("human", ("captured", "none"), ("augmented", "none")),
    "augmented_vs_real_only_object_mode": Comparison("object", ("captured", "none"), ("augmented", "none")),
}


def _value(row: dict, part: str) -> float:
    """A view's HOI-aligned ``part`` Chamfer (cm) at its run's reported stage: optimised, else the mode."""
    return float((row.get("post") or row["init"])["hoi"][part])


def _instance(sample_id: str) -> str:
    return sample_id.rsplit("/", 1)[0]  # "<instance>/kVV": every view of an instance is one cluster


def paired_views(base_rows: dict, ours_rows: dict, comp: Comparison) -> list[tuple[str, float, float]]:
    """``(instance, baseline, ours)`` per test view both runs hold with finite values (in ``comp.visible``'s
    bin, by the baseline row's ``visible_ratio``), in sample-id order."""
    out = []
    for key in sorted(set(base_rows) & set(ours_rows)):
        if comp.visible is not None:
            lo, hi = comp.visible
            ratio = float(base_rows[key].get("visible_ratio", math.nan))
            if not (lo <= ratio < hi or (hi >= 1.0 and ratio == hi)):
                continue
        b, o = _value(base_rows[key], comp.part), _value(ours_rows[key], comp.part)
        if math.isfinite(b) and math.isfinite(o):
            out.append((_instance(key), b, o))
    return out


def _metric_text(comp: Comparison) -> str:
    bin_text = f", views with visible ratio in [{comp.visible[0]}, {comp.visible[1]})" if comp.visible else ""
    return (f"{comp.part} Chamfer, HOI aligned, cm ({'/'.join(comp.ours)} vs {'/'.join(comp.baseline)}"
            f"{bin_text})")  # fmt: skip


def comparison_record(name: str, comp: Comparison, cfg: DemoConfig) -> dict:
    """One finding over every training seed: the means, the paired difference's 95 % interval (instances
    and seeds resampled) and its status; ``holds`` is ``status == "holds"``."""
    values, clusters, seeds, base_sum, ours_sum = [], [], [], 0.0, 0.0
    for k in range(cfg.seeds):
        rows = [read_rows(eval_folder(cfg, model, recipe, k) / SAMPLES_FILE) for model, recipe in
                (comp.baseline, comp.ours)]  # fmt: skip
        for instance, b, o in paired_views(*rows, comp):
            values.append(o - b)
            clusters.append(instance)
            seeds.append(k)
            base_sum, ours_sum = base_sum + b, ours_sum + o
    record = {"name": name, "metric": _metric_text(comp), "n_views": len(values)}
    if not values:
        return record | {"baseline": None, "ours": None, "holds": False, "status": "not measured",
                         "mean_difference": None, "ci95": None, "n_instances": 0, "n_seeds": 0}  # fmt: skip
    iv = cluster_bootstrap(values, clusters, seeds, samples=cfg.bootstrap_samples,
                           rng_seed=sample_seed(0, "demo-findings", name))  # fmt: skip
    status = verdict(iv)
    return record | {
        "baseline": base_sum / len(values),
        "ours": ours_sum / len(values),
        "holds": status == "holds",
        "status": status,
        "mean_difference": iv.mean,
        "ci95": iv.ci95,
        "n_instances": iv.n_clusters,
        "n_seeds": iv.n_seeds,
        "ours_better": sum(d < 0 for d in values) / len(values),
        # each seed's own mean difference: how far the seeds agree
        "per_seed": [
            float(np.mean([d for d, k in zip(values, seeds) if k == s])) for s in sorted(set(seeds))
        ],
    }


def comparisons(cfg: DemoConfig) -> list[dict]:
    """Every comparison of :data:`COMPARISONS` from the evaluate stage's ``samples.jsonl`` files."""
    return [comparison_record(name, comp, cfg) for name, comp in COMPARISONS.items()]


def interval_cell(c: dict) -> str:
    """``+0.12 [−0.30, +0.55]``: the mean difference and its interval (– when not measured)."""
    if c.get("ci95") is None:
        return "–"
    lo, hi = c["ci95"]
    return f"{c['mean_difference']:+.2f} [{lo:+.2f}, {hi:+.2f}]"


def setup_note(cfg: DemoConfig, tune: dict | None) -> str:
    """How the evaluation settings were chosen (README "The demo")."""
    chosen = ", ".join(tune["chosen"]) if tune else "the defaults"
    return (
        f"Post-optimisation: configs/eval/<recipe>.yaml (the paper's weights) with steps={cfg.postopt_steps} per "
        f"stage, {', '.join(cfg.postopt_overrides) or 'nothing'} and the tune stage's choice ({chosen}) on top, "
        "for every optimised recipe (the ablations switch terms off from the same weights; the release recipe "
        f"keeps its own). The tune stage chose them on a validation set ({cfg.val_instances} instances × 4 "
        f"views, seed {cfg.val_seed}, ids from {cfg.val_first_instance}; OUT/tune.json) before the test set "
        "was rendered."
    )


def finding_lines(comp: list[dict]) -> list[str]:
    """One sentence per comparison: the two means, the paired difference, its interval and status."""
    out = []
    for c in comp:
        if c["baseline"] is None:
            out.append(f"{c['name']}: not measured ({c['metric']}).")
            continue
        b, o = c["baseline"], c["ours"]
        change = 100.0 * (o - b) / b if b else float("nan")
        out.append(
            f"{c['name']} {c['status']}: {b:.2f} → {o:.2f} cm ({change:+.1f} %); ours − baseline "
            f"{interval_cell(c)} cm (mean, 95 % interval resampling {c['n_instances']} test instances and "
            f"{c['n_seeds']} seed{'s' if c['n_seeds'] > 1 else ''}; {c['n_views']} (seed, view) pairs, ours "
            f"lower in {100 * c['ours_better']:.0f} %), {c['metric']}."
        )
    return out
