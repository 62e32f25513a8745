"""Reads `data_manifest/<dataset>.json`: layout, fps, split types and label vocabularies."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any

MANIFEST_DIR = Path(__file__).resolve().parents[2] / "data_manifest"


@lru_cache(maxsize=None)
def load_manifest(name: str) -> dict[str, Any]:
    """The manifest of one dataset as a dict (cached; treat it as read-only)."""
    path = MANIFEST_DIR / f"{name}.json"
    with open(path, encoding="utf-8") as handle:
        return json.load(handle)
