"""``python -m train.cli``: the module entry point of ``invoke train`` / ``invoke pca`` (what ``torchrun`` runs).

::

    python -m train.cli train --config configs/train/cpu_small.yaml [--data SPEC …] [--out RUN] [--resume] [k=v …]
    torchrun --nproc-per-node 2 -m train.cli train --config configs/train/behave.yaml --out runs/behave
    python -m train.cli pca --data suite:out/aug [--out FILE]

A run config (:class:`TrainRunConfig`) is read from YAML, then ``key=value`` overrides with dotted keys
(``trainer.lr=3e-4``, ``model.backbone=resnet18``, ``data.crop.size=128``). An unknown key fails at once,
naming the file and the key. ``--data`` replaces the config's sources: each entry is ``kind:PATH`` or
``ROLE=kind:PATH`` (ROLE ``real`` or ``augmented``); without a role, ``behave``/``intercap`` are real and
the rendered kinds (``suite``, ``wds``, ``official-aug``) augmented (:func:`train.data.dataset.sources_from_cli`).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from train.fit.pca import pca_main
from train.fit.run import train_main

# --- command line ----------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.cli", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train (or resume) StackFLOW")
    t.add_argument("--config", type=Path, default=None, help="configs/train/NAME.yaml")
    t.add_argument("--data", action="append", default=[], help="[ROLE=]kind:PATH source (repeatable)")
    t.add_argument("--out", type=Path, default=None, help="run folder (default out/train/<config name>)")
    t.add_argument("--resume", action="store_true", help="continue RUN/checkpoints/last.pt exactly")
    t.add_argument("overrides", nargs="*", help="key=value overrides, e.g. trainer.lr=3e-4")
    q = sub.add_parser("pca", help="fit the latent spaces on the training instances")
    q.add_argument("--data", default=None, help="kind:PATH source (suite:DIR)")
    q.add_argument("--config", type=Path, default=None, help="a PcaConfig YAML file")
    q.add_argument(
        "--out", type=Path, default=None, help="latent-space file (default DIR/latent.safetensors)"
    )
    q.add_argument("overrides", nargs="*", help="key=value overrides")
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    # key=value overrides may come before, between or after the flags (argparse alone stops at the first)
    args, rest = parser.parse_known_args(argv)
    stray = [r for r in rest if r.startswith("-") or "=" not in r]
    if stray:
        parser.error(f"unrecognized arguments: {' '.join(stray)}")
    args.overrides = [*args.overrides, *rest]
    try:
        if args.command == "train":
            train_main(
                args.config,
                data=args.data,
                out=args.out,
                resume=args.resume,
                overrides=args.overrides,
                argv=_command_line(argv),
            )
        else:
            pca_main(args.data, args.out, args.overrides, args.config)
    except (ValueError, FileNotFoundError, FileExistsError, FloatingPointError) as err:  # ConfigError too
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
