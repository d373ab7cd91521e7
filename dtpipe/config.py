"""Pipeline files: YAML in PDAL's shape -> a validated, typed `Pipeline`.

    name: workshop
    inputs: [scans/*.pcd]          # paths and globs, relative to this file
    units: m                       # units of the scan coordinates: mm, cm, m, in, ft
    output: out                    # relative to this file; `dtpipe run --output DIR` overrides it
    stages:
      - type: ingest
      - type: denoise              # tag defaults to the type; inputs default to the previous stage
        radius: 0.05
      - type: export
        inputs: [denoise]

Every mistake becomes one `ConfigError` that names the file, the line and the key, for example
``workshop.yaml:14: stages[3] (denoise): unknown key 'radus'; did you mean 'radius'?``.
"""

from __future__ import annotations

import difflib
import glob
import os
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dtpipe import registry
from dtpipe.artifacts import ArtifactType, Collection, Files, connection, is_collection, type_name
from dtpipe.errors import ConfigError, shown
from dtpipe.io import is_bag_folder
from dtpipe.stage import Stage, StageConfig

Units = Literal["mm", "cm", "m", "in", "ft"]
TAG_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
STAGE_KEYS = ("type", "tag", "inputs")


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class RecordOptions(_Strict):
    """The `record:` section: what goes into OUTPUT/run.mcap."""

    max_points: int = Field(
        200_000, ge=1, description="Clouds with more points are recorded randomly downsampled to this many."
    )


class PipelineFile(_Strict):
    """Top-level keys of a pipeline file."""

    name: str = Field(min_length=1, description="Name of the pipeline, shown in records and summaries.")
    description: str = Field("", description="Free text about the pipeline.")
    inputs: list[str] = Field(
        min_length=1, description="Scan files and globs, relative to the pipeline file."
    )
    units: Units = Field("m", description="Units of the scan coordinates; converted to metres on ingest.")
    output: str = Field("out", description="Output folder, relative to the pipeline file.")
    cache: str | None = Field(
        None, description="Cache folder, relative to the pipeline file (default: ~/.cache/dtpipe)."
    )
    record: RecordOptions = Field(default_factory=RecordOptions, description="What the MCAP record holds.")
    memory: str | None = Field(
        None,
        description="Memory budget of a run, e.g. 8G: a stage that would need more stops before it starts, saying what to change (--memory overrides).",
    )
    stages: list[Any] = Field(min_length=1, description="The stages, in order; see `dtpipe stages`.")


@dataclass(frozen=True)
class Node:
    """One stage of a pipeline, validated and wired."""

    index: int
    tag: str
    stage: Stage
    config: StageConfig
    inputs: tuple[str, ...]  # upstream tags, as written; empty for a source stage
    links: tuple[str, ...]  # per input: "direct", "map" (run once per item) or "wrap"
    ports: tuple[int, ...]  # per input: the index of the port (in stage.takes) it feeds
    gives: ArtifactType  # what this node outputs (a Collection when mapped)
    line: int

    @property
    def mapped(self) -> bool:
        return "map" in self.links

    @property
    def label(self) -> str:
        return f"stages[{self.index}] ({self.tag})"


@dataclass(frozen=True)
class Pipeline:
    """A validated pipeline. Paths are absolute; `input_names` are as users see them (relative)."""

    name: str
    file: Path
    inputs: tuple[Path, ...]
    input_names: tuple[str, ...]
    units: str
    output: Path
    cache: Path | None
    record: RecordOptions
    nodes: tuple[Node, ...]
    description: str = ""
    memory: int | None = None  # bytes: the run's memory budget

    @property
    def tags(self) -> list[str]:
        return [n.tag for n in self.nodes]

    def node(self, tag: str) -> Node:
        for n in self.nodes:
            if n.tag == tag:
                return n
        raise KeyError(tag)

    def downstream(self, tag: str) -> list[str]:
        """`tag` and every stage that depends on it, in pipeline order."""
        hit = {tag}
        for n in self.nodes:
            if any(i in hit for i in n.inputs):
                hit.add(n.tag)
        return [t for t in self.tags if t in hit]

    def upstream(self, tag: str) -> list[str]:
        """`tag` and every stage it depends on, in pipeline order."""
        need = {tag}
        for n in reversed(self.nodes):
            if n.tag in need:
                need.update(n.inputs)
        return [t for t in self.tags if t in need]

    def resolved(self, *, portable: bool = False) -> dict[str, Any]:
        """The pipeline with every default filled in, as written to OUTPUT/config.resolved.yaml.
        portable: with no absolute path, as the record keeps it (no output folder; a file a stage
        parameter names, such as a model, by its file name: the cache key holds its content)."""
        stages = []
        for n in self.nodes:
            entry: dict[str, Any] = {"type": n.stage.type, "tag": n.tag}
            if n.inputs:
                entry["inputs"] = list(n.inputs)
            entry.update(n.config.model_dump(mode="json"))
            for name in n.stage.asset_fields if portable else ():
                if entry.get(name) is not None:
                    entry[name] = Path(entry[name]).name
            stages.append(entry)
        doc = {
            "name": self.name,
            "description": self.description,
            "inputs": list(self.input_names),
            "units": self.units,
            "output": str(self.output),
            "record": self.record.model_dump(mode="json"),
            "stages": stages,
        }
        if portable:
            del doc["output"]
        return doc


