"""Where stage types come from: a literal dict of built-ins, plus the `dtpipe.stages` entry-point group.

Nothing is imported until a stage is used, so `dtpipe --help` and `dtpipe validate` stay fast. A
plugin package declares, in its pyproject.toml:

    [project.entry-points."dtpipe.stages"]
    my_filter = "my_package.my_filter"     # a module that follows dtpipe.stage's contract

A plugin cannot replace a built-in stage of the same name; the built-in wins.
"""

from __future__ import annotations

import importlib
from functools import cache
from importlib.metadata import EntryPoint, entry_points

from dtpipe.errors import StageContractError
from dtpipe.stage import Stage

ENTRY_POINT_GROUP = "dtpipe.stages"

# Built-in stages, in pipeline order.
BUILTIN: dict[str, str] = {
    "ingest": "dtpipe.stages.ingest",
    "register": "dtpipe.stages.register",
    "downsample": "dtpipe.stages.downsample",
    "denoise": "dtpipe.stages.denoise",
    "segment": "dtpipe.stages.segment",
    "complete": "dtpipe.stages.complete",
    "mesh": "dtpipe.stages.mesh",
    "decimate": "dtpipe.stages.decimate",
    "export": "dtpipe.stages.export",
}


@cache
def _plugins() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name not in BUILTIN}


def names() -> list[str]:
    """Every stage type: built-ins first, then plugins (by name). Imports nothing."""
    return [*BUILTIN, *sorted(_plugins())]


@cache
def get(type_: str) -> Stage:
    """Load and check stage `type_`; KeyError if no such stage, StageContractError if it is malformed."""
    if type_ in BUILTIN:
        module = importlib.import_module(BUILTIN[type_])
    elif type_ in _plugins():
        ep = _plugins()[type_]
        try:
            module = ep.load()
        except Exception as e:  # a broken plugin must not look like a dtpipe bug
            raise StageContractError(f"stage '{type_}': cannot import plugin {ep.value!r}: {e}") from e
    else:
        raise KeyError(type_)
    return Stage.from_module(type_, module)
