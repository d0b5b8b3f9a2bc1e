"""Shared test set-up: one anny cache for the whole run, headless EGL, float64 by default where asked."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ANNY_CACHE_DIR", str(ROOT / ".cache" / "anny"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("MPLBACKEND", "Agg")
Path(os.environ["ANNY_CACHE_DIR"]).mkdir(parents=True, exist_ok=True)

# The reference demo (a real BEHAVE photo with its OpenPose JSON, EPro-PnP pickles, masks and a template PLY)
# lives outside the repository: in $STACKFLOW_SHARED, else a shared/ folder in or beside the checkout.
_SHARED_CANDIDATES = [Path(p) for p in [os.environ.get("STACKFLOW_SHARED")] if p] + [
    ROOT / "shared",
    ROOT.parent / "shared",
]
SHARED = next((p for p in _SHARED_CANDIDATES if (p / "reference-demo").is_dir()), _SHARED_CANDIDATES[-1])
REFERENCE_DEMO = SHARED / "reference-demo"
# Known content of the reference EPro-PnP pickles (object → x2d corner, grid step in px, sum of w2d), read
# off the files once by hand: the 64 × 64 sampling grid runs x inner, y outer.
REFERENCE_EPROPNP = {
    "keyboard": ((834, 830), 6.53125, 115.31),
    "stool": ((770, 1090), 5.78125, 59.45),
    "tablesmall": ((682, 832), 11.78125, 132.80),
}
# Tests on the real reference-demo files (BEHAVE frames, OpenPose JSON, EPro-PnP pickles, a template PLY).
needs_reference_demo = pytest.mark.skipif(
    not REFERENCE_DEMO.is_dir(),
    reason=f"reference demo files not found in {[str(p) for p in _SHARED_CANDIDATES]}; set STACKFLOW_SHARED",
)


def render_tiny_training_set(folder: Path, views: int = 2) -> tuple[Path, Path]:
    """A tiny rendered set (2 backpack instances × ``views``, 96 × 72, seed 3) and its latent space (k = 1:
    pca refuses an object with one instance): (data, latent)."""
    from hoi.config import load_config
    from render.config import RenderConfig
    from render.pipeline import render_dataset
    from train.fit.pca import PcaConfig, run_pca

    data, latent = folder / "set", folder / "latent.safetensors"
    sets = [
        f"out={data}",
        "instances=2",
        f"views={views}",
        "resolution=[96,72]",
        "contact_sheet=false",
        "seed=3",
        "synthetic.objects=[backpack]",
    ]
    render_dataset(load_config(RenderConfig, None, sets), progress=False)
    run_pca(PcaConfig(data=f"suite:{data}", out=latent, test_fraction=0.0))
    return data, latent