# --------------------------------------------------------------------------- YAML with line numbers


class _Lines:
    """Line numbers (1-based) of every key and value in a YAML document, by path."""

    def __init__(self, node: yaml.Node | None) -> None:
        self.key: dict[tuple, int] = {}
        self.value: dict[tuple, int] = {(): 1}
        self.duplicates: list[tuple[tuple, int]] = []
        if node is not None:
            self._walk(node, ())

    def _walk(self, node: yaml.Node, path: tuple) -> None:
        self.value[path] = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for k, v in node.value:
                kp = path + (k.value,)
                if k.value in seen:
                    self.duplicates.append((kp, k.start_mark.line + 1))
                seen.add(k.value)
                self.key[kp] = k.start_mark.line + 1
                self._walk(v, kp)
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                self._walk(v, path + (i,))

    def of(self, path: tuple, *, key: bool = False) -> int:
        """Line of `path` (its key when `key`), else of its nearest ancestor."""
        p = tuple(path)
        while p:
            if key and p in self.key:
                return self.key[p]
            if p in self.value:
                return self.value[p]
            p = p[:-1]
        return 1


# A pipeline is a few hundred YAML nodes. Aliases may share blocks, but never expand past this
# (a 400-byte "billion laughs" file would otherwise take gigabytes before its first message).
MAX_NODES = 100_000
MAX_BYTES = 1 << 20  # of a pipeline file


def _expanded_size(node: yaml.Node, file: str) -> int:
    """How many nodes `node` stands for with every alias expanded; linear in the file, not the
    expansion. Raises ConfigError for an alias inside itself or past MAX_NODES."""
    sizes: dict[int, int] = {}
    open_: set[int] = set()

    def size(n: yaml.Node) -> int:
        if id(n) in sizes:
            return sizes[id(n)]
        if id(n) in open_:
            raise ConfigError("an alias refers to the node it is inside (a recursive alias)", file=file,
                              line=n.start_mark.line + 1)  # fmt: skip
        open_.add(id(n))
        if isinstance(n, yaml.MappingNode):
            total = 1 + sum(size(k) + size(v) for k, v in n.value)
        elif isinstance(n, yaml.SequenceNode):
            total = 1 + sum(size(v) for v in n.value)
        else:
            total = 1
        open_.discard(id(n))
        if total > MAX_NODES:
            raise ConfigError(f"aliases expand this file past {MAX_NODES:,} values; a pipeline needs a few "
                              "hundred (write the blocks out, or share fewer)", file=file,
                              line=n.start_mark.line + 1)  # fmt: skip
        sizes[id(n)] = total
        return total

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10_000))
    try:
        return size(node)
    except RecursionError:
        raise ConfigError("nested too deeply to be a pipeline", file=file) from None
    finally:
        sys.setrecursionlimit(limit)


def _load_yaml(text: str, file: str) -> tuple[Any, _Lines]:
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        if node is not None:
            _expanded_size(node, file)
        data = yaml.safe_load(text)
    except RecursionError:
        raise ConfigError("nested too deeply to be a pipeline", file=file) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(
            f"not valid YAML: {problem}", file=file, line=mark.line + 1 if mark else None
        ) from None
    return data, _Lines(node)


