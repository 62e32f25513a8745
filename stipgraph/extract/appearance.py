"""A reader track's per-box appearance flags -> the cache's appearance group arrays (stage one's part of
issue 26: what a crop encoder would see, from the annotations alone)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from stipgraph.cache.schema import APPEARANCE_DTYPE, APPEARANCE_GROUPS


def group_arrays(track: Any, groups: Sequence[str]) -> dict[str, np.ndarray]:
    """Per group, the (L, n_flags) int8 array of one track's flags: 1 / 0, and -1 in every column of a
    box whose flags are unknown (a track without appearance is unknown throughout, never a 0)."""
    length = len(track.frames)
    arrays = {}
    for group in groups:
        names = APPEARANCE_GROUPS[group]
        values = np.full((length, len(names)), -1, dtype=APPEARANCE_DTYPE)
        if track.appearance:
            values[:] = np.stack([np.asarray(track.appearance[name], dtype=APPEARANCE_DTYPE) for name in names], 1)
            values[(values < 0).any(axis=1)] = -1
        arrays[group] = values
    return arrays
