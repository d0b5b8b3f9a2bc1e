"""Tasks of the suite (``invoke --list``; ``./run TASK`` prepares the machine first).

Each task reads top to bottom as its stages; the work itself lives in ``hoi/``, ``render/``,
``train/`` and ``bench/``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from invoke import task

ROOT = Path(__file__).resolve().parent


@task(
    help={
        "slow": "also run tests marked slow (skipped by default)",
        "k": "only tests matching this pytest -k expression",
        "lint": "run ruff (lint + format check) first (default: yes)",
    }
)
def test(c, slow=False, k="", lint=True):
    """Lint with ruff, then run the test suite (pytest)."""
    if lint:
        c.run("ruff check .", pty=False)
        c.run("ruff format --check .", pty=False)
    args = ["pytest", "-q"]
    if slow:
        args += ["-m", "''"]
    if k:
        args += ["-k", repr(k)]
    c.run(" ".join(args), pty=False)


@task
def lint(c):
    """ruff check + ruff format --check."""
    c.run("ruff check .")
    c.run("ruff format --check .")


@task(name="format")
def format_(c):
    """Apply ruff's fixes and formatting."""
    c.run("ruff check --fix .")
    c.run("ruff format .")


@task(
    help={
        "suite": "core (offsets / latent space / Kabsch) or render",
        "quick": "small sizes, to check that the benchmark runs (figures not comparable)",
        "out": "results folder (default bench/results)",
    }
)
def bench(c, suite="core", quick=False, out="bench/results"):
    """Benchmarks as ratios against a baseline in the same run; prints a table, writes SUITE.json."""
    sys.path.insert(0, str(ROOT))
    from bench.harness import print_table, write_results

    if suite == "core":
        from bench.core import run_core

        sizes = dict(instances=600, instances_large=2000, repeats=3) if quick else {}
        results = run_core(**sizes)
    else:
        raise SystemExit(f"unknown suite {suite!r}; choose from: core")
    path = Path(out) / f"{suite}.json"
    write_results(results, path)
    print_table(f"bench --suite {suite}" + (" (quick)" if quick else ""), results)
    print(f"\nwrote {path}")


@task(help={"quick": "small sizes"})
def demo(c, quick=False):
    """The main job. Until the end-to-end demo lands, this runs the core benchmark."""
    bench(c, suite="core", quick=quick)
