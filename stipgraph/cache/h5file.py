"""A path -> a new HDF5 file whose writes fail as one OSError (a full disk) and which is always closed whole.

HDF5's own POSIX driver reports a failed write late: mostly while an object (a group, a dataset) is
closed, which h5py does when the object is garbage-collected, so the error becomes "Exception ignored
... Can't decrement id ref count (... errno = 28 ...)" printed by the collector, the objects are left
half-closed, and closing the file afterwards crashes the process (h5py 3.16, HDF5 2.0: a segmentation
fault, even after the one-line error). Through a Python file object (h5py's `fileobj` driver) the same
failed write is an OSError raised by the h5py call that made it, and the objects and then the file are
closed in order, whatever happened, before the error goes on.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import h5py


class RecordingFile:
    """A file object for h5py's `fileobj` driver that remembers the first OSError of its writes: what h5py
    raises once a write failed is not always that error (a close after it can fail on another of its calls)."""

    def __init__(self, handle: Any):
        self.handle = handle
        self.error: OSError | None = None

    def _record(self, call: Callable[..., Any], *args: Any) -> Any:
        try:
            return call(*args)
        except OSError as error:
            self.error = self.error or error
            raise

    def write(self, data: Any) -> int:
        return self._record(self.handle.write, data)

    def truncate(self, size: int | None = None) -> int:
        return self._record(self.handle.truncate, size)

    def flush(self) -> None:
        return self._record(self.handle.flush)

    def __getattr__(self, name: str) -> Any:  # read, readinto, seek, tell: the file's own
        return getattr(self.handle, name)


@contextmanager
def create_h5(path: str | Path) -> Iterator[h5py.File]:
    """Yield a new HDF5 file at `path` (an existing file there is replaced), closed on exit: its open objects
    first, then the file, then the file object. A failed write is the OSError of that write, whatever h5py
    raised after it (a failed close cannot replace it); any other error in the block goes on as it was."""
    with open(path, "w+b") as raw:
        handle = RecordingFile(raw)
        cache = h5py.File(handle, "w")
        try:
            yield cache
        except Exception as error:
            with suppress(Exception):  # the close repeats the failed write, or fails on its own after it
                cache.close()
            if handle.error is not None and handle.error is not error:
                raise handle.error from None
            raise
        except BaseException:
            with suppress(Exception):
                cache.close()
            raise
        try:
            cache.close()
        except Exception:
            if handle.error is not None:
                raise handle.error from None
            raise


def write_h5_image(path: str | Path, fill: Callable[[h5py.File], None]) -> None:
    """Build an HDF5 file in memory with `fill`, then write its bytes to `path` by Python I/O: a full disk is
    one OSError from that write, and HDF5 never sees it. The bytes are those HDF5 writes to disk itself
    (the in-memory driver lays a file out as the POSIX one does); for files that fit in memory (a part)."""
    memory = h5py.File.in_memory()
    try:
        fill(memory)
        memory.flush()
        image = memory.id.get_file_image()
    finally:
        memory.close()
    with open(path, "wb") as handle:
        handle.write(image)
