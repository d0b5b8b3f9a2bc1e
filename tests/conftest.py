"""Shared test set-up: one anny cache for the whole run, headless EGL, float64 by default where asked."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ANNY_CACHE_DIR", str(ROOT / ".cache" / "anny"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("MPLBACKEND", "Agg")
Path(os.environ["ANNY_CACHE_DIR"]).mkdir(parents=True, exist_ok=True)

SHARED = ROOT.parent / "shared"
REFERENCE_DEMO = SHARED / "reference-demo"
