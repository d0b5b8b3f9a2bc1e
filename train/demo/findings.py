"""The demo's findings: each comparison of :data:`COMPARISONS` (ours against its baseline, expected lower),
its paired per-view difference, and the lines the report states.
"""

from __future__ import annotations

import math
from pathlib import Path

from train.demo.config import DemoConfig
from train.eval.results import SAMPLES_FILE, read_rows

__all__ = [
    "COMPARISONS",
    "comparisons",
    "finding_lines",
    "paired_cell",
    "paired_difference",
    "setup_note",
    "with_paired_differences",
]

# name -> (metric part, (baseline model, recipe), (ours model, recipe)); lower is better.
COMPARISONS: dict[str, tuple[str, tuple[str, str], tuple[str, str]]] = {
    "postopt_vs_none_smpl": ("human", ("augmented", "none"), ("augmented", "paper")),
    "postopt_vs_none_object": ("object", ("augmented", "none"), ("augmented", "paper")),
    "both_vs_offset_only": ("object", ("augmented", "offset_only"), ("augmented", "paper")),
    "both_vs_2d3d_only": ("object", ("augmented", "2d3d_only"), ("augmented", "paper")),
    "augmented_vs_real_only_smpl": ("human", ("captured", "paper"), ("augmented", "paper")),
    "augmented_vs_real_only_object": ("object", ("captured", "paper"), ("augmented", "paper")),
    "silhouette_vs_paper_object": ("object", ("augmented", "paper"), ("augmented", "paper_silhouette")),
    # Beyond the list: Table 5 at the network mode, before the post-optimisation pulls both models
    # towards what the observations say.
    "augmented_vs_real_only_smpl_mode": ("human", ("captured", "none"), ("augmented", "none")),
    "augmented_vs_real_only_object_mode": ("object", ("captured", "none"), ("augmented", "none")),
}


def comparisons(evaluations: dict) -> list[dict]:
    """The issue's comparisons from the ``evaluate`` stage's record; ``holds`` = ours < baseline."""
    rows = []
    for name, (part, base, ours) in COMPARISONS.items():
        b = evaluations.get("/".join(base), {}).get(f"{part}_cm")
        o = evaluations.get("/".join(ours), {}).get(f"{part}_cm")
        holds = b is not None and o is not None and o < b
        rows.append({"name": name, "metric": f"{part} Chamfer, HOI aligned, cm ({'/'.join(ours)} vs "
                     f"{'/'.join(base)})", "baseline": b, "ours": o, "holds": bool(holds)})  # fmt: skip
    return rows


def paired_difference(base_rows: dict, ours_rows: dict, part: str) -> dict | None:
    """Per test view, ours − baseline of the HOI-aligned ``part`` Chamfer (cm) at each run's reported stage
    (after post-optimisation, else the network mode): ``{"mean", "se", "n", "ours_better"}`` over the views
    both runs hold with finite values (``se`` None for one view), or None without any. The means of a
    comparison can differ by less than the views' spread; this says by how many standard errors."""

    def value(row: dict) -> float:
        return float((row.get("post") or row["init"])["hoi"][part])

    keys = sorted(set(base_rows) & set(ours_rows))
    d = [x for x in (value(ours_rows[k]) - value(base_rows[k]) for k in keys) if math.isfinite(x)]
    if not d:
        return None
    mean = sum(d) / len(d)
    se = math.sqrt(sum((x - mean) ** 2 for x in d) / (len(d) - 1) / len(d)) if len(d) > 1 else None
    return {"mean": mean, "se": se, "n": len(d), "ours_better": sum(x < 0 for x in d) / len(d)}


def with_paired_differences(comp: list[dict], eval_dir: Path) -> list[dict]:
    """Each comparison with its ``paired`` difference (:func:`paired_difference`) from the runs' rows."""

    out = []
    for c in comp:
        part, base, ours = COMPARISONS[c["name"]]
        rows = [read_rows(eval_dir / model / recipe / SAMPLES_FILE) for model, recipe in (base, ours)]
        out.append({**c, "paired": paired_difference(*rows, part)})
    return out


def setup_note(cfg: DemoConfig) -> str:
    """How the evaluation settings were chosen (README "The demo")."""
    return (
        f"Post-optimisation: configs/eval/<recipe>.yaml (the paper's weights) with steps={cfg.postopt_steps} per "
        f"stage and {', '.join(cfg.postopt_overrides) or 'nothing'} on top, for every optimised recipe (the "
        "ablations switch terms off from the same weights; the release recipe keeps its own). The paper runs "
        "2 × 300 steps at lr 0.01 with λ_HO-offset 1 and λ_J 0.1; the demo's schedule, learning rate and the "
        "offset, keypoint and silhouette weights were chosen on a balanced validation set rendered with its own "
        "seed and ids (seed 4, ids from 400000) with the demo's two models, never on this test set."
    )


def finding_lines(comp: list[dict]) -> list[str]:
    """One sentence per comparison: the two means, the change in per cent, and whether it holds."""
    out = []
    for c in comp:
        b, o = c["baseline"], c["ours"]
        if b is None or o is None:
            out.append(f"{c['name']}: not measured ({c['metric']}).")
            continue
        change = 100.0 * (o - b) / b if b else float("nan")
        verdict = "holds" if c["holds"] else "does NOT hold"
        pd = c.get("paired")
        paired = (f"; per view {paired_cell(pd)} cm (mean ± standard error over {pd['n']} views, "
                  f"ours lower in {100 * pd['ours_better']:.0f} %)") if pd else ""  # fmt: skip
        out.append(f"{c['name']} {verdict}: {b:.2f} → {o:.2f} cm ({change:+.1f} %{paired}), {c['metric']}.")
    return out


def paired_cell(pd: dict | None) -> str:
    if not pd:
        return "–"
    return f"{pd['mean']:+.2f} ± {pd['se']:.2f}" if pd["se"] is not None else f"{pd['mean']:+.2f}"
