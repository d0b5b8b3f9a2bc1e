"""``invoke demo``: the main job end to end on the embedded stand-in for BEHAVE.

The paper trains on real captures (BEHAVE: four fixed Kinects) plus free-viewport renders of the same
instances. The demo rebuilds that structure from synthetic instances only:

* **captured** sets: the fixed 4-camera rig (:mod:`render.rig`), path-traced, so these images look unlike
  the raster augmentation, as real photos do. Train instances have ids ``0 … n_train-1`` and seed
  ``train_seed``; the validation set ids from ``val_first_instance`` and seed ``val_seed``; test instances ids
  from ``test_first_instance`` and seed ``test_seed`` (no id, no per-instance seed and no camera draw in
  common);
* **augmented** set: free-viewport raster renders (``--source dataset``) of the captured TRAIN folder only.

Stages (:data:`STAGES`), each skipped when its marker ``OUT/stages/<name>.json`` exists and its outputs are
there (:func:`train.demo.config.stage_outputs`; a stage whose output was deleted runs again), and each resumable
inside (the renderer skips finished instances, the trainer resumes from ``last.pt``, the evaluator from
``samples.jsonl``), so a re-run after a kill continues where it stopped:

1. ``render_train``, ``render_augmented``, ``render_validation``;
2. ``latent``: the latent spaces from the captured train instances (ids recorded in ``OUT/latent.json``);
3. ``train``: two models per training seed (``seeds``), same steps, captured only vs captured + augmented (the
   release's per-sample replacement, ``aug_ratio``), on single-threaded processes (:mod:`hoi.jobs.processes`:
   bit-reproducible), and with predicted observations the object-coordinate network beside them (``OUT/coords``);
4. ``tune``: the post-optimisation weights chosen on the validation set (``OUT/tune.json``);
5. ``render_test``: only now, so that nothing before it can look at the test set;
6. ``correspondences``: with predicted observations, the network's correspondences beside each captured test
   view and their PnP pose error (``OUT/coords_errors.json``);
7. ``evaluate``: every (seed, model, recipe) on the captured test set (:data:`RECIPES`), with the observations
   ``observations`` names (predicted: the detector's keypoints, the network's correspondences, simulated
   masks; or simulated from the rendered GT) and the tuned weights, again on single-threaded workers;
8. ``report``: ``OUT/report.html`` (the evaluator's report, findings on top, each with its 95 % interval over
   test instances and seeds: :mod:`train.demo.findings`) and ``OUT/results.json``.

``OUT/demo_config.json`` records the settings; a re-run with other settings stops, naming the keys.
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from collections.abc import Callable

from hoi.cli import add_flags, exit_status, parse_flags
from hoi.io.atomic import atomic_write_json
from hoi.io.bounds import read_json
from train.demo.config import (
    DEMO_FLAGS,
    STAGES,
    DemoConfig,
    check_settings,
    demo_config,
    demo_paths,
    stage_outputs,
)
from train.demo.findings import interval_cell
from train.demo.stages import (
    say,
    stage_correspondences,
    stage_evaluate,
    stage_latent,
    stage_render_augmented,
    stage_render_test,
    stage_render_train,
    stage_render_validation,
    stage_report,
    stage_train,
    stage_tune,
)
from train.fit.run_dir import cpu_model

__all__ = [
    "STAGE_FUNCTIONS",
    "main",
    "run_demo",
]


def _peak_rss_mb() -> float:
    """Largest resident set of this process or any finished child (Linux: ru_maxrss in KiB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children: a load-independent cost."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


STAGE_FUNCTIONS: dict[str, Callable[[DemoConfig], dict]] = {
    "render_train": stage_render_train,
    "render_augmented": stage_render_augmented,
    "render_validation": stage_render_validation,
    "latent": stage_latent,
    "train": stage_train,
    "tune": stage_tune,
    "render_test": stage_render_test,
    "correspondences": stage_correspondences,
    "evaluate": stage_evaluate,
}


def run_demo(cfg: DemoConfig, *, stages: tuple[str, ...] = STAGES) -> dict:
    """Run (or resume) the demo's ``stages`` (all by default, in order); returns ``results.json``'s content
    (with the stages' records) when the report stage ran, else the stages' records."""
    unknown = set(stages) - set(STAGES)
    if unknown:
        raise ValueError(f"stages: unknown {sorted(unknown)}; choose from {list(STAGES)}")
    p = demo_paths(cfg)
    check_settings(cfg, p["out"] / "demo_config.json")
    p["stages"].mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    records: dict = {}
    timings: dict = {}
    markers: dict = {}  # each stage's marker record, as on disk
    for i, name in enumerate(STAGES):
        marker = p["stages"] / f"{name}.json"
        missing = [f for f in stage_outputs(cfg, name) if not f.is_file()]
        if marker.is_file() and missing and name in stages:
            say(
                f"stage {i + 1}/{len(STAGES)} {name}: marked done, but {missing[0]} is gone; running it again"
            )
            marker.unlink()
        if marker.is_file():
            rec = markers[name] = read_json(marker)
            records[name], timings[name] = rec["result"], rec["seconds"]
            if name in stages:
                say(f"stage {i + 1}/{len(STAGES)} {name}: done already ({rec['seconds']:.0f} s), skipped")
            continue
        if name not in stages:
            continue
        say(f"stage {i + 1}/{len(STAGES)} {name} …")
        t0, c0 = time.perf_counter(), _cpu_s()
        if name == "report":
            result = stage_report(cfg, records)
        else:
            result = STAGE_FUNCTIONS[name](cfg)
        seconds, cpu = time.perf_counter() - t0, _cpu_s() - c0
        records[name], timings[name] = result, seconds
        rec = markers[name] = {
            "result": result,
            "seconds": seconds,
            "cpu_s": cpu,
            "peak_rss_mb": _peak_rss_mb(),
        }
        atomic_write_json(marker, rec)
        load = os.getloadavg()[0]
        say(
            f"stage {name}: {seconds:.1f} s wall, {cpu:.1f} s CPU, load {load:.1f}, peak RSS {_peak_rss_mb():.0f} MB"
        )
    if "report" not in records:
        return {"stages": records, "stage_seconds": timings}
    results = {
        "comparisons": records["report"]["comparisons"],
        "observations": records["report"].get("observations"),
        "seeds": cfg.seeds,
        "cpu": cpu_model(),
        "wall_s": sum(timings.values()),  # every stage's own time, over resumed runs too
        "cpu_s": sum(markers[n].get("cpu_s") or 0.0 for n in timings),
        "peak_rss_mb": max([_peak_rss_mb()] + [markers[n]["peak_rss_mb"] for n in timings]),
        "stage_seconds": timings,
        "stage_cpu_s": {n: markers[n].get("cpu_s") for n in timings},
        "this_run_s": time.perf_counter() - t_start,
    }
    atomic_write_json(p["results"], results)
    _print_table(results)
    return results


def _print_table(results: dict) -> None:
    print(
        f"{'comparison':44s} {'baseline':>8s} {'ours':>8s}  {'status':15s}  ours − baseline [95 % interval]"
    )
    for c in results["comparisons"]:
        fmt = lambda x: "–" if x is None else f"{x:8.2f}"  # noqa: E731
        print(
            f"{c['name']:44s} {fmt(c['baseline']):>8s} {fmt(c['ours']):>8s}  {c['status']:15s}  "
            f"{interval_cell(c)}"
        )
    held = sum(c["holds"] for c in results["comparisons"])
    print(
        f"{held} of {len(results['comparisons'])} hold; {results['seeds']} seed(s); wall {results['wall_s']:.0f} s, "
        f"CPU {results['cpu_s']:.0f} s, peak RSS {results['peak_rss_mb']:.0f} MB"
    )


def main(argv=None) -> int:
    """``python -m train.demo``, with the flags of ``invoke demo``."""
    parser = add_flags(
        argparse.ArgumentParser(prog="python -m train.demo", description=__doc__.split("\n")[0]), DEMO_FLAGS
    )
    args = parse_flags(parser, argv)
    return exit_status(lambda: run_demo(demo_config(DEMO_FLAGS.from_namespace(args))), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
