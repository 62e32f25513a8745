"""Run the `stipgraph` command line with a disk that fills up after BUDGET bytes: every file the cache writer
opens (`stipgraph.cache.h5file.open`: the part files and the assembled cache) shares the budget, and the
write that would pass it writes what fits and raises OSError(ENOSPC), as a full disk does.

    python tests/support/full_disk.py BUDGET features --dataset jaad ...
"""

from __future__ import annotations

import errno
import io
import os
import sys

from stipgraph import cli
from stipgraph.cache import h5file


class Budget:
    """Bytes left on the pretend disk."""

    def __init__(self, left: int):
        self.left = left


class FillingFile(io.FileIO):
    """A real file whose writes stop, with ENOSPC, once the shared budget is spent."""

    budget: Budget

    def write(self, data) -> int:
        size = memoryview(data).nbytes
        if size > self.budget.left:
            fits = max(self.budget.left, 0)
            if fits:
                super().write(memoryview(data)[:fits])
                self.budget.left = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as write(2) reports it: no file name
        self.budget.left -= size
        return super().write(data)


def filling_open(budget: Budget):
    def opener(path, mode="r", *args, **kwargs):
        handle = FillingFile(path, mode.replace("b", "").replace("+", "") + ("+" if "+" in mode else ""))
        handle.budget = budget
        return handle

    return opener


if __name__ == "__main__":
    h5file.open = filling_open(Budget(int(sys.argv[1])))
    cli.main(sys.argv[2:], prog_name="stipgraph")
