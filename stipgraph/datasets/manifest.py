"""Reads `data_manifest/<dataset>.json` (installed as `stipgraph.data_manifest`): layout, fps, splits, vocabularies."""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any

MANIFEST_PACKAGE = "stipgraph.data_manifest"


@lru_cache(maxsize=None)
def load_manifest(name: str) -> dict[str, Any]:
    """The manifest of one dataset as a dict (cached; treat it as read-only)."""
    return json.loads((resources.files(MANIFEST_PACKAGE) / f"{name}.json").read_text(encoding="utf-8"))