# --------------------------------------------------------------------------- messages


def did_you_mean(word: str, options: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(word), list(options), n=1, cutoff=0.6)
    return f"; did you mean '{close[0]}'?" if close else ""


def _fmt(v: Any) -> str:
    return repr(v) if isinstance(v, str) else str(v)


def _num(v: Any) -> str:
    """Bounds as written: 0 rather than 0.0."""
    return str(int(v)) if isinstance(v, float) and v.is_integer() else str(v)


_KIND = {
    "float": "a number",
    "int": "an integer",
    "bool": "true or false",
    "string": "a string",
    "list": "a list",
    "dict": "a mapping",
    "tuple": "a list",
}
_CMP = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}


def _message(err: Mapping[str, Any], valid_keys: Sequence[str]) -> str:
    """One pydantic error -> dtpipe's wording."""
    loc = [x for x in err["loc"] if not (isinstance(x, str) and x.startswith(("function-", "literal[")))]
    key = (
        "".join(f"[{x}]" if isinstance(x, int) else (f".{x}" if i else str(x)) for i, x in enumerate(loc))
        or "value"
    )
    kind, found, ctx = err["type"], err.get("input"), err.get("ctx") or {}
    if kind in ("extra_forbidden", "missing"):
        word = str(loc[-1]) if loc else key
        if kind == "missing":
            return f"missing required key '{word}'"
        hint = did_you_mean(word, valid_keys) or (
            f"; valid keys: {', '.join(valid_keys)}" if valid_keys else ""
        )
        return f"unknown key '{word}'{hint}"
    if kind in _CMP:
        bound = next(iter(ctx.values()))
        return f"'{key}' must be {_CMP[kind]} {_num(bound)}, got {_fmt(found)}"
    if kind == "literal_error":
        opts = re.findall(r"'([^']*)'", str(ctx.get("expected", "")))
        return f"'{key}' must be one of {', '.join(opts)}; got {_fmt(found)}{did_you_mean(str(found), opts)}"
    if kind in ("too_short", "too_long"):
        n = ctx.get("min_length", ctx.get("max_length"))
        return f"'{key}' must have {'at least' if kind == 'too_short' else 'at most'} {n} item(s), got {_fmt(found)}"
    if kind == "int_from_float":
        return f"'{key}' must be an integer, got {_fmt(found)}"
    if kind == "string_pattern_mismatch":
        return f"'{key}' must match {ctx.get('pattern')} (a plain name: letters, digits, _ . -), got {_fmt(found)}"
    base = kind.split("_")[0]
    if base in _KIND:
        return f"'{key}' must be {_KIND[base]}, got {_fmt(found)}"
    return f"'{key}': {err['msg']}, got {_fmt(found)}"


# --------------------------------------------------------------------------- loading


class _Source:
    """Where a piece of configuration came from: the file (with lines) or a --set override."""

    def __init__(self, file: str, lines: _Lines | None, overrides: dict[tuple, str], base: Path | None = None,
                 here: Path | None = None) -> None:  # fmt: skip
        self.file, self.lines, self.overrides = file, lines, overrides
        self.base = base or Path.cwd()
        self.here = here or Path.cwd()  # where the command line's relative paths start

    def base_of(self, path: tuple) -> Path:
        """The folder a relative path at `path` is relative to: the command line's (`here`) for a
        --set value (as for --input), the pipeline file's for one in the file."""
        if any(tuple(path[: len(p)]) == p for p in self.overrides):
            return self.here
        return self.base

    def error(self, message: str, path: tuple, where: str | None, *, key: bool = False) -> ConfigError:
        for p, text in self.overrides.items():
            if tuple(path[: len(p)]) == p:
                return ConfigError(message, file=f"--set {text}", where=where)
        line = self.lines.of(path, key=key) if self.lines is not None else None
        return ConfigError(message, file=self.file, line=line, where=where)


