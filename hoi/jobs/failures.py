"""Jobs that failed while the others finished: one error that names them, raised after the results are
recorded (a local render pool, Ray actors, the evaluator on Ray).
"""

from __future__ import annotations


class InstanceFailures(RuntimeError):
    """Some jobs failed (the others finished and were recorded); ``failed`` maps key → error."""

    def __init__(
        self, failed: dict[str, str], summary: dict | None = None, *, unit: str = "instance",
        done: str = "rendered",
    ):  # fmt: skip
        self.failed, self.summary = dict(failed), summary
        shown = "; ".join(f"{k}: {v}" for k, v in sorted(failed.items())[:5])
        more = f" (+{len(failed) - 5} more)" if len(failed) > 5 else ""
        super().__init__(
            f"{len(failed)} {unit}(s) failed, the others were {done}: {shown}{more}; "
            "fix them and run again to resume"
        )
