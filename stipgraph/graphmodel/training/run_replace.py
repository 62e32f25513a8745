"""A fresh run into a folder that holds one: the old run's files wait in RUN/.replaced until the new run
finishes and come back if it fails, so a retrain that fails on bad input never loses the run it replaces.

An interrupt (Ctrl-C, a killed job) leaves the new, unfinished run in place to be resumed and the old
one still waiting; the next run to finish in that folder, resumed or fresh, deletes it.
"""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

REPLACED_DIR = ".replaced"
"""Where a run waits, inside its own folder, while a fresh run replaces it."""


def waiting(out: Path) -> bool:
    """True while `out` holds a run set aside for the one being trained there."""
    return (Path(out) / REPLACED_DIR).is_dir()


def _remove(out: Path, names: Sequence[str]) -> None:
    for name in names:
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def _set_aside(out: Path, names: Sequence[str]) -> None:
    """Move the run files `names` of `out` into out/.replaced; if a replacement was already under way (it was
    interrupted), what `out` holds is that unfinished run: it is dropped and the older run keeps waiting."""
    aside = out / REPLACED_DIR
    if aside.is_dir():
        _remove(out, names)
        return
    present = [name for name in names if (out / name).exists()]
    if not present:
        return
    aside.mkdir()
    for name in present:
        os.replace(out / name, aside / name)


def _put_back(out: Path, names: Sequence[str]) -> None:
    """The new run's files removed and the waiting run's moved back."""
    aside = out / REPLACED_DIR
    _remove(out, names)
    for name in os.listdir(aside):
        os.replace(aside / name, out / name)
    aside.rmdir()


@contextmanager
def replacing(out: Path, names: Sequence[str], fresh: bool, active: bool = True) -> Iterator[None]:
    """Train into `out` with its earlier run kept until this one finishes.

    `names` are the files a run writes; `fresh` False (a resumed run) sets nothing aside and puts nothing
    back; `active` False (a rank other than 0 of a distributed run) leaves the folder to rank 0.
    """
    out = Path(out)
    if active and fresh and out.is_dir():
        _set_aside(out, names)
    try:
        yield
    except Exception:  # a failed fresh run: the earlier one comes back; an interrupt passes through untouched
        if active and fresh and waiting(out):
            _put_back(out, names)
        raise
    if active and waiting(out):
        shutil.rmtree(out / REPLACED_DIR)
