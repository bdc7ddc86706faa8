"""Synthetic leaves with known answers for the core tests (the generator lives in bench/_leaves.py)."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench._leaves import LeafSpec, RenderedLeaf, make_scan, render, truth  # noqa: E402

__all__ = ["LeafSpec", "RenderedLeaf", "make_scan", "render", "truth"]