def _apply_overrides(data: dict, overrides: Sequence[str]) -> dict[tuple, str]:
    """Apply `tag.key=value` (stage parameter) and `key=value` / `record.key=value` (top level) to `data`."""
    applied: dict[tuple, str] = {}
    stages = data.get("stages") if isinstance(data.get("stages"), list) else []
    tags = {}
    for i, s in enumerate(stages):
        if isinstance(s, dict):
            tags.setdefault(str(s.get("tag", s.get("type"))), i)
    for text in overrides:
        lhs, eq, rhs = text.partition("=")
        if not eq or not lhs.strip():
            raise ConfigError(
                "expected tag.param=value, for example denoise.radius=0.05", file=f"--set {text}"
            )
        try:
            node = yaml.compose(rhs, Loader=yaml.SafeLoader) if rhs.strip() else None
            if node is not None:
                _expanded_size(node, f"--set {text}")
            value = yaml.safe_load(rhs) if rhs.strip() else ""
        except yaml.YAMLError:
            value = rhs
        head, dot, rest = lhs.strip().partition(".")
        if dot and head in tags:
            if "." in rest:
                raise ConfigError(f"stage parameters are flat; got '{rest}'", file=f"--set {text}")
            stages[tags[head]][rest] = value
            applied[("stages", tags[head], rest)] = text
        elif dot and head == "record":
            data.setdefault("record", {})
            if not isinstance(data["record"], dict):
                data["record"] = {}
            data["record"][rest] = value
            applied[("record", rest)] = text
        elif not dot and head in PipelineFile.model_fields and head != "stages":
            data[head] = value
            applied[(head,)] = text
        else:
            hint = did_you_mean(head, list(tags) + ["record"]) or f"; tags are: {', '.join(tags)}"
            raise ConfigError(f"no stage tagged '{head}'{hint}", file=f"--set {text}")
    return applied


def load(
    path: str | Path,
    *,
    overrides: Sequence[str] = (),
    output: str | Path | None = None,
    inputs: Sequence[str | Path] | None = None,
    here: str | Path | None = None,
    memory: str | None = None,
) -> Pipeline:
    """Read, validate and wire the pipeline file at `path`.

    overrides : `--set` strings, applied before validation; a file they name is relative to `here`.
    output : replaces the file's `output` (relative to `here`, as on the command line).
    inputs : replaces the file's `inputs`: paths or globs relative to `here` (`--input`, and batch
        runs, which give each folder's scans this way).
    here : the folder the command line was given in (default: the current one; a batch worker runs
        elsewhere).
    memory : replaces the file's `memory` budget (`--memory`), e.g. "8G".
    """
    here = Path(here) if here is not None else Path.cwd()
    path = Path(path)
    file = str(path)
    try:
        if not path.is_file():
            what = "a folder" if path.is_dir() else _special(path) if path.exists() else None
            raise ConfigError(f"is {what}; give the pipeline's YAML file" if what else "no such pipeline file",
                              file=file)  # fmt: skip
        if path.stat().st_size > MAX_BYTES:
            raise ConfigError(f"{path.stat().st_size:,} bytes; a pipeline file is a few KB (at most "
                              f"{MAX_BYTES:,})", file=file)  # fmt: skip
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"not UTF-8 text (byte {e.start}); save the pipeline as UTF-8", file=file) from None
    except OSError as e:
        raise ConfigError(
            f"cannot read the pipeline file ({e.strerror}); check its permissions", file=file
        ) from None
    data, lines = _load_yaml(text, file)
    if lines.duplicates:
        p, line = lines.duplicates[0]
        raise ConfigError(f"key '{p[-1]}' appears twice", file=file, line=line, where=_where(p, data))
    if not isinstance(data, dict):
        raise ConfigError("expected a mapping with keys name, inputs, stages, ...", file=file, line=1)
    if inputs is not None:
        data["inputs"] = [str(p) for p in inputs]
    src = _Source(file, lines, _apply_overrides(data, overrides), path.resolve().parent, here)

    try:
        top = PipelineFile.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        loc = tuple(err["loc"])
        valid = list(PipelineFile.model_fields) if len(loc) == 1 else list(RecordOptions.model_fields)
        raise src.error(
            _message(err, valid), loc, _where(loc[:-1], data) or None, key=err["type"] == "extra_forbidden"
        ) from None

    base = path.resolve().parent
    if inputs is not None:
        files, names = _resolve_inputs([str(p) for p in inputs], here, _Source("--input", None, {}))
    else:
        files, names = _resolve_inputs(top.inputs, base, src)
    out = (here / output).resolve() if output is not None else (base / top.output).resolve()
    cache = (base / top.cache).resolve() if top.cache else None
    budget = _budget(memory, "--memory") if memory is not None else _budget(top.memory, src, ("memory",))
    nodes = _wire(top.stages, src)
    return Pipeline(
        name=top.name,
        file=path.resolve(),
        inputs=files,
        input_names=names,
        units=top.units,
        output=out,
        cache=cache,
        record=top.record,
        nodes=nodes,
        description=top.description,
        memory=budget,
    )


