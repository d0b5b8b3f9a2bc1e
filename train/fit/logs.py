"""The run's log: log.jsonl records, TensorBoard scalars, and the progress bar with images/s and the ETA.

Only rank 0 logs. log.jsonl holds one JSON object per line (NaN allowed: a diverging term is logged as
it is): ``start``/``resume`` (device, processes, mix), ``train`` every ``log_every`` steps (lr, terms,
gradient norm, images/s, ETA) and ``val`` (the validation record); TensorBoard gets their scalars under
``run/``, ``train/`` and ``val/``. A resume first truncates both past the checkpoint's step, so that no
step is logged twice.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from tqdm.auto import tqdm

from train.fit.checkpoints import Position
from train.fit.distributed import Processes
from train.fit.run_dir import RunDir

__all__ = [
    "RunLog",
    "StepTimer",
    "format_eta",
    "progress_bar",
    "show_step",
    "start_line",
    "start_record",
    "train_record",
    "val_record",
]


class RunLog:
    """RUN/log.jsonl and, optionally, TensorBoard scalars in RUN/tb; writes nothing until opened."""

    def __init__(self) -> None:
        self._file: TextIO | None = None
        self._tb: Any = None  # tensorboardX.SummaryWriter

    def open(self, run_dir: RunDir, step: int, *, tensorboard: bool) -> None:
        """Open both at ``step`` (what a resume continues from: later lines are dropped)."""
        run_dir.truncate_log(step)
        self._file = open(run_dir.log, "a", buffering=1)  # line-buffered: a killed run keeps its lines
        if tensorboard:
            # Imported here: tensorboardX is a heavy optional dependency (protobuf), only for tensorboard=true.
            try:  # tensorboardX, not tensorboard: that one pins a protobuf that mediapipe rejects
                from tensorboardX import SummaryWriter
            except ImportError as err:
                raise ImportError(
                    "trainer.tensorboard=true needs tensorboardX: pip install tensorboardX "
                    "(or set trainer.tensorboard=false)"
                ) from err
            self._tb = SummaryWriter(str(run_dir.tb), purge_step=step or None)

    def write(self, record: dict[str, Any], *, prefix: str, step: int) -> None:
        """One log.jsonl line; its losses, metrics, lr, grad_norm and images/s as ``prefix/…`` scalars."""
        if self._file is not None:
            self._file.write(json.dumps(record, allow_nan=True) + "\n")
        if self._tb is not None:
            scalars = {**record.get("losses", {}), **record.get("metrics", {})}
            for key in ("lr", "grad_norm", "images_per_s"):
                if key in record:
                    scalars[key] = record[key]
            for k, v in scalars.items():
                self._tb.add_scalar(f"{prefix}/{k}", v, step)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None


# --- records ----------------------------------------------------------------------------------------------


def start_record(
    position: Position, procs: Processes, *, resume: bool, amp: bool, mix: Mapping[str, Any] | None
) -> dict[str, Any]:
    """The run's first record: ``start`` or ``resume``, where, on what, with which data."""
    return {
        "kind": "resume" if resume else "start",
        "step": position.global_step,
        "epoch": position.epoch,
        "batch": position.batch_in_epoch,
        "device": str(procs.device),
        "world_size": procs.world_size,
        "amp": amp,
        "mix": mix,
        "time": time.time(),
    }


def start_line(
    position: Position,
    procs: Processes,
    *,
    resume: bool,
    mix: Mapping[str, Any] | None,
    run_root: Path | None,
) -> str:
    """The console's echo of :func:`start_record` (with the training mix's rule and counts, if any)."""
    data = ""
    if mix:
        train = mix.get("train", mix)
        counts = train.get("counts") if isinstance(train, Mapping) else None
        data = f"; data {train.get('rule', '?')} {counts}" if counts else ""
    where = f" into {run_root}" if run_root is not None else ""
    return (
        f"{'resuming' if resume else 'training'}{where} at epoch {position.epoch}, step {position.global_step} "
        f"on {procs.device} × {procs.world_size}{data}"
    )


def train_record(
    position: Position, *, lr: float, values: Mapping[str, float], images_per_s: float, eta_s: float
) -> dict[str, Any]:
    """A ``train`` record; ``values`` are the step's terms plus ``grad_norm`` (logged beside them)."""
    return {
        "kind": "train",
        "step": position.global_step,
        "epoch": position.epoch,
        "batch": position.batch_in_epoch,
        "lr": lr,
        "losses": {k: v for k, v in values.items() if k != "grad_norm"},
        "grad_norm": values["grad_norm"],
        "images_per_s": images_per_s,
        "eta_s": eta_s,
        "time": time.time(),
    }


def val_record(*, step: int, epoch: int, metrics: Mapping[str, float]) -> dict[str, Any]:
    """A ``val`` record: the validation pass's ``val/…`` values."""
    return {"kind": "val", "step": step, "epoch": epoch, "metrics": metrics, "time": time.time()}


# --- throughput, ETA, progress bar ------------------------------------------------------------------------


@dataclass
class StepTimer:
    """Wall seconds per step since the loop started; loader waits count, an epoch's start-up does not."""

    seconds: float = 0.0
    steps: int = 0
    _last: float = field(default_factory=time.perf_counter)

    def restart(self) -> None:
        """Start timing from now (an epoch's first batch: its DataLoader's start-up is not a step)."""
        self._last = time.perf_counter()

    def lap(self) -> None:
        """A step ended now: add the seconds since the last one (waiting for the loader included)."""
        now = time.perf_counter()
        self.seconds += now - self._last
        self._last = now
        self.steps += 1

    def step_s(self) -> float:
        return self.seconds / self.steps


def format_eta(seconds: float) -> str:
    """``H:MM:SS`` (``?`` when not finite)."""
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    return f"{h}:{rem // 60:02d}:{rem % 60:02d}"


def progress_bar(batches_per_epoch: int, remaining: int, epoch: int, max_epochs: int) -> tqdm:
    """A bar over one (0-based) epoch's steps, started at those already done (a mid-epoch resume)."""
    return tqdm(
        total=batches_per_epoch,
        initial=batches_per_epoch - remaining,
        desc=f"epoch {epoch + 1}/{max_epochs}",
        unit="step",
        dynamic_ncols=True,
        leave=False,
    )


def show_step(bar: tqdm, *, loss: float, images_per_s: float, eta_s: float) -> None:
    """Advance ``bar`` by a step, showing its loss, images/s and the ETA."""
    bar.update(1)
    bar.set_postfix(loss=f"{loss:.4g}", img_s=f"{images_per_s:.1f}", eta=format_eta(eta_s))
