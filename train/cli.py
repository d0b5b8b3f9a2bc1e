"""``python -m train.cli``: the module entry point of ``invoke train`` / ``invoke pca`` (what ``torchrun`` runs).

::

    python -m train.cli train --config configs/train/cpu_small.yaml [--data SPEC …] [--out RUN] [--resume]
                              [--set trainer.lr=3e-4 …] [--debug]
    torchrun --nproc-per-node 2 -m train.cli train --config configs/train/behave.yaml --out runs/behave
    python -m train.cli pca --data suite:out/aug [--out FILE] [--set build.k=16]

Each subcommand takes the flags of its invoke task, from the same dataclass (:data:`TRAIN_FLAGS`,
:data:`PCA_FLAGS`; :mod:`hoi.cli`), in the same error style. A run config (:class:`TrainRunConfig`) is read
from YAML, then ``--set`` overrides with dotted keys (``trainer.lr=3e-4``, ``model.backbone=resnet18``,
``data.crop.size=128``); bare ``key=value`` words are ``--set`` items too. An unknown key fails at once,
naming the file and the key. ``--data`` replaces the config's sources: each entry is ``kind:PATH`` or
``ROLE=kind:PATH`` (ROLE ``real`` or ``augmented``); without a role, ``behave``/``intercap`` are real and
the rendered kinds (``suite``, ``wds``, ``official-aug``) augmented (:func:`train.data.dataset.sources_from_cli`).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from hoi.cli import add_flags, config_flags, exit_status, option_flags, parse_flags
from train.fit.pca import PcaConfig, format_table, run_pca
from train.fit.run import TrainTask, after_interrupt, train_main

__all__ = ["PCA_FLAGS", "TRAIN_FLAGS", "main", "run_train"]

TRAIN_FLAGS = option_flags(TrainTask, set_target="overrides")
PCA_FLAGS = config_flags(PcaConfig, extra={"k": "build.k"})


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.cli", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    add_flags(sub.add_parser("train", help="train (or resume) StackFLOW"), TRAIN_FLAGS)
    add_flags(sub.add_parser("pca", help="fit the latent spaces on the training instances"), PCA_FLAGS)
    return p


def _command_line(argv: Sequence[str] | None) -> list[str]:
    args = list(argv if argv is not None else sys.argv[1:])
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:  # launched by torchrun: record how
        local = os.environ.get("LOCAL_WORLD_SIZE", str(world))
        return [
            "torchrun",
            f"--nproc-per-node={local}",
            f"--nnodes={world // int(local)}",
            "-m",
            "train.cli",
            *args,
        ]
    return [sys.executable, "-m", "train.cli", *args]


def run_train(task: TrainTask, argv: Sequence[str]) -> None:
    """Train (or resume) the run ``task`` describes, recording ``argv`` as its command line. Interrupted,
    the error says which command continues the run (:func:`train.fit.run.after_interrupt`)."""
    try:
        train_main(task.config, task.data, task.out, task.resume, task.overrides, argv=argv)
    except KeyboardInterrupt as err:
        # The generic "rerun the same command" is refused once a checkpoint exists; the traceback is kept.
        err.args = (after_interrupt(task, argv),)
        raise


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_flags(_parser(), argv)
    if args.command == "train":
        call = lambda: run_train(TRAIN_FLAGS.from_namespace(args), _command_line(argv))  # noqa: E731
    else:
        call = lambda: print(format_table(run_pca(PCA_FLAGS.from_namespace(args))))  # noqa: E731
    return exit_status(call, debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