def _budget(text: str | None, src: _Source | str, loc: tuple = ()) -> int | None:
    """Bytes of a memory budget written like 8G or 512M; ConfigError naming where it was written."""
    if text is None:
        return None
    from dtpipe.cache import parse_size
    from dtpipe.errors import CacheError

    try:
        size = parse_size(str(text))
    except CacheError:
        size = 0
    if size < 1 << 26:
        found = f"memory {text!r}: write a budget like 8G or 512M (at least 64M)"
        raise src.error(found, loc, "memory") if isinstance(src, _Source) else ConfigError(found, where=src)
    return size


def _where(path: tuple, data: Any) -> str:
    """'stages[3] (denoise)' for a path inside a stage, 'record' for one inside record, '' at top level."""
    if len(path) >= 2 and path[0] == "stages":
        i = path[1]
        s = data.get("stages", [None] * (i + 1))[i] if isinstance(data, dict) else None
        tag = (s.get("tag") or s.get("type")) if isinstance(s, dict) else None
        return f"stages[{i}] ({tag})" if tag else f"stages[{i}]"
    if len(path) >= 2 and path[0] == "inputs":
        return f"inputs[{path[1]}]"
    return ".".join(str(p) for p in path)


def _special(p: Path) -> str:
    """What kind of file system entry `p` is, when it is not a regular file or folder."""
    import stat

    try:
        mode = p.stat().st_mode
    except OSError as e:
        return f"unreadable ({e.strerror})" if p.is_symlink() or p.exists() else "a dangling link"
    for test, name in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):  # fmt: skip
        if test(mode):
            return name
    return "not a regular file"


def _display(p: Path, base: Path) -> str:
    try:
        return p.relative_to(base).as_posix()
    except ValueError:
        return p.as_posix()


def _resolve_inputs(
    patterns: Sequence[str], base: Path, src: _Source
) -> tuple[tuple[Path, ...], tuple[str, ...]]:
    found: dict[Path, None] = {}
    for i, pat in enumerate(patterns):
        full = os.path.join(base, os.path.expanduser(pat))
        named = {Path(m).resolve(): Path(m) for m in sorted(glob.glob(full, recursive=True))}
        matches = sorted(named)
        where = f"inputs[{i}]"
        if not matches:
            raise src.error(f"'{pat}' matches no file (looked in {base})", ("inputs", i), where)
        for m in matches:
            bag = is_bag_folder(m)  # a ROS 2 bag folder is one input
            if m.is_dir() and not bag:
                if glob.has_magic(pat):
                    continue
                raise src.error(
                    f"'{pat}' is a folder; name its scans, for example '{pat}/*.e57'", ("inputs", i), where
                )
            if not m.is_file() and not bag:  # a FIFO, device or socket would hang or never end; a dangling link
                raise src.error(
                    f"'{_display(named[m].absolute(), base)}' is {_special(m)}, not a scan file; "
                    "dtpipe reads regular files only",
                    ("inputs", i),
                    where,
                )
            try:
                str(m).encode("utf-8")
            except UnicodeEncodeError:  # summary.json, the record and the USD must name it
                name = shown(_display(named[m].absolute(), base))
                raise src.error(f"'{name}': the file name is not UTF-8; rename it", ("inputs", i), where) from None
            found[m] = None
        if not any(m in found for m in matches):
            raise src.error(f"'{pat}' matches only folders, no scan file", ("inputs", i), where)
    files = tuple(found)
    return files, tuple(_display(p, base) for p in files)


