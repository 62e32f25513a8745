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

import h5py


@contextmanager
def create_h5(path: str | Path) -> Iterator[h5py.File]:
    """Yield a new HDF5 file at `path` (an existing file there is replaced), closed on exit: its open objects
    first, then the file, then the file object. An error in the block goes on as it was (a failed close
    after it cannot replace it); a failed write or close after a clean block is an OSError."""
    with open(path, "w+b") as handle:
        cache = h5py.File(handle, "w")
        try:
            yield cache
        except BaseException:
            with suppress(OSError, RuntimeError):  # the write that failed is the error to report; the close repeats it
                cache.close()
            raise
        cache.close()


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
