"""The run folder: everything needed to understand, rerun and resume one training run.

Layout (written by rank 0 only)::

    RUN/
      config.yaml        the full config in effect (every key, defaults included)
      command.txt        one shell-quoted command line per start or resume
      environment.json   python, platform, package versions, git commit, devices
      mix.json           the data mix (sources, roles, sample counts) as the data module describes it
      log.jsonl          one JSON line per logged train step and per validation pass
      tb/                TensorBoard scalars (tensorboardX), when enabled
      checkpoints/       last.pt (every epoch, and mid-epoch if asked), best.pt, best.json
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import yaml

from hoi.io.atomic import atomic_write_json, atomic_write_text

__all__ = ["PACKAGES", "RunDir", "environment", "git_commit"]

# Versions recorded in environment.json (those that change numbers or file formats).
PACKAGES = (
    "stackflow-suite",
    "torch",
    "torchvision",
    "numpy",
    "anny",
    "smplx",
    "roma",
    "trimesh",
    "zuko",
    "opencv-python",
    "opencv-python-headless",
    "tensorboardX",
    "protobuf",
)


def git_commit(folder: str | Path | None = None) -> str:
    """``git rev-parse HEAD`` of the checkout holding ``folder`` (this package by default), else ``"unknown"``."""
    folder = Path(folder) if folder is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=folder, capture_output=True, text=True, timeout=10, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def _git_dirty(folder: Path) -> bool | None:
    try:
        out = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=folder,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return bool(out.stdout.strip())


def cpu_model() -> str:
    """The CPU as Linux names it, its logical cores and its widest vector extension (``AMD EPYC, 2 cores,
    AVX2``): the machines this suite runs on differ in rounding by that last part."""
    info: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:  # the first processor's block is enough
                key, _, value = line.partition(":")
                info.setdefault(key.strip(), value.strip())
                if not line.strip():
                    break
    except OSError:
        pass
    name, flags = info.get("model name") or platform.machine(), set(info.get("flags", "").split())
    isa = next((label for flag, label in (("avx512f", "AVX-512"), ("avx2", "AVX2")) if flag in flags), None)
    return ", ".join(x for x in (name, f"{os.cpu_count()} cores", isa) if x)


def environment() -> dict[str, Any]:
    """Python, platform, installed versions of :data:`PACKAGES`, git commit and the visible devices."""
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    env: dict[str, Any] = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "packages": versions,
        "git_commit": git_commit(),
        "git_dirty": _git_dirty(Path(__file__).resolve().parent),
    }
    try:
        env["cuda"] = torch.version.cuda
        env["devices"] = (
            [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
            if torch.cuda.is_available()
            else []
        )
        env["cpu_threads"] = torch.get_num_threads()
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    return env


class RunDir:
    """Paths of one run folder, and the metadata written when a run starts or resumes."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def command(self) -> Path:
        return self.root / "command.txt"

    @property
    def environment(self) -> Path:
        return self.root / "environment.json"

    @property
    def mix(self) -> Path:
        return self.root / "mix.json"

    @property
    def log(self) -> Path:
        return self.root / "log.jsonl"

    @property
    def tb(self) -> Path:
        return self.root / "tb"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def last_checkpoint(self) -> Path:
        return self.checkpoints / "last.pt"

    @property
    def best_checkpoint(self) -> Path:
        return self.checkpoints / "best.pt"

    @property
    def best_record(self) -> Path:
        return self.checkpoints / "best.json"

    def __repr__(self) -> str:
        return f"RunDir({str(self.root)!r})"

    def holds_run(self) -> bool:
        """Whether the folder holds a run: a checkpoint (last.pt or best.pt). What a start that failed
        before its first checkpoint wrote (config, command, log) is no run: nothing could continue it."""
        return self.last_checkpoint.is_file() or self.best_checkpoint.is_file()

    def check(self, *, resume: bool) -> None:
        """Refuse a start the folder does not allow, writing nothing: a fresh start into a folder that
        holds a run (so a typo cannot overwrite weeks of training), a resume without ``checkpoints/last.pt``."""
        if resume:
            if self.last_checkpoint.is_file():
                return
            if self.best_checkpoint.is_file():
                raise FileNotFoundError(
                    f"cannot resume: {self.last_checkpoint} does not exist (only {self.best_checkpoint.name}); "
                    "restore last.pt to continue the run, or choose another --out"
                )
            raise FileNotFoundError(
                f"cannot resume: {self.last_checkpoint} does not exist, so {self.root} holds no run "
                "(nothing to resume); start it without --resume"
            )
        if self.holds_run():
            found = self.last_checkpoint if self.last_checkpoint.is_file() else self.best_checkpoint
            raise FileExistsError(
                f"{self.root} already holds a run ({found} exists); "
                "pass --resume to continue it, or choose another --out"
            )

    def prepare(
        self,
        *,
        config: dict | None,
        mix: dict | None,
        argv: Sequence[str] | None = None,
        resume: bool = False,
    ) -> None:
        """Create the folder and write config.yaml, command.txt, environment.json and mix.json.

        Refuses what :meth:`check` refuses. A fresh start into a folder without a checkpoint replaces the
        files a failed start left there (its log, TensorBoard events, mix and best record). ``config`` is
        the full config as a plain mapping (``hoi.config.config_to_dict``); on a resume it replaces
        config.yaml, since the config in effect is the new one, and the command line is appended.
        """
        self.check(resume=resume)
        if not resume:
            self._clear_failed_start()
        self.root.mkdir(parents=True, exist_ok=True)
        self.checkpoints.mkdir(exist_ok=True)
        if config is not None:
            atomic_write_text(self.config, yaml.safe_dump(config, sort_keys=False))
        line = shlex.join(list(argv) if argv is not None else [sys.executable, *sys.argv])
        previous = self.command.read_text() if resume and self.command.is_file() else ""
        atomic_write_text(self.command, previous + ("# resume\n" if resume else "") + line + "\n")
        atomic_write_json(self.environment, environment())
        if mix is not None:
            atomic_write_json(self.mix, json.loads(json.dumps(mix, default=str)))

    def _clear_failed_start(self) -> None:
        """Remove the run files a start that failed before its first checkpoint wrote, so that the new
        start's log, events and records are its own (other files in the folder are not the run's: kept)."""
        for path in (self.config, self.command, self.environment, self.mix, self.log, self.best_record):
            path.unlink(missing_ok=True)
        if self.tb.is_dir():
            for events in self.tb.glob("events.out.tfevents.*"):
                events.unlink()

    def truncate_log(self, step: int) -> None:
        """Drop log lines written after ``step`` (an interrupted run's steps that the resume will redo)."""
        if not self.log.is_file():
            return
        kept = []
        for line in self.log.read_text().splitlines():
            try:
                if json.loads(line).get("step", 0) > step:
                    continue
            except json.JSONDecodeError:  # a line cut by a kill: drop it
                continue
            kept.append(line)
        atomic_write_text(self.log, "".join(f"{line}\n" for line in kept))