def _wire(entries: list[Any], src: _Source) -> tuple[Node, ...]:
    """Validate each stage entry against its stage's Config and connect it to the earlier stages."""
    nodes: list[Node] = []
    by_tag: dict[str, Node] = {}
    for i, entry in enumerate(entries):
        path, where = ("stages", i), _label(entry, i)
        _check_mapping(entry, i, src)
        stage = _stage_of(entry, i, src, where)
        tag = _tag_of(entry, src, path, where)
        _check_new_tag(tag, by_tag, src, path, where)
        config = _config_of(entry, stage, src, path, where)
        config = _with_files(config, stage, src, path, where)
        ups = _inputs_of(entry, i, nodes, stage, src, where)
        _check_earlier(ups, entries, i, by_tag, src, where)
        links, ports = _connect(ups, [by_tag[up].gives for up in ups], stage, src, path, where)
        _check_fed(stage, ports, src, path, where)
        gives = Collection[stage.gives] if "map" in links else stage.gives  # type: ignore[valid-type]
        node = Node(i, tag, stage, config, tuple(ups), tuple(links), tuple(ports), gives, src.lines.of(path))
        nodes.append(node)
        by_tag[tag] = node
    return tuple(nodes)


def _label(entry: Any, i: int) -> str:
    """How errors name a stage entry: `stages[3] (denoise)`, or `stages[3]` while it has no usable tag."""
    tag = entry.get("tag", entry.get("type")) if isinstance(entry, dict) else None
    return f"stages[{i}] ({tag})" if isinstance(tag, str) else f"stages[{i}]"


def _check_mapping(entry: Any, i: int, src: _Source) -> None:
    if not isinstance(entry, dict):
        raise src.error(f"expected a mapping with a 'type', got {_fmt(entry)}", ("stages", i), f"stages[{i}]")


def _stage_of(entry: dict, i: int, src: _Source, where: str) -> Stage:
    """The registered stage that the entry's `type` names."""
    known = registry.names()
    type_ = entry.get("type")
    if type_ is None:
        raise src.error(f"missing key 'type' (one of: {', '.join(known)})", ("stages", i), where)
    if not isinstance(type_, str) or type_ not in known:
        hint = did_you_mean(str(type_), known) or f"; stage types are: {', '.join(known)}"
        raise src.error(f"unknown stage type '{type_}'{hint}", ("stages", i, "type"), f"stages[{i}]")
    return registry.get(type_)


def _tag_of(entry: dict, src: _Source, path: tuple, where: str) -> str:
    """The entry's `tag` (default: its type)."""
    tag = entry.get("tag", entry["type"])
    if not isinstance(tag, str) or not TAG_RE.match(tag):
        raise src.error(f"'tag' must be letters, digits, '_' or '-', got {_fmt(tag)}", path + ("tag",), where)
    return tag


def _check_new_tag(tag: str, by_tag: Mapping[str, Node], src: _Source, path: tuple, where: str) -> None:
    if tag in by_tag:
        other = by_tag[tag].index
        raise src.error(
            f"tag '{tag}' is already used by stages[{other}]; give this stage its own 'tag'", path, where
        )


def _config_of(entry: dict, stage: Stage, src: _Source, path: tuple, where: str) -> StageConfig:
    """The entry's parameters validated against the stage's Config."""
    params = {k: v for k, v in entry.items() if k not in STAGE_KEYS}
    try:
        return stage.config.model_validate(params)
    except ValidationError as e:
        err = e.errors()[0]
        valid = [*STAGE_KEYS[1:], *stage.config.model_fields]
        loc = path + tuple(err["loc"])
        raise src.error(_message(err, valid), loc, where, key=err["type"] == "extra_forbidden") from None


def _with_files(config: StageConfig, stage: Stage, src: _Source, path: tuple, where: str) -> StageConfig:
    """`config` with the files its parameters name made absolute (relative to the pipeline file, or to
    the command line for a --set value); each must exist."""
    for name in stage.asset_fields:
        value = getattr(config, name)
        if value is not None:
            base = src.base_of(path + (name,))
            resolved = (base / Path(value).expanduser()).resolve()
            if not resolved.is_file():
                raise src.error(f"'{name}': no such file '{value}' (looked in {base})", path + (name,), where)
            config = config.model_copy(update={name: resolved})
    return config


