"""Per-box appearance flags (the cache's `orientation` / `appearance` arrays, or an online pedestrian's) -> the
columns a crossing run appends to the pedestrian node: per chosen group, its flags with unknown as 0, then one
`known` column (1 where the box has an appearance record). A box hidden (at eval, or by training's dropout)
reads as unknown: every column 0."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from stipgraph.cache.schema import APPEARANCE_GROUPS
from stipgraph.errors import InputError
from stipgraph.graphmodel.settings.config import APPEARANCE_CHOICES


def appearance_width(groups: Sequence[str]) -> int:
    """Columns the groups add to the pedestrian node: each group's flags and its known column."""
    return sum(len(APPEARANCE_GROUPS[group]) + 1 for group in groups)


def column_names(groups: Sequence[str]) -> tuple[str, ...]:
    """Names of the appended columns, in order: e.g. pose_front, ..., pose_right, orientation_known."""
    return tuple(name for group in groups for name in (*APPEARANCE_GROUPS[group], f"{group}_known"))


def appearance_columns(flags: Sequence[np.ndarray]) -> np.ndarray:
    """Per group, (L, F) int8 flags (1 / 0, -1 unknown) -> (L, sum of F + 1) float32 columns: the flags with
    unknown as 0, then `known` (a row is known when its flags are >= 0)."""
    parts = []
    for values in flags:
        values = np.asarray(values, dtype=np.int8)
        parts += [np.where(values >= 0, values, 0), (values.min(axis=1, keepdims=True) >= 0)]
    return np.concatenate(parts, axis=1).astype(np.float32)


def track_columns(arrays, groups: Sequence[str]) -> np.ndarray:
    """The appended columns (L, width) of one cached track (`TrackArrays`), for the chosen groups."""
    return appearance_columns([getattr(arrays, group) for group in groups])


def check_cache_groups(cache, choice: str) -> tuple[str, ...]:
    """The groups of `--appearance choice`; an InputError naming the cache and the groups it has when it lacks one
    (PIE and STIP have none)."""
    groups = APPEARANCE_CHOICES[choice]
    held = tuple(cache.appearance_groups)
    missing = [group for group in groups if group not in held]
    if missing:
        raise InputError(f"--appearance {choice} reads the {' and '.join(missing)} group"
                         f"{'s' if len(missing) > 1 else ''}, which this cache does not hold (its appearance groups: "
                         f"{', '.join(held) if held else 'none'})", path=cache.path)
    return groups
