"""Progress from inside a stage, without knowing who shows it.

A stage wraps its long loops in `track(...)` or calls `report(fraction)`; the engine installs a sink
with `reporting(callback)` and turns the calls into the bar of that stage's line. With no sink
installed (a stage called from a script or a test) both are no-ops.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager
from contextvars import ContextVar
from typing import TypeVar

T = TypeVar("T")
Sink = Callable[[float, str], None]

_sink: ContextVar[Sink | None] = ContextVar("dtpipe_progress_sink", default=None)


def report(fraction: float, note: str = "") -> None:
    """Say that `fraction` (0..1) of the current stage's work is done."""
    sink = _sink.get()
    if sink is not None:
        sink(min(max(float(fraction), 0.0), 1.0), note)


def track(items: Iterable[T], total: int | None = None, note: str = "") -> Iterator[T]:
    """Yield from `items`, reporting progress after each one."""
    if total is None:
        total = len(items) if hasattr(items, "__len__") else None  # type: ignore[arg-type]
    for i, item in enumerate(items, 1):
        yield item
        if total:
            report(i / total, note)


@contextmanager
def reporting(sink: Sink | None) -> Iterator[None]:
    """Route `report` and `track` calls made inside the block to `sink(fraction, note)`."""
    token = _sink.set(sink)
    try:
        yield
    finally:
        _sink.reset(token)


def scaled(offset: float, span: float) -> AbstractContextManager[None]:
    """Within the block, progress 0..1 maps to offset..offset+span of the enclosing sink (for per-item runs)."""
    outer = _sink.get()
    return reporting(None if outer is None else (lambda f, note: outer(offset + span * f, note)))
