"""The write-behind queue: one thread writes what finished stages leave behind (cache entries, record
messages, output files), in order, while the next stage computes."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any


class Writer:
    """Writes queued with `later` run one at a time, in order, on a thread of their own. A write's
    failure (a full disk) is raised between stages by `check`, never inside one, where it would pass
    for the stage's own; `drain` waits for them all."""

    def __init__(self) -> None:
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dtpipe-writer")
        self.pending: list[Future] = []

    def later(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue `fn(*args)`."""
        self.pending.append(self.pool.submit(fn, *args))

    def check(self) -> None:
        """Raise the first failure of a finished write."""
        for f in [f for f in self.pending if f.done()]:
            self.pending.remove(f)
            f.result()

    def drain(self) -> None:
        """Wait for every queued write; raise the first failure."""
        try:
            for f in self.pending:
                f.result()
        finally:
            self.pending.clear()
            self.pool.shutdown(wait=True)
