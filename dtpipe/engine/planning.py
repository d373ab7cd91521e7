"""Planning a run: every stage's cache key, and per stage 'cached' or the reason it must run.

    pipeline --plan()--> Plan(steps=[Step(node, key, components, entry, reason, selected), ...])

A key is the hash of its components (`key_components`): the artefact format, the stage's type and
version, dtpipe's version, the stage's parameters (a file parameter by its content), the keys of its
inputs, and for the source stage the scans' names and contents. Paths never count.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dtpipe import __version__
from dtpipe.artifacts import FORMAT as ARTIFACT_FORMAT
from dtpipe.artifacts import ScanFile, ScanFiles
from dtpipe.cache import Cache, Entry, canonical, make_key
from dtpipe.config import Node, Pipeline, did_you_mean
from dtpipe.engine.outputs import previous_summary
from dtpipe.errors import ConfigError


@dataclass
class Step:
    """One stage of a planned run."""

    node: Node
    key: str
    components: dict[str, Any]
    entry: Entry | None  # the complete cache entry for `key`, if there is one
    reason: str | None  # why it will run; None if it will be taken from the cache
    selected: bool = True  # False: outside --until

    @property
    def tag(self) -> str:
        return self.node.tag


@dataclass
class Plan:
    pipeline: Pipeline
    steps: list[Step]
    scans: ScanFiles

    def step(self, tag: str) -> Step:
        return next(s for s in self.steps if s.tag == tag)

    @property
    def to_run(self) -> list[Step]:
        return [s for s in self.steps if s.selected and s.reason is not None]


def plan(
    pipeline: Pipeline,
    cache: Cache,
    *,
    force: Sequence[str] = (),
    from_: str | None = None,
    until: str | None = None,
) -> Plan:
    """Compute every stage's key and decide, per stage, 'cached' or why it must run."""
    _check_tags(pipeline, force, from_, until)
    scans = scan_files(pipeline, cache)
    prev_keys = {s["tag"]: s.get("key") for s in (previous_summary(pipeline.output) or {}).get("stages", [])}
    forced = set(force)
    from_set = set(pipeline.downstream(from_)) if from_ else set()
    selected = set(pipeline.upstream(until)) if until else set(pipeline.tags)
    keys: dict[str, str] = {}
    steps = []
    for node in pipeline.nodes:
        comp = key_components(node, [keys[t] for t in node.inputs], scans, cache)
        key = keys[node.tag] = make_key(comp)
        entry = cache.lookup(node.stage.type, key)
        if node.tag in forced:
            reason: str | None = "forced"
        elif node.tag in from_set:
            reason = f"forced (--from {from_})"
        elif entry is not None:
            reason = None
        else:
            old_key = prev_keys.get(node.tag)
            old = cache.components(node.stage.type, old_key) if old_key else None
            reason = changed(old, comp, cache.state(node.stage.type, key), node.stage.asset_fields)
        steps.append(Step(node, key, comp, entry, reason, node.tag in selected))
    return Plan(pipeline, steps, scans)


def config_hash(pipeline: Pipeline) -> str:
    """The pipeline's resolved configuration (its output folder aside) as 16 hex digits."""
    doc = pipeline.resolved()
    doc.pop("output", None)
    return hashlib.sha256(canonical(doc)).hexdigest()[:16]


def _check_tags(pipeline: Pipeline, force: Sequence[str], from_: str | None, until: str | None) -> None:
    """Refuse a --force, --from or --until that names no stage of `pipeline`."""
    for flag, tags in (
        ("--force", list(force)),
        ("--from", [from_] if from_ else []),
        ("--until", [until] if until else []),
    ):
        for t in tags:
            if t not in pipeline.tags:
                raise ConfigError(
                    f"no stage tagged '{t}'{did_you_mean(t, pipeline.tags)} (tags: {', '.join(pipeline.tags)})",
                    where=flag,
                )


def scan_files(pipeline: Pipeline, cache: Cache) -> ScanFiles:
    """The pipeline's inputs as the source stage takes them, each with its content hash and size."""
    files = tuple(
        ScanFile(n, p, cache.file_hash(p), _size(p))
        for n, p in zip(pipeline.input_names, pipeline.inputs, strict=True)
    )
    return ScanFiles(files=files, units=pipeline.units)  # type: ignore[arg-type]


