"""A trained model for evaluation: the run settings and the network from a training checkpoint."""

from __future__ import annotations

from pathlib import Path

from hoi.instance import default_gender
from train.fit.checkpoints import load_checkpoint
from train.fit.run import load_run_config
from train.model.stackflow import StackFlow

__all__ = ["load_model", "model_only", "run_config"]


def run_config(checkpoint: Path):
    """The run's ``config.yaml``, next to the checkpoint or one or two folders above it."""

    if not checkpoint.is_file():
        raise FileNotFoundError(f"--checkpoint {checkpoint} does not exist")
    candidates = [checkpoint.parent / "config.yaml", checkpoint.parent.parent / "config.yaml",
                  checkpoint.parent.parent.parent / "config.yaml"]  # fmt: skip
    config = next((p for p in candidates if p.is_file()), None)
    if config is None:
        raise FileNotFoundError(f"{checkpoint}: no run config.yaml found in {[str(p) for p in candidates]}")
    return load_run_config(config)


def load_model(checkpoint: str | Path, device: str = "cpu"):
    """(StackFlow, run config) from a trainer checkpoint: the run's ``config.yaml`` is looked up next to the
    checkpoint or one or two folders above it."""

    checkpoint = Path(checkpoint)
    cfg = run_config(checkpoint)
    model = StackFlow.from_config(
        cfg.model, cfg.losses, cfg.latent, cfg.body, cfg.body_model_dir, body_gender=default_gender(cfg.body)
    )
    state = load_checkpoint(checkpoint, map_location=device)
    if "model" not in state:
        raise ValueError(f"{checkpoint}: field 'model' (the state dict) is missing")
    model.load_state_dict(state["model"])
    return model.to(device).eval(), cfg


def model_only(checkpoint: str, device: str):
    return load_model(checkpoint, device)[0]
