"""Files written whole or not at all, under temporary names that say who owns them.

A file is written to a temporary beside its destination, fsynced and renamed into place, so a reader
sees the old file or the whole new one. A temporary is named

    .<name>.dtpipe-<host>-<pid>-<random>.tmp

so that cleaning up after a killed process removes only what a dead dtpipe process on this host
left behind: never a user's own `.something.tmp`, never a live run's file, never another host's
(an output or cache folder on a network share).
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

_HOST = re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())[:40] or "host"
_OWNED = re.compile(r"\.dtpipe-(?P<host>[A-Za-z0-9_]+)-(?P<pid>\d+)-[0-9a-f]{8}(\.tmp)?$")


def temp_path(path: Path, suffix: str = ".tmp") -> Path:
    """A fresh temporary name beside `path`, owned by this process."""
    return path.with_name(f".{path.name}.dtpipe-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}{suffix}")


def owner_alive(name: str) -> bool | None:
    """For a temporary named by `temp_path`: whether the process that made it still runs. None if
    `name` is not such a temporary, or was made on another host (then nobody here can tell)."""
    m = _OWNED.search(name)
    if m is None or m["host"] != _HOST:
        return None
    pid = int(m["pid"])
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def orphans(folder: Path) -> Iterator[Path]:
    """Temporaries in `folder` and below whose owner on this host has died."""
    with contextlib.suppress(OSError):
        for p in folder.rglob(".*.dtpipe-*"):
            if owner_alive(p.name) is False:
                yield p


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def naming(path: Path) -> Iterator[None]:
    """Give an OSError raised inside that names no file (a write on a full disk) the name `path`."""
    try:
        yield
    except OSError as e:
        if e.filename is None and e.errno is not None:
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise


def write_file(path: Path, writer: Callable[[BinaryIO], object]) -> None:
    """Create `path` (it must not exist), let `writer` fill it, then flush it to disk."""
    with naming(path), open(path, "xb") as f:
        writer(f)
        f.flush()
        os.fsync(f.fileno())


def write_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the whole new one, never a part."""
    tmp = temp_path(path)
    try:
        write_file(tmp, lambda f: f.write(data))
        with naming(path):
            os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)
