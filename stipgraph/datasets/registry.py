"""Maps a dataset name to its reader module (each offers list_videos, read_splits, read_video; JAAD also
appearance_groups and missing_appearance, for the optional appearance groups of its cache)."""

from __future__ import annotations

import importlib
from types import ModuleType

from stipgraph.errors import InputError

DATASETS = ("jaad", "stip", "pie")


def get_reader(name: str) -> ModuleType:
    """The reader module of one dataset; an unknown name is an input error."""
    if name not in DATASETS:
        raise InputError(f"unknown dataset {name!r}; expected one of {list(DATASETS)}")
    return importlib.import_module(f"stipgraph.datasets.{name}")
