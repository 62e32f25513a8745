"""One process per cache: an extraction (or merge) holds `X.h5.lock` while it writes `X.h5`."""

from __future__ import annotations

import json
import os
import socket
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from stipgraph.cache.writer import write_error
from stipgraph.errors import InputError
from stipgraph.io import canonical_json


def lock_path(out: Path) -> Path:
    """`X.h5.lock`: held by the one process extracting into `X.h5`."""
    return Path(f"{out}.lock")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lock_holder(path: Path) -> dict | None:
    """The lock's `{"pid", "host"}`, or None when the lock is gone or unreadable."""
    try:
        holder = json.loads(path.read_text(encoding="utf-8"))
        return holder if isinstance(holder, dict) and isinstance(holder.get("pid"), int) else None
    except (OSError, ValueError):
        return None


@contextmanager
def extraction_lock(path: Path) -> Iterator[None]:
    """Hold `path` (created with O_EXCL, holding our pid) for the duration of an extraction.

    A lock of a live process, or of another host, is refused; a lock whose process is dead (or
    that cannot be read) is stale and taken over. A lock that cannot be created (read-only
    folder, full disk) is an InputError naming it.
    """
    path = Path(path)
    payload = canonical_json({"host": socket.gethostname(), "pid": os.getpid()})
    for _ in range(3):
        try:
            descriptor = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = _lock_holder(path)
            if holder is not None and (holder.get("host") != socket.gethostname() or _pid_alive(holder["pid"])):
                raise InputError(
                    f"another extraction (pid {holder['pid']} on {holder.get('host')}) is writing this cache; "
                    "wait for it to finish, or remove the lock file if that process is gone",
                    path,
                ) from None
            path.unlink(missing_ok=True)
            continue
        except OSError as error:
            raise write_error(error, path) from None
        try:
            with os.fdopen(descriptor, "w", encoding="utf-8") as handle:
                handle.write(payload)
        except OSError as error:
            path.unlink(missing_ok=True)
            raise write_error(error, path) from None
        break
    else:
        raise InputError("could not take the extraction lock", path)
    try:
        yield
    finally:
        try:
            if path.read_text(encoding="utf-8") == payload:
                path.unlink()
        except OSError:
            pass


