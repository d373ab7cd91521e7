"""The stage contract.

A stage is a module with:

    VERSION = 1                        # bump when the output for the same inputs and config changes
    TAKES = (In(PointCloud, "cloud"),) # input ports, matched in order with the stage's `inputs`
    GIVES = PointCloud                 # output artefact type
    class Config(StageConfig): ...     # frozen, typed; every field has a default, bounds and a description
    def run(inputs, config): ...       # pure: artefacts in, artefact out, no file I/O
    def memory(inputs, config): ...    # optional: (bytes, what, fix): what the stage adds at its peak,
                                       # estimated from counts, so that a run with a memory budget
                                       # refuses it before it starts, saying what to change;
                                       # `budget()` tells `run` what it may use

A parameter typed `AssetPath` (model weights, a lookup table) names a file: relative paths are taken
from the pipeline file's folder, and the cache key holds the file's name and SHA-256, not its path.
The module docstring's first line is the stage's one-line help. A stage logs warnings with
`logging.getLogger("dtpipe.stages.<type>")` (built-ins use `__name__`) and may report progress with
`dtpipe.progress.track`; the engine records both. Only a source stage (one taking `ScanFiles`) reads
files, and only the scan files the engine has resolved and hashed.
"""

from __future__ import annotations

import inspect
import types
import typing
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import annotated_types
from pydantic import BaseModel, ConfigDict
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from dtpipe.artifacts import Artifact, ArtifactType, ScanFiles, type_name
from dtpipe.errors import StageContractError


class _Asset:
    """Marks a config field as a file whose content, not path, enters the cache key, with the files
    of the same stem and the suffixes in `beside` (a model's .json description beside its weights)."""

    def __init__(self, beside: tuple[str, ...] = ()) -> None:
        self.beside = beside

    def __repr__(self) -> str:
        return "AssetPath"

    def files(self, path: Path) -> list[Path]:
        """`path` and the files beside it that count with it, whether they exist or not."""
        return [path, *(path.with_suffix(s) for s in self.beside if path.with_suffix(s) != path)]


AssetPath = Annotated[Path, _Asset()]


def asset_path(*beside: str) -> Any:
    """AssetPath whose key also holds the files beside it with these suffixes, e.g.
    `asset_path(".safetensors", ".json")` for a model stored as two files."""
    return Annotated[Path, _Asset(tuple(beside))]


_provenance: ContextVar[dict[str, Any] | None] = ContextVar("dtpipe_provenance", default=None)


def provenance() -> dict[str, Any]:
    """Where the running stage's output comes from, for stages that write it into files (export):
    run_id (the run that computes it), config_hash (that run's, as in its summary.json), pipeline,
    key (its cache key: the hash of every config and input upstream), dtpipe version and sources
    ([file name, sha256] of the scans). Empty outside a run.
    """
    return dict(_provenance.get() or {})


@contextmanager
def _setting(var: ContextVar, value: Any) -> Iterator[None]:
    token = var.set(value)
    try:
        yield
    finally:
        var.reset(token)


def providing(info: dict[str, Any]):
    """(engine) Make `info` what `provenance()` returns inside the block."""
    return _setting(_provenance, info)


_budget: ContextVar[int | None] = ContextVar("dtpipe_budget", default=None)


def budget() -> int | None:
    """Bytes the running stage may add to what the process holds, under the run's memory budget
    (`memory:` in the pipeline, `--memory`); None without one. A stage that can work in pieces
    (denoise by tiles) sizes them by it."""
    return _budget.get()


def budgeted(allowed: int | None):
    """(engine) Make `allowed` what `budget()` returns inside the block."""
    return _setting(_budget, allowed)


class StageConfig(BaseModel):
    """Base of every stage's Config: frozen, unknown keys rejected, defaults validated too."""

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


@dataclass(frozen=True)
class In:
    """One input port of a stage."""

    type: ArtifactType
    name: str
    optional: bool = False
    doc: str = ""


@dataclass(frozen=True)
class Param:
    """One configuration field, as the CLI and the docs show it."""

    name: str
    type: str
    default: Any
    bounds: str
    doc: str
    required: bool

    @classmethod
    def from_field(cls, name: str, f: FieldInfo) -> Param:
        """How a pydantic field `name` shows: its type, default, bounds and description."""
        bounds = []
        for m in f.metadata:
            for attr, sym in _BOUNDS.items():
                if isinstance(m, annotated_types.BaseMetadata) and getattr(m, attr, None) is not None:
                    bounds.append(f"{sym} {getattr(m, attr)}")
            if isinstance(m, annotated_types.MinLen):
                bounds.append("non-empty" if m.min_length == 1 else f"at least {m.min_length} items")
        extra = f.json_schema_extra if isinstance(f.json_schema_extra, dict) else {}
        if "shown_default" in extra:  # a default computed where dtpipe is installed, e.g. a shipped file
            default = extra["shown_default"]
        elif f.default_factory is not None:
            default = f.default_factory()  # type: ignore[call-arg]
            if isinstance(default, BaseModel):
                default = default.model_dump()
        else:
            default = None if f.default is PydanticUndefined else f.default
        return cls(
            name, _type_str(f.annotation), default, ", ".join(bounds), f.description or "", f.is_required()
        )


