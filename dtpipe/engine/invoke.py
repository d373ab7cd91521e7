"""Calling one stage: within the pipeline's memory budget, once or once per item of its mapped input,
with what it logs captured, and its output checked against what it declares.

    call(node, inputs, budget) -> Artifact   inputs: one artefact (or None) per port of node.stage.takes
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from typing import Any

from dtpipe import meshes, progress
from dtpipe.artifacts import Artifact, Collection, Mesh, type_name, type_of
from dtpipe.config import Node
from dtpipe.engine.report import peak_rss
from dtpipe.errors import OverBudget
from dtpipe.stage import budgeted


def call(node: Node, inputs: tuple[Artifact | None, ...], budget: int | None) -> Artifact:
    """Run `node`'s stage on `inputs`; a mapped stage runs once per item of its mapped port (the
    others whole) and gives a Collection of what each call gave, named as the items."""
    stage = node.stage
    if not node.mapped:
        with within_budget(node, inputs, budget):
            out = stage.run(inputs, node.config)
        check_output(out, stage.gives)
        return out
    port = node.ports[node.links.index("map")]  # the one input mapped over, on any port; the others whole
    items = inputs[port]
    assert isinstance(items, Collection)
    outs = []
    n = max(len(items), 1)
    for i, item in enumerate(items):
        args = inputs[:port] + (item,) + inputs[port + 1 :]
        with progress.scaled(i / n, 1 / n), within_budget(node, args, budget):
            out = stage.run(args, node.config)
        check_output(out, stage.gives)
        if hasattr(out, "name") and out.name != item.name:  # type: ignore[attr-defined]
            out = out.replace(name=item.name)  # type: ignore[attr-defined]
        outs.append(out)
        progress.report((i + 1) / n, f"{i + 1}/{n} {item.name}")  # type: ignore[attr-defined]
    return Collection.of(outs, stage.gives)


@contextlib.contextmanager
def within_budget(node: Node, inputs: tuple[Artifact | None, ...], budget: int | None) -> Iterator[None]:
    """Refuse a call of `node`'s stage whose memory estimate exceeds what the budget leaves (the
    budget less what the process holds now), before it starts; inside, `stage.budget()` says it."""
    if budget is None:
        yield
        return
    allowed = max(0, budget - (peak_rss("VmRSS") or 0))
    if node.stage.memory is not None:
        need, what, fix = node.stage.memory(inputs, node.config)
        if need > allowed:
            raise OverBudget(node.tag, need, allowed, budget, what, fix)
    with budgeted(allowed):
        yield


def check_output(out: Any, gives: Any) -> None:
    """Refuse an output of another type than the stage declares, or a mesh no validator would pass."""
    found = type_name(type_of(out)) if isinstance(out, Artifact) else type(out).__name__
    if found != type_name(gives):
        raise TypeError(f"stage returned {found}, but declares GIVES = {type_name(gives)}")
    for m in out.items if isinstance(out, Collection) else (out,):
        if isinstance(m, Mesh):  # what is exported and recorded must pass a validator: say so here
            wrong = meshes.problems(m.vertices, m.faces, m.vertex_normals)
            if wrong:
                raise ValueError(
                    f"stage returned mesh {m.name!r} with {', '.join(wrong)} (dtpipe.meshes.clean repairs them)"
                )


class _Capture(logging.Handler):
    """Collects what a stage logs at INFO and above while it runs."""

    def __init__(self, sink: Callable[[logging.LogRecord], None]) -> None:
        super().__init__(logging.INFO)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        self.sink(record)


@contextlib.contextmanager
def capturing(module: str, sink: Callable[[logging.LogRecord], None]) -> Iterator[None]:
    """Send what the stage in `module` (and any dtpipe stage) logs at INFO and above to `sink`, and
    nowhere else, while the block runs."""
    handler = _Capture(sink)
    loggers = {logging.getLogger("dtpipe.stages"), logging.getLogger(module)}
    saved = [(lg, lg.level, lg.propagate) for lg in loggers]
    for lg in loggers:
        lg.addHandler(handler)
        if lg.getEffectiveLevel() > logging.INFO:
            lg.setLevel(logging.INFO)
        lg.propagate = False
    try:
        yield
    finally:
        for lg, level, prop in saved:
            lg.removeHandler(handler)
            lg.setLevel(level)
            lg.propagate = prop
