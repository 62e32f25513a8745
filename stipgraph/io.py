"""Bytes, text, JSON or any writer's output -> files that appear whole or not at all; output paths -> one
InputError before any work when they cannot be written or would overwrite an input or a run's own files; files -> SHA-256 digests; values -> canonical JSON.
The one copy of each that the package uses."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from stipgraph.errors import InputError


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no spaces: the same value always gives the same string."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def fsync_path(path: str | Path) -> None:
    """Flush a file (or a folder's entries) to disk; a folder that cannot be opened is skipped."""
    try:
        descriptor = os.open(path, os.O_RDONLY)
    except OSError:
        if Path(path).is_dir():
            return
        raise
    try:
        os.fsync(descriptor)
    except OSError:
        if not Path(path).is_dir():
            raise
    finally:
        os.close(descriptor)


def _existing_ancestor(path: Path) -> Path:
    """The nearest folder above `path` that exists (or the first thing in the way that is not a folder)."""
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    return ancestor


def _check_parent(path: Path) -> None:
    """Refuse `path` when the folder it goes in cannot be made or written: a file where a folder must be,
    or a folder without write permission."""
    ancestor = _existing_ancestor(path)
    if not ancestor.is_dir():
        raise InputError(f"cannot be written: {ancestor} is a file, not a directory", path)
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(f"cannot be written: the directory {ancestor} is not writable", path)


def _refuse_directory(path: Path) -> None:
    """Refuse a directory where a file is to be written."""
    if path.is_dir():
        raise InputError("is a directory, not a file; give the path of a file to write", path)


def check_output_file(path: str | Path) -> Path:
    """Refuse, before any work, an output file that cannot be written: a directory at `path`, a file in
    the way of its folder, an unwritable folder; one InputError naming `path` as given."""
    path = Path(path)
    _refuse_directory(path)
    _check_parent(path)
    return path


def same_file(first: str | Path, second: str | Path) -> bool:
    """Whether two paths name one file: the same path once links and `..` are resolved, or (both existing)
    the same inode (a hard link)."""
    first, second = Path(first), Path(second)
    if first.resolve() == second.resolve():
        return True
    try:
        return os.path.samefile(first, second)
    except OSError:
        return False


def check_not_overwriting(path: str | Path, inputs: Iterable[str | Path | None] = (),
                          kept: Iterable[str | Path] = ()) -> Path:
    """Refuse, before any work, an output file that would overwrite what the command reads (`inputs`: its
    input files; None is skipped) or a file that must stay whole (`kept`: a run's own files, config.json,
    model.pt, last.pt, calibration.json, ...); one InputError naming `path` as given. The one check every
    command that writes a file makes."""
    path = Path(path)
    for source in inputs:
        if source is not None and same_file(path, source):
            raise InputError(f"is an input of this command ({source}); writing it would destroy what is read: "
                             "give another output path", path)
    for keep in kept:
        if same_file(path, keep):
            raise InputError(f"is a file of a run ({keep}); writing it would break that run: give another "
                             "output path", path)
    return path


def check_output_folder(path: str | Path) -> Path:
    """Refuse, before any work, an output folder that cannot be made or written: a file at `path` or in
    the way above it, an unwritable folder; one InputError naming `path` as given."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError("is a file, not a directory; give a directory to write into", path)
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise InputError("is a directory that is not writable", path)
        return path
    _check_parent(path)
    return path


def temporary_path(path: str | Path) -> Path:
    """`<path>.tmp`: where an atomic write puts its bytes before they replace `path`."""
    return Path(f"{path}.tmp")


def _name_target(error: OSError, temporary: Path, path: Path) -> OSError:
    """The same error naming `path` wherever it named `temporary`, a file the user never gave."""
    if error.filename is not None and str(error.filename) == str(temporary):
        error.filename = str(path)
    if error.filename2 is not None and str(error.filename2) in (str(temporary), str(path)):
        error.filename2 = None if str(error.filename) == str(path) else str(path)
    if error.filename is None:  # a message of its own (h5py): the name may be inside it
        error.args = tuple(arg.replace(str(temporary), str(path)) if isinstance(arg, str) else arg
                           for arg in error.args)
    return error


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield `<path>.tmp` to write; on success fsync it, rename it over `path` and fsync the folder;
    on any failure remove it, so `path` keeps its earlier content (or stays absent). An OSError names
    `path`, never the temporary file; a directory at `path` is refused before anything is written."""
    path = Path(path)
    temporary = temporary_path(path)
    _refuse_directory(path)
    try:
        yield temporary
        fsync_path(temporary)
        os.replace(temporary, path)
    except OSError as error:
        temporary.unlink(missing_ok=True)
        _name_target(error, temporary, path)
        raise
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    fsync_path(path.parent)


def write_atomic(path: str | Path, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call `write(handle)` on the temporary file of `atomic_path` and put it in place (its folder made
    first, once `check_output_file` finds nothing in the way)."""
    path = check_output_file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as temporary:
        with open(temporary, "wb") as handle:
            write(handle)
    return path


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` atomically."""
    return write_atomic(path, lambda handle: handle.write(data))


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write UTF-8 `text` to `path` atomically."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, data: Any) -> Path:
    """Write `data` as JSON indented by 2, newline-terminated, to `path` atomically."""
    return write_text_atomic(path, json.dumps(data, indent=2) + "\n")
