"""Benchmark plumbing: run a measurement in a fresh process, collect its time and peak memory.

Peak memory is the growth of the child's resident set over its baseline after it has loaded its
inputs (peak RSS − RSS at the start of the measurement), so allocations made by numpy, torch and
LAPACK all count, and no earlier case leaves memory behind. The peak is the kernel's ``VmHWM``, reset
to the current RSS when the measurement starts (``/proc/self/clear_refs``). ``ru_maxrss`` is not used
where that works: it keeps the high-water mark of the forked parent's image across ``exec``, so a child
of a large benchmark process reported the parent's size as its own peak.
"""

from __future__ import annotations

import importlib
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

__all__ = ["best_run", "machine_load", "measure", "print_table", "run_isolated", "write_results"]


def _status_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def _rss_mb() -> float:
    return _status_mb("VmRSS")


def _reset_peak() -> bool:
    """Reset this process's peak RSS (VmHWM) to its current RSS; False where the kernel does not allow it."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def measure(fn: Callable[[], object], *, repeats: int = 1) -> tuple[float, float, object]:
    """(best seconds over ``repeats``, peak RSS growth in MB, last result) of ``fn()`` in this process."""
    exact = _reset_peak()
    base = _rss_mb()
    best = float("inf")
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    top = _status_mb("VmHWM") if exact else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return best, max(top - base, 0.0), out


def best_run(runs: list[dict]) -> dict:
    """The fastest of several isolated runs (``{"s", "peak_mb"}``), with the largest peak memory of all:
    time is the best a quiet moment allows, memory the worst any run needed."""
    best = dict(min(runs, key=lambda r: r["s"]))
    best["peak_mb"] = max(r["peak_mb"] for r in runs)
    return best


def machine_load() -> float:
    """The 1-minute load average (runnable processes; compare with the CPU count), 0 where unknown."""
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return 0.0


def run_isolated(func: str, *args: object, timeout: float = 1800) -> dict:
    """Run ``module:function(*args)`` in a fresh interpreter; it must return a JSON-able dict."""
    code = (
        "import json, sys, importlib\n"
        "mod, fn = sys.argv[1].split(':')\n"
        "args = json.loads(sys.argv[2])\n"
        "res = getattr(importlib.import_module(mod), fn)(*args)\n"
        "print('@@RESULT@@' + json.dumps(res))\n"
    )
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-c", code, func, json.dumps(list(args))],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=root,
    )
    for line in proc.stdout.splitlines():
        if line.startswith("@@RESULT@@"):
            return json.loads(line[len("@@RESULT@@") :])
    raise RuntimeError(f"benchmark {func}{args} failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")


def write_results(results: dict, path: Path) -> None:
    """Write the suite's JSON atomically: one entry per case."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def print_table(title: str, results: dict) -> None:
    """One-screen summary: one row per case."""
    cols = ["ours_s", "baseline_s", "speedup", "ours_peak_mb", "baseline_peak_mb", "max_rel_err"]
    # Scalars only: lists (e.g. per-repeat figures) stay in the JSON.
    extra = sorted(
        {k for r in results.values() for k, v in r.items() if not isinstance(v, list)} - set(cols) - {"note"}
    )
    cols += extra
    print(f"\n{title}")
    header = f"{'case':<22}" + "".join(f"{c:>18}" for c in cols)
    print(header)
    print("-" * len(header))
    for name, row in results.items():
        cells = []
        for c in cols:
            v = row.get(c)
            cells.append(
                f"{'–':>18}" if v is None else f"{v:>18.4g}" if isinstance(v, (int, float)) else f"{v!s:>18}"
            )
        print(f"{name:<22}" + "".join(cells))


SUITES = ("core", "render", "train", "body", "evaluate")  # bench/<suite>.py, each with run_<suite>(quick=)


def run_suite(suite: str, *, quick: bool = False) -> dict:
    """Every case of one suite ({case: entry}); ``quick``: small sizes, to check that it runs."""
    if suite not in SUITES:
        raise ValueError(f"--suite: unknown suite {suite!r}; choose from: {', '.join(SUITES)}")
    return getattr(importlib.import_module(f"bench.{suite}"), f"run_{suite}")(quick=quick)