@dataclass(frozen=True)
class Stage:
    """A loaded stage: what the engine knows about a stage module."""

    type: str
    version: int
    config: type[StageConfig]
    takes: tuple[In, ...]
    gives: ArtifactType
    run: Callable[[tuple[Artifact | None, ...], Any], Artifact]
    doc: str  # one line
    details: str  # the rest of the docstring
    module: str  # where it is defined (its logger name, for plugins outside dtpipe.stages)
    memory: Callable[[tuple[Artifact | None, ...], Any], tuple[int, str, str]] | None = None

    @property
    def is_source(self) -> bool:
        return len(self.takes) == 1 and self.takes[0].type is ScanFiles

    @property
    def seeded(self) -> bool:
        return "seed" in self.config.model_fields

    @property
    def asset_fields(self) -> list[str]:
        """Names of the config fields typed AssetPath."""
        return [n for n, f in self.config.model_fields.items() if _asset_of(f) is not None]

    def asset_files(self, name: str, path: Path) -> list[Path]:
        """The files whose content stands for asset field `name` set to `path`."""
        marker = _asset_of(self.config.model_fields[name])
        return marker.files(path) if marker is not None else [path]

    def parameters(self) -> list[Param]:
        return [Param.from_field(name, f) for name, f in self.config.model_fields.items()]

    def signature(self) -> str:
        ins = ", ".join(f"{p.name}: {type_name(p.type)}{'?' if p.optional else ''}" for p in self.takes)
        return f"({ins}) -> {type_name(self.gives)}"

    @classmethod
    def from_module(cls, type_: str, module: types.ModuleType) -> Stage:
        """Check `module` against the contract above and describe it; StageContractError if it does not fit."""
        where = f"stage '{type_}' ({module.__name__})"

        def need(attr: str, ok: Callable[[Any], bool], what: str) -> Any:
            if not hasattr(module, attr) or not ok(getattr(module, attr)):
                raise StageContractError(f"{where}: expected module attribute {attr} = {what}")
            return getattr(module, attr)

        version = need(
            "VERSION", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1, "an int >= 1"
        )
        config = need(
            "Config", lambda c: isinstance(c, type) and issubclass(c, StageConfig), "a StageConfig subclass"
        )
        takes = need(
            "TAKES",
            lambda t: isinstance(t, tuple) and all(isinstance(p, In) for p in t),
            "a tuple of In(...)",
        )
        gives = need("GIVES", lambda g: g is not None, "an artefact type")
        run = need("run", callable, "a function run(inputs, config)")
        if len(inspect.signature(run).parameters) != 2:
            raise StageContractError(
                f"{where}: expected run(inputs, config), got run{inspect.signature(run)}"
            )
        if not config.model_config.get("frozen"):
            raise StageContractError(f"{where}: Config must be frozen (inherit StageConfig's model_config)")
        for name, f in config.model_fields.items():
            if not f.description:
                raise StageContractError(
                    f"{where}: Config.{name} needs a one-line description (Field(description=...))"
                )
            if f.is_required():
                raise StageContractError(f"{where}: Config.{name} needs a default")
        doc = (module.__doc__ or "").strip()
        if not doc:
            raise StageContractError(
                f"{where}: the module needs a docstring; its first line is the stage's help"
            )
        first, _, rest = doc.partition("\n")
        if isinstance(module, types.ModuleType):
            name = module.__name__
        else:  # a plugin may point its entry point at a class or namespace that follows the contract
            name = f"{module.__module__}.{getattr(module, '__qualname__', type_)}"
        memory = getattr(module, "memory", None)
        if memory is not None and (not callable(memory) or len(inspect.signature(memory).parameters) != 2):
            raise StageContractError(f"{where}: expected memory(inputs, config) -> (bytes, what, fix), or none")
        return cls(type_, version, config, takes, gives, run, first.strip(), inspect.cleandoc(rest), name, memory)


def _asset_of(f: FieldInfo) -> _Asset | None:
    return next((m for m in f.metadata if isinstance(m, _Asset)), None) or _asset_marker(f.annotation)


def _asset_marker(annotation: Any) -> _Asset | None:
    """The AssetPath marker of `annotation`, possibly inside a union such as `AssetPath | None`."""
    if typing.get_origin(annotation) is Annotated:
        return next((m for m in annotation.__metadata__ if isinstance(m, _Asset)), None)
    return next(filter(None, map(_asset_marker, typing.get_args(annotation))), None)


def _marks_asset(annotation: Any) -> bool:
    """True if `annotation` is AssetPath, possibly inside a union such as `AssetPath | None`."""
    return _asset_marker(annotation) is not None


def _type_str(annotation: Any) -> str:
    if typing.get_origin(annotation) is Annotated:
        return "path" if _marks_asset(annotation) else _type_str(typing.get_args(annotation)[0])
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return " | ".join(str(a) for a in typing.get_args(annotation))
    if origin in (typing.Union, types.UnionType):
        return " | ".join(_type_str(a) for a in typing.get_args(annotation))
    if origin in (list, tuple, Sequence):
        args = [a for a in typing.get_args(annotation) if a is not Ellipsis]
        return f"list[{_type_str(args[0])}]" if args else "list"
    if annotation is type(None):
        return "null"
    return getattr(annotation, "__name__", str(annotation))


_BOUNDS = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