def _check_earlier(ups: list[str], entries: list[Any], i: int, by_tag: Mapping[str, Node], src: _Source,
                   where: str) -> None:  # fmt: skip
    """Each input names an earlier stage's tag."""
    for up in ups:
        if up not in by_tag:
            later = [e.get("tag", e.get("type")) for e in entries[i:] if isinstance(e, dict)]
            earlier = f"; earlier tags: {', '.join(by_tag) or 'none'}"
            if up in later:
                why, hint = "comes later; inputs must name earlier stages", earlier
            else:
                why, hint = "is not a tag of an earlier stage", did_you_mean(up, by_tag) or earlier
            raise src.error(f"input '{up}' {why}{hint}", ("stages", i, "inputs"), where)


def _connect(ups: list[str], given: list[ArtifactType], stage: Stage, src: _Source, path: tuple,
             where: str) -> tuple[list, list]:  # fmt: skip
    """Per input (tags `ups`, giving `given`): its link ("direct", "map" or "wrap") and the port it feeds.

    Each input feeds the first free port that takes its type, collections first (so `inputs:
    [decimate, denoise]` and `inputs: [denoise, decimate]` wire the same way, and a collection mapped
    over is the stage's main input). A stage runs once per item of at most one Collection input, and
    never when it writes files (each item's run would write the same names).
    """
    links: list = [None] * len(ups)
    ports: list = [None] * len(ups)
    sink = stage.gives is Files
    for k in sorted(range(len(ups)), key=lambda k: not is_collection(given[k])):
        free = [j for j in range(len(stage.takes)) if j not in ports]
        fits = [(j, connection(stage.takes[j].type, given[k])) for j in free]
        j, link = next(
            ((j, lk) for j, lk in fits if lk is not None and not (lk == "map" and ("map" in links or sink))),
            (None, None),
        )
        if j is None:
            mapped = any(lk == "map" for _, lk in fits)
            extra = ""
            if mapped:
                extra = (" (a stage that writes files takes it whole, not once per item; merge the items first, "
                         "e.g. with register)" if sink else " (a stage runs once per item of one input only)")  # fmt: skip
            takes = " or ".join(
                f"port '{stage.takes[m].name}' takes {type_name(stage.takes[m].type)}" for m in free
            )
            raise src.error(
                f"input '{ups[k]}' gives {type_name(given[k])}, but {takes}{extra}", path + ("inputs",), where
            )
        links[k] = link
        ports[k] = j
    return links, ports


def _check_fed(stage: Stage, ports: list, src: _Source, path: tuple, where: str) -> None:
    """Every required port of a non-source stage gets an input."""
    for j, port in enumerate(stage.takes):
        if not stage.is_source and not port.optional and j not in ports:
            raise src.error(
                f"port '{port.name}' ({type_name(port.type)}) gets no input; name a stage that gives one in 'inputs'",
                path + ("inputs",),
                where,
            )


def _inputs_of(entry: dict, i: int, nodes: list[Node], stage: Stage, src: _Source, where: str) -> list[str]:
    path = ("stages", i, "inputs")
    if stage.is_source:
        if "inputs" in entry:
            raise src.error(
                "a source stage reads the pipeline's top-level 'inputs'; remove 'inputs' here", path, where
            )
        return []
    raw = entry.get("inputs")
    if raw is None:
        if not nodes:
            sig = stage.signature()
            raise src.error(
                f"stage takes {sig.split(' ->')[0]} but nothing comes before it; start with a source stage such as 'ingest'",
                ("stages", i),
                where,
            )
        ups = [nodes[-1].tag]
    elif isinstance(raw, str):
        ups = [raw]
    elif isinstance(raw, list) and all(isinstance(x, str) for x in raw):
        ups = list(raw)
    else:
        raise src.error(f"'inputs' must be a tag or a list of tags, got {_fmt(raw)}", path, where)
    required = max(1, sum(1 for p in stage.takes if not p.optional))
    if not required <= len(ups) <= len(stage.takes):
        ports = ", ".join(f"{p.name}{'?' if p.optional else ''}" for p in stage.takes)
        n = str(required) if required == len(stage.takes) else f"{required} to {len(stage.takes)}"
        raise src.error(f"takes {n} input(s) ({ports}), got {len(ups)}", path, where)
    return ups


def validated(model: type[StageConfig], params: Mapping[str, Any]) -> StageConfig:
    """Validate stage parameters outside a pipeline file (tests, scripts); ConfigError on a mistake."""
    try:
        return model.model_validate(dict(params))
    except ValidationError as e:
        err = e.errors()[0]
        raise ConfigError(_message(err, list(model.model_fields))) from None