def key_components(node: Node, input_keys: list[str], scans: ScanFiles, cache: Cache) -> dict[str, Any]:
    """What `node`'s cache key is the hash of (see the module docstring); kept in its entry, so that
    a later plan can say what changed."""
    comp: dict[str, Any] = {
        "format": ARTIFACT_FORMAT,
        "stage": node.stage.type,
        "version": node.stage.version,
        "dtpipe": __version__,
        "params": node.config.model_dump(mode="json"),
        "inputs": input_keys,
    }
    if node.stage.is_source:
        # By file name and content: the same scans keep their key wherever they are read from.
        comp["files"] = [[Path(f.name).name, f.sha256] for f in scans.files]
        comp["units"] = scans.units
    for name in node.stage.asset_fields:  # a file parameter counts by its content, not its path
        path = getattr(node.config, name)
        if path is not None:
            comp["params"][name] = [
                [f.name, cache.file_hash(f) if f.is_file() else None]
                for f in node.stage.asset_files(name, Path(path))
            ]
    return comp


def _size(path: Path) -> int:
    """Bytes of an input: a file's, or a folder's files' (a ROS 2 bag)."""
    if path.is_dir():
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return path.stat().st_size


# --------------------------------------------------------------------------- why a stage runs


def changed(
    old: dict[str, Any] | None, new: dict[str, Any], entry_state: str, assets: Sequence[str] = ()
) -> str:
    """Why a stage whose key is not in the cache must run, compared with the last run's key.

    old, new    : the last run's key components (None: unknown) and this run's
    entry_state : what the cache holds under the new key (absent, incomplete, ...)
    assets      : the stage's file parameters, told apart by file name
    """
    if old is None:
        return "not in cache" if entry_state == "absent" else f"cache entry {entry_state}"
    if old == new:
        return "cache entry missing" if entry_state == "absent" else f"cache entry {entry_state}"
    why = []
    if old.get("version") != new["version"]:
        why.append(f"stage version changed ({old.get('version')} -> {new['version']})")
    why += _param_changes(old.get("params", {}), new["params"], assets)
    if old.get("files") != new.get("files") or old.get("units") != new.get("units"):
        why.append("input changed" + _file_diff(old, new))
    if old.get("inputs") != new["inputs"]:
        why.append("upstream changed")
    if old.get("dtpipe") != new["dtpipe"] and not why:
        why.append(f"dtpipe version changed ({old.get('dtpipe')} -> {new['dtpipe']})")
    return ", ".join(why) or "key changed"


def _param_changes(op: dict[str, Any], np_: dict[str, Any], assets: Sequence[str]) -> list[str]:
    """The parameters that differ: a file parameter as the files that changed, one other parameter
    with its old and new values, several by name."""
    why = []
    diff = [k for k in sorted(set(op) | set(np_)) if op.get(k, "<unset>") != np_.get(k, "<unset>")]
    for k in [k for k in diff if k in assets]:
        diff.remove(k)
        names = [_asset_names(op.get(k)), _asset_names(np_.get(k))]
        if names[0] is not None and names[0] == names[1]:
            files = [b[0] for a, b in zip(op[k], np_[k], strict=True) if a != b]
            why.append(f"{k} file changed ({', '.join(files)})")
        else:
            why.append(f"param {k} changed")
    if len(diff) == 1:
        k = diff[0]
        why.append(f"param {k} changed ({_short(op.get(k))} -> {_short(np_.get(k))})")
    elif diff:
        why.append(f"params {', '.join(diff)} changed")
    return why


def _asset_names(v: Any) -> list[str] | None:
    """The file names in an asset parameter's key part ([[name, sha256], ...]), if it is one."""
    if isinstance(v, list) and all(isinstance(f, list) and len(f) == 2 for f in v):
        return [f[0] for f in v]
    return None


def _short(v: Any) -> str:
    s = json.dumps(v) if not isinstance(v, str) else v
    return s if len(s) <= 40 else s[:37] + "..."


def _file_diff(old: dict[str, Any], new: dict[str, Any]) -> str:
    if old.get("units") != new.get("units"):
        return f" (units {old.get('units')} -> {new.get('units')})"
    o = dict(map(tuple, old.get("files") or []))
    n = dict(map(tuple, new.get("files") or []))
    parts = []
    for label, names in (
        ("added", [k for k in n if k not in o]),
        ("removed", [k for k in o if k not in n]),
        ("modified", [k for k in n if k in o and o[k] != n[k]]),
    ):
        if names:
            parts.append(f"{label} {', '.join(names[:3])}{' ...' if len(names) > 3 else ''}")
    return f" ({'; '.join(parts)})" if parts else ""
