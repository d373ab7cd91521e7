"""The engine: for each stage, compute its key, reuse the cached entry or run the stage, persist, record.

    pipeline (config.Pipeline) --plan()--> Plan: one Step per stage, each with its cache key and the
    reason it will run (or None: cached) --execute()--> cache entries, OUTPUT/run.mcap, exported files,
    OUTPUT/summary.json and OUTPUT/config.resolved.yaml

The engine knows no stage by name; it only speaks the stage contract (dtpipe.stage) and artefact
types (dtpipe.artifacts). It never prints: it reports to an `Observer`, which the CLI draws.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import struct
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from dtpipe import __version__, meshes, progress
from dtpipe.artifacts import FORMAT as ARTIFACT_FORMAT
from dtpipe.artifacts import Artifact, Collection, Files, Mesh, ScanFile, ScanFiles, type_name, type_of
from dtpipe.atomic import orphans, write_atomic
from dtpipe.cache import Cache, Entry, canonical, content_digest, make_key
from dtpipe.config import Node, Pipeline
from dtpipe.errors import ConfigError, CorruptEntry, DtpipeError, FileSystemError, OverBudget, StageFailed
from dtpipe.stage import budgeted, providing

SUMMARY = "summary.json"
RESOLVED = "config.resolved.yaml"
RECORD = "run.mcap"


# --------------------------------------------------------------------------- plan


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


def _changed(
    old: dict[str, Any] | None, new: dict[str, Any], entry_state: str, assets: Sequence[str] = ()
) -> str:
    """Why a stage whose key is not in the cache must run, compared with the last run's key."""
    if old is None:
        return "not in cache" if entry_state == "absent" else f"cache entry {entry_state}"
    if old == new:
        return "cache entry missing" if entry_state == "absent" else f"cache entry {entry_state}"
    why = []
    if old.get("version") != new["version"]:
        why.append(f"stage version changed ({old.get('version')} -> {new['version']})")
    op, np_ = old.get("params", {}), new["params"]
    diff = [k for k in sorted(set(op) | set(np_)) if op.get(k, "<unset>") != np_.get(k, "<unset>")]
    for k in [k for k in diff if k in assets]:
        diff.remove(k)
        names = [_asset_names(op.get(k)), _asset_names(np_.get(k))]
        if names[0] is not None and names[0] == names[1]:
            changed = [b[0] for a, b in zip(op[k], np_[k], strict=True) if a != b]
            why.append(f"{k} file changed ({', '.join(changed)})")
        else:
            why.append(f"param {k} changed")
    if len(diff) == 1:
        k = diff[0]
        why.append(f"param {k} changed ({_short(op.get(k))} -> {_short(np_.get(k))})")
    elif diff:
        why.append(f"params {', '.join(diff)} changed")
    if old.get("files") != new.get("files") or old.get("units") != new.get("units"):
        why.append("input changed" + _file_diff(old, new))
    if old.get("inputs") != new["inputs"]:
        why.append("upstream changed")
    if old.get("dtpipe") != new["dtpipe"] and not why:
        why.append(f"dtpipe version changed ({old.get('dtpipe')} -> {new['dtpipe']})")
    return ", ".join(why) or "key changed"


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


def previous_summary(output: Path) -> dict[str, Any] | None:
    """The last run's summary.json in `output`, or None; entries of the wrong shape (a damaged or
    foreign file) are left out, so that nothing later trips on them."""
    try:
        doc = json.loads((output / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict):
        return None
    lists = {"stages": ("tag", "key"), "outputs": ("path", "sha256", "size", "mtime_ns")}
    for name, fields in lists.items():
        items = doc.get(name) if isinstance(doc.get(name), list) else []
        doc[name] = [it for it in items if isinstance(it, dict) and all(f in it for f in fields)]
    return doc


def plan(
    pipeline: Pipeline,
    cache: Cache,
    *,
    force: Sequence[str] = (),
    from_: str | None = None,
    until: str | None = None,
) -> Plan:
    """Compute every stage's key and decide, per stage, 'cached' or why it must run."""
    for flag, tags in (
        ("--force", list(force)),
        ("--from", [from_] if from_ else []),
        ("--until", [until] if until else []),
    ):
        for t in tags:
            if t not in pipeline.tags:
                from dtpipe.config import did_you_mean

                raise ConfigError(
                    f"no stage tagged '{t}'{did_you_mean(t, pipeline.tags)} (tags: {', '.join(pipeline.tags)})",
                    where=flag,
                )
    files = tuple(
        ScanFile(n, p, cache.file_hash(p), _size(p))
        for n, p in zip(pipeline.input_names, pipeline.inputs, strict=True)
    )
    scans = ScanFiles(files=files, units=pipeline.units)  # type: ignore[arg-type]
    prev = previous_summary(pipeline.output)
    prev_keys = {s["tag"]: s.get("key") for s in (prev or {}).get("stages", [])}
    forced = set(force)
    from_set = set(pipeline.downstream(from_)) if from_ else set()
    selected = set(pipeline.upstream(until)) if until else set(pipeline.tags)
    keys: dict[str, str] = {}
    steps = []
    for node in pipeline.nodes:
        comp: dict[str, Any] = {
            "format": ARTIFACT_FORMAT,
            "stage": node.stage.type,
            "version": node.stage.version,
            "dtpipe": __version__,
            "params": node.config.model_dump(mode="json"),
            "inputs": [keys[t] for t in node.inputs],
        }
        if node.stage.is_source:
            # By file name and content: the same scans keep their key wherever they are read from.
            comp["files"] = [[Path(f.name).name, f.sha256] for f in files]
            comp["units"] = pipeline.units
        for name in node.stage.asset_fields:  # a file parameter counts by its content, not its path
            path = getattr(node.config, name)
            if path is not None:
                comp["params"][name] = [
                    [f.name, cache.file_hash(f) if f.is_file() else None]
                    for f in node.stage.asset_files(name, Path(path))
                ]
        key = make_key(comp)
        keys[node.tag] = key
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
            reason = _changed(old, comp, cache.state(node.stage.type, key), node.stage.asset_fields)
        steps.append(Step(node, key, comp, entry, reason, node.tag in selected))
    return Plan(pipeline, steps, scans)


# --------------------------------------------------------------------------- observer


class Observer:
    """What the engine reports while it runs. The CLI draws these; tests may collect them."""

    def planned(self, plan: Plan) -> None: ...
    def started(self, step: Step) -> None: ...
    def progressed(self, step: Step, fraction: float, note: str) -> None: ...
    def logged(self, step: Step | None, level: int, message: str) -> None: ...
    def finished(self, step: Step, result: StageResult) -> None: ...


@dataclass
class StageResult:
    tag: str
    type: str
    status: str  # run | cached | failed | skipped
    key: str
    reason: str | None = None
    seconds: float = 0.0  # the stage's own compute in this run (0 when cached)
    persist: float = 0.0  # writing the cache entry (writer thread)
    record: float = 0.0  # encoding and writing its record, writing output files (writer thread)
    engine: float = 0.0  # what the engine itself added on the main thread, outside the stage
    computed: float = 0.0  # for a cached stage: how long it took when it ran
    peak_rss: int | None = None  # peak resident memory of the process while the stage ran, bytes
    counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        return {
            "tag": self.tag,
            "type": self.type,
            "status": self.status,
            "reason": self.reason,
            "seconds": round(self.seconds, 4),
            "persist_seconds": round(self.persist, 4),
            "record_seconds": round(self.record, 4),
            "engine_seconds": round(self.engine, 4),
            "compute_seconds": round(self.computed if self.status == "cached" else self.seconds, 4),
            "peak_rss_bytes": self.peak_rss,
            "key": self.key,
            "counts": self.counts,
            "warnings": self.warnings,
        }


def _size(path: Path) -> int:
    """Bytes of an input: a file's, or a folder's files' (a ROS 2 bag)."""
    if path.is_dir():
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return path.stat().st_size


def _reset_peak_rss() -> None:
    """Start a new peak-memory window (Linux: VmHWM restarts from the current RSS)."""
    with contextlib.suppress(OSError):
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")


def _peak_rss(field: str = "VmHWM") -> int | None:
    """Peak resident memory (bytes) since the last reset (`field` VmRSS: the current), or None
    where /proc does not tell."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(f"{field}:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


@contextlib.contextmanager
def _within_budget(node: Node, inputs: tuple[Artifact | None, ...], budget: int | None) -> Iterator[None]:
    """Refuse a call of `node`'s stage whose memory estimate exceeds what the budget leaves (the
    budget less what the process holds now), before it starts; inside, `stage.budget()` says it."""
    if budget is None:
        yield
        return
    allowed = max(0, budget - (_peak_rss("VmRSS") or 0))
    if node.stage.memory is not None:
        need, what, fix = node.stage.memory(inputs, node.config)
        if need > allowed:
            raise OverBudget(node.tag, need, allowed, budget, what, fix)
    with budgeted(allowed):
        yield


class _Capture(logging.Handler):
    """Collects what a stage logs at INFO and above while it runs."""

    def __init__(self, sink: Callable[[logging.LogRecord], None]) -> None:
        super().__init__(logging.INFO)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        self.sink(record)


@contextlib.contextmanager
def _capturing(module: str, sink: Callable[[logging.LogRecord], None]) -> Iterator[None]:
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


# --------------------------------------------------------------------------- execute


@dataclass
class RunResult:
    summary: dict[str, Any]
    output: Path
    results: list[StageResult]

    @property
    def ran(self) -> list[str]:
        return [r.tag for r in self.results if r.status == "run"]

    @property
    def cached(self) -> list[str]:
        return [r.tag for r in self.results if r.status == "cached"]


# A stage that computed for less than this (seconds) has its cache entry written behind the next
# stage; a slower one is written before the next stage starts, so a crash loses at most this much work.
WRITE_BEHIND_BELOW = 1.0


class _Run:
    """State of one execution of a plan.

    Stages run on the calling thread. What a finished stage leaves behind (its cache entry, its
    record messages, its output files) is written by one writer thread, in order, while the next
    stage computes, except that the entry of a stage slower than WRITE_BEHIND_BELOW is written at
    once: a crash then loses at most that much work, and the write is small beside the compute. The
    key's lock is held until its entry is written, so another process never computes it twice.
    """

    def __init__(
        self,
        plan: Plan,
        cache: Cache,
        observer: Observer,
        recorder: Any,
        max_points: int,
        command: str,
        run_id: str,
        config_hash: str = "",
    ) -> None:
        self.plan, self.cache, self.obs, self.rec, self.command = plan, cache, observer, recorder, command
        self.max_points = max_points
        self.memory: dict[str, Artifact] = {}
        self.payloads: dict[str, Any] = {}  # touched by the writer thread only
        self.results: dict[str, StageResult] = {}
        self.contents: dict[str, str | None] = {}  # each finished step's content digest
        self.notes: dict[str, list[str]] = {}  # warnings the engine gives a step before it runs
        self.outputs: dict[str, dict[str, Any]] = {}
        self.previous = {
            o["path"]: o for o in (previous_summary(plan.pipeline.output) or {}).get("outputs", [])
        }
        self.writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dtpipe-writer")
        self.provenance: dict[str, Any] = {
            "run_id": run_id,
            "config_hash": config_hash,
            "pipeline": plan.pipeline.name,
            "dtpipe": __version__,
            "sources": [[f.name, f.sha256] for f in plan.scans.files],
        }
        self.pending: list[Future] = []
        consumers: dict[str, int] = {}
        for s in plan.steps:
            if s.selected:
                for t in s.node.inputs:
                    consumers[t] = consumers.get(t, 0) + 1
        self.consumers = consumers

    # -- the writer thread

    def later(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue `fn(*args)` on the writer thread (its failure is raised by `check_writes`)."""
        self.pending.append(self.writer.submit(fn, *args))

    def check_writes(self) -> None:
        """Raise the first failure of a finished write (a full disk), between stages: never inside one,
        where it would pass for the stage's own."""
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
            self.writer.shutdown(wait=True)

    def log(self, tag: str, level: int, message: str) -> None:
        if self.rec is not None:
            self.later(self.rec.log, level, message, tag)

    # -- artefacts

    def artifact(self, step: Step) -> Artifact:
        """The output of `step`: from memory, from its cache entry, or by running it."""
        if step.tag in self.memory:
            return self.memory[step.tag]
        if step.entry is not None and step.reason is None:
            try:
                art = self.cache.load(step.entry)
            except CorruptEntry as e:
                self.damaged(step, e)
            else:
                self.memory[step.tag] = art
                return art
        return self.compute(step)

    def damaged(self, step: Step, err: CorruptEntry) -> None:
        """A cached entry failed its check on load: drop it and every entry built from it, and
        recompute it and the stages of this run that follow from it."""
        built = self.cache.downstream([step.key])
        for e in [step.entry, *built]:
            self.cache.invalidate(e)  # type: ignore[arg-type]
        step.reason, step.entry = f"cache entry damaged ({err.found})", None
        below = self.plan.pipeline.downstream(step.tag)[1:]
        done = [t for t in below if t in self.results]
        for s in self.plan.steps:
            if s.tag in below and s.tag not in self.results and s.reason is None:
                s.reason, s.entry = f"upstream entry damaged ({step.tag})", None
        note = f"{err.stage}/{err.key[:12]} is damaged ({err.found}): recomputed"
        if done:
            note += f"; {', '.join(done)}, taken from the cache before it was found, will run next time"
        self.notes.setdefault(step.tag, []).append(note)

    def stale_inputs(self, step: Step, entry: Entry) -> str | None:
        """Why `entry` no longer follows from its inputs (one of them ran in this run, forced or
        recomputed, and holds other content than the entry was built from), or None."""
        built = entry.status.get("inputs_content")
        for i, tag in enumerate(step.node.inputs):
            res = self.results.get(tag)
            if res is not None and res.status == "run":
                if not isinstance(built, list) or i >= len(built) or built[i] != self.contents.get(tag):
                    return f"upstream output changed ({tag})"
        return None

    def release(self, step: Step) -> None:
        """Drop outputs from memory once no later stage needs them (queued writes keep their own)."""
        for t in step.node.inputs:
            self.consumers[t] -= 1
            if self.consumers[t] == 0:
                self.memory.pop(t, None)
        if self.consumers.get(step.tag, 0) == 0:
            self.memory.pop(step.tag, None)

    # -- running a stage

    def compute(self, step: Step) -> Artifact:
        node = step.node
        if node.stage.is_source:
            inputs: tuple[Artifact | None, ...] = (self.plan.scans,)
        else:
            args: list[Artifact | None] = [None] * len(node.stage.takes)  # optional ports left out: None
            for tag, link, port in zip(node.inputs, node.links, node.ports, strict=True):
                a = self.artifact(self.plan.step(tag))
                args[port] = Collection.of([a], type(a)) if link == "wrap" else a
            inputs = tuple(args)
        built_from = [self.contents.get(t) for t in node.inputs]
        warnings: list[str] = list(self.notes.get(step.tag, []))
        for note in warnings:
            self.obs.logged(step, logging.WARNING, note)
            self.log(node.tag, logging.WARNING, note)

        def on_log(record: logging.LogRecord) -> None:
            msg = record.getMessage()
            if record.levelno >= logging.WARNING:
                warnings.append(msg)
            self.obs.logged(step, record.levelno, msg)
            self.log(node.tag, record.levelno, msg)

        self.obs.started(step)
        lock = contextlib.ExitStack()  # released by the writer once the entry is on disk
        lock.enter_context(self.cache.lock(step.key))
        try:
            # Another process may have finished this entry while we waited for the lock.
            if step.reason is not None and not step.reason.startswith("forced"):
                entry = self.cache.lookup(node.stage.type, step.key)
                if entry is not None and self.stale_inputs(step, entry) is None:
                    with contextlib.suppress(CorruptEntry):
                        art = self.cache.load(entry)
                        step.entry, step.reason = entry, None
                        self.memory[step.tag] = art
                        self.contents[step.tag] = entry.status.get("content")
                        self.results[node.tag] = StageResult(
                            node.tag, node.stage.type, "cached", step.key, None,
                            counts=entry.status.get("counts") or art.counts(),
                            computed=float(entry.status.get("seconds", 0.0)),
                        )  # fmt: skip
                        lock.close()
                        return art
            _reset_peak_rss()
            t0 = time.perf_counter()
            try:
                with (
                    _capturing(node.stage.module, on_log),
                    progress.reporting(lambda f, n: self.obs.progressed(step, f, n)),
                    providing({**self.provenance, "key": step.key}),
                ):
                    art = self._call(node, inputs)
            except Exception as e:
                res = StageResult(
                    node.tag,
                    node.stage.type,
                    "failed",
                    step.key,
                    step.reason,
                    time.perf_counter() - t0,
                    warnings=warnings,
                    peak_rss=_peak_rss(),  # what it reached before it failed (an out-of-budget hint too)
                )
                self.results[node.tag] = res
                self.obs.finished(step, res)
                raise StageFailed(
                    node.tag, node.stage.type, list(node.inputs), e, self.resume_hint(node.tag)
                ) from e
            res = StageResult(
                node.tag,
                node.stage.type,
                "run",
                step.key,
                step.reason,
                time.perf_counter() - t0,
                counts=art.counts(),
                warnings=warnings,
                peak_rss=_peak_rss(),
            )
        except BaseException:
            lock.close()
            raise
        self.memory[step.tag] = art
        self.results[node.tag] = res
        self.contents[step.tag] = content_digest(art)
        if res.seconds >= WRITE_BEHIND_BELOW:  # costly to lose: on disk before the next stage starts
            self._persist(step, art, res, lock, built_from)
        else:  # cheap to redo: written behind the next stage
            self.later(self._persist, step, art, res, lock, built_from)
        return art

    def _persist(
        self, step: Step, art: Artifact, res: StageResult, lock: contextlib.ExitStack, built_from: list
    ) -> None:
        """(writer thread) Encode the record of `art` and write its cache entry, then release the key.
        built_from : the content digests of the inputs it was computed from, kept in the marker."""
        from dtpipe.record import encode

        with lock:
            t1 = time.perf_counter()
            extras = {}
            if self.rec is not None:
                self.payloads[step.tag] = encode(art, self.max_points)
                extras["record"] = self.payloads[step.tag].to_bytes()
            t2 = time.perf_counter()
            info: dict[str, Any] = {
                "seconds": res.seconds,
                "counts": res.counts,
                "tag": step.tag,
                "inputs_content": built_from,
            }
            if isinstance(art, Files):
                info["outputs"] = _manifest(art)
            step.entry = self.cache.put(step.node.stage.type, step.key, art, step.components, info, extras)
            res.record += t2 - t1
            res.persist += time.perf_counter() - t2

    def _call(self, node: Node, inputs: tuple[Artifact | None, ...]) -> Artifact:
        stage, budget = node.stage, self.plan.pipeline.memory
        if not node.mapped:
            with _within_budget(node, inputs, budget):
                out = stage.run(inputs, node.config)
            _check_output(node, out, stage.gives)
            return out
        port = node.ports[node.links.index("map")]  # the one input mapped over, on any port; the others whole
        items = inputs[port]
        assert isinstance(items, Collection)
        outs = []
        n = max(len(items), 1)
        for i, item in enumerate(items):
            args = inputs[:port] + (item,) + inputs[port + 1 :]
            with progress.scaled(i / n, 1 / n), _within_budget(node, args, budget):
                out = stage.run(args, node.config)
            _check_output(node, out, stage.gives)
            if hasattr(out, "name") and out.name != item.name:  # type: ignore[attr-defined]
                out = out.replace(name=item.name)  # type: ignore[attr-defined]
            outs.append(out)
            progress.report((i + 1) / n, f"{i + 1}/{n} {item.name}")  # type: ignore[attr-defined]
        return Collection.of(outs, stage.gives)

    def resume_hint(self, tag: str) -> str:
        return f"Finished stages are cached; after fixing it, run `{self.command}` again to resume at '{tag}'"

    # -- recording and output files

    def finish_step(self, step: Step, res: StageResult) -> None:
        """Queue the record of `step` and the output files it owes; load its output only if needed."""
        files: Files | None = None
        if step.node.stage.gives is Files:
            fresh = self.memory.get(step.tag)
            if isinstance(fresh, Files):  # just computed: the writer compares it with OUTPUT
                files = fresh
            elif self.stale_outputs(step, step.entry, None):  # cached: loaded only if OUTPUT lacks its files
                files = self.artifact(step)  # type: ignore[assignment]
        # The writer gets the entry as it is now: the main thread may yet find it damaged and drop it.
        self.later(self._record_step, step, step.entry, res, files)

    def stale_outputs(self, step: Step, entry: Entry | None, files: Files | None) -> bool:
        """True if some file of a Files step is missing or changed in OUTPUT."""
        wanted = self._wanted(step, entry, files)
        if wanted is None:
            return True
        out = self.plan.pipeline.output
        for name, (size, digest) in wanted.items():
            old, dest = self.previous.get(name), out / name
            st = dest.stat() if dest.exists() else None
            if not (
                old
                and st
                and old["sha256"] == digest
                and old["size"] == st.st_size == size
                and old["mtime_ns"] == st.st_mtime_ns
            ):
                return True
        return False

    def _wanted(self, step: Step, entry: Entry | None, files: Files | None) -> dict[str, list] | None:
        """{name: [size, sha256]} of the files a Files step owes OUTPUT: of `files` when given (the
        output itself), else as its entry lists them."""
        art = files if files is not None else self.memory.get(step.tag)
        if isinstance(art, Files):
            return _manifest(art)
        return entry.status.get("outputs") if entry else None

    def _record_step(self, step: Step, entry: Entry | None, res: StageResult, files: Files | None) -> None:
        """(writer thread) Record a stage's output and write its files under OUTPUT."""
        from dtpipe.record import Payload, encode

        t0 = time.perf_counter()
        if self.rec is not None:
            payload = self.payloads.get(step.tag)
            try:
                if payload is None and entry is not None:
                    raw = self.cache.extra(entry, "record")
                    with contextlib.suppress(ValueError, KeyError, struct.error):
                        if raw is not None and (p := Payload.from_bytes(raw)).max_points == self.max_points:
                            payload = p
                if payload is None and entry is not None:  # recorded with another max_points: encode again
                    payload = encode(self.cache.load(entry), self.max_points)
            except CorruptEntry as e:
                self.rec.log(
                    logging.WARNING, f"{e.stage}/{e.key[:12]} is damaged ({e.found}): not recorded", step.tag
                )
            if payload is not None:
                self.rec.stage(step.node, payload, res)
        out = self.plan.pipeline.output
        if files is not None and self.stale_outputs(step, entry, files):
            for name, data in sorted(files.files.items()):
                (out / name).parent.mkdir(parents=True, exist_ok=True)
                write_atomic(out / name, data)
        for name, (_, digest) in sorted((self._wanted(step, entry, files) or {}).items()):
            st = (out / name).stat()
            self.outputs[name] = {
                "path": name,
                "stage": step.tag,
                "size": st.st_size,
                "sha256": digest,
                "mtime_ns": st.st_mtime_ns,
            }
        res.record += time.perf_counter() - t0


def _manifest(files: Files) -> dict[str, list]:
    return {n: [len(d), hashlib.sha256(d).hexdigest()] for n, d in files.files.items()}


def _check_output(node: Node, out: Any, gives: Any) -> None:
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


def config_hash(pipeline: Pipeline) -> str:
    doc = pipeline.resolved()
    doc.pop("output", None)
    return hashlib.sha256(canonical(doc)).hexdigest()[:16]


def execute(
    plan: Plan,
    cache: Cache,
    *,
    observer: Observer | None = None,
    record: bool = True,
    command: str | None = None,
) -> RunResult:
    """Run a plan: every selected stage is taken from the cache or run, then persisted and recorded.

    A cached stage is neither loaded nor re-encoded unless a stage that runs needs its output: its
    record comes from its entry. Raises StageFailed (after writing summary.json and closing run.mcap)
    if a stage raises.
    """
    pipe = plan.pipeline
    obs = observer or Observer()
    out = pipe.output
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FileSystemError(e, out, "create the output folder") from None
    cleanup_output(out)
    run_id = uuid.uuid4().hex[:12]
    command = command or f"dtpipe run {pipe.file}"
    chash = config_hash(pipe)
    started = time.time()
    recorder = None
    if record:
        from dtpipe.record import Recorder

        recorder = Recorder(out / RECORD, max_points=pipe.record.max_points)
        recorder.start(run_id=run_id, pipeline=pipe, plan=plan, config_hash=chash)
    run = _Run(plan, cache, obs, recorder, pipe.record.max_points, command, run_id, chash)
    obs.planned(plan)
    error: StageFailed | None = None
    crash: str | None = None
    try:
        for step in plan.steps:
            node = step.node
            if not step.selected:
                res = StageResult(node.tag, node.stage.type, "skipped", step.key, "after --until")
                run.results[node.tag] = res
                obs.finished(step, res)
                continue
            t0 = time.perf_counter()
            if step.reason is None and step.tag not in run.results:
                step.reason = run.stale_inputs(step, step.entry)  # type: ignore[arg-type]
            if step.reason is not None:
                run.artifact(step)
            elif step.tag not in run.results:  # from the cache; loaded only if a later stage needs it
                obs.started(step)
                cache.touch(step.entry)  # type: ignore[arg-type]
                status = step.entry.status if step.entry else {}
                run.contents[step.tag] = status.get("content")
                counts = status.get("counts") or run.artifact(step).counts()
                run.results[step.tag] = StageResult(
                    node.tag,
                    node.stage.type,
                    "cached",
                    step.key,
                    None,
                    counts=counts,
                    computed=float(status.get("seconds", 0.0)),
                )
            res = run.results[step.tag]
            run.finish_step(step, res)
            obs.finished(step, res)
            run.release(step)
            run.check_writes()
            res.engine = time.perf_counter() - t0 - (res.seconds if res.status == "run" else 0.0)
    except StageFailed as e:
        error = e
        run.log(e.tag, logging.ERROR, str(e))
    except BaseException as e:  # an engine or record failure, or Ctrl-C: still leave a true summary
        crash = _why(e)
        raise
    finally:
        t_drain = time.perf_counter()
        late: list[Exception] = []  # what failed after the stages (a full disk): the first is raised
        try:
            run.drain()
        except Exception as e:  # a write failed (disk full, ...): the run failed, say why
            late.append(e)
        results = [run.results[s.tag] for s in plan.steps if s.tag in run.results]
        summary = _summary(pipe, plan, cache, run, results, run_id, chash, started, t_drain)
        _failed(summary, error, crash, late)
        if recorder is not None:
            try:
                recorder.finish(results, summary)
                summary["outputs"].append({"path": RECORD, "stage": None})
            except Exception as e:
                recorder.abort()
                late.append(e)
                _failed(summary, error, crash, late)
        header = f"# Resolved by dtpipe {__version__}, run {run_id}. Every default is filled in.\n"
        for write in (
            lambda: write_atomic(out / SUMMARY, json.dumps(summary, indent=1).encode()),
            lambda: write_atomic(
                out / RESOLVED, (header + yaml.safe_dump(pipe.resolved(), sort_keys=False)).encode()
            ),
            lambda: cache.record_run(
                run_id, pipe.name, [(s.node.stage.type, s.key) for s in plan.steps if s.tag in run.results]
            ),
        ):
            try:
                write()
            except Exception as e:  # still try the others: each says what it can
                late.append(e)
        if late and error is None and crash is None:
            raise late[0]
    if error is not None:
        raise error
    return RunResult(summary, out, results)


def _summary(pipe: Pipeline, plan: Plan, cache: Cache, run: _Run, results: list[StageResult], run_id: str,
             chash: str, started: float, t_drain: float) -> dict[str, Any]:  # fmt: skip
    """OUTPUT/summary.json of a run that ended (its status is set by `_failed`)."""
    return {
        "pipeline": pipe.name,
        "file": str(pipe.file),
        "run_id": run_id,
        "dtpipe": __version__,
        "status": "ok",
        "error": None,
        "started": started,
        "seconds": round(time.time() - started, 3),
        "drain_seconds": round(time.perf_counter() - t_drain, 4),  # waiting for the writer at the end
        "cache": str(cache.root),
        "config_hash": chash,
        "inputs": [{"name": f.name, "sha256": f.sha256, "size": f.size} for f in plan.scans.files],
        "stages": [r.as_json() for r in results],
        "outputs": sorted(run.outputs.values(), key=lambda o: o["path"]),
    }


def _why(e: BaseException) -> str:
    """An exception as summary.json's error: dtpipe's own message as it is, others with their type."""
    return str(e) if isinstance(e, DtpipeError) else f"{type(e).__name__}: {e}"


def _failed(
    summary: dict[str, Any], error: StageFailed | None, crash: str | None, late: list[Exception]
) -> None:
    """Mark `summary` failed with the first thing that went wrong, if anything did."""
    why = str(error) if error else crash or (_why(late[0]) if late else None)
    if why is not None:
        summary["status"], summary["error"] = "failed", why


def run(pipeline: Pipeline, cache: Cache | None = None, **kwargs: Any) -> RunResult:
    """Plan and execute in one call (scripts and tests). kwargs: force, from_, until, observer, record, command."""
    cache = cache or Cache(pipeline.cache)
    plan_kw = {k: kwargs.pop(k) for k in ("force", "from_", "until") if k in kwargs}
    return execute(plan(pipeline, cache, **plan_kw), cache, **kwargs)


def cleanup_output(output: Path) -> None:
    """Remove the temporary files that dead dtpipe processes on this host left in `output` (a live
    run's, another host's and every file of the user's stay)."""
    for f in list(orphans(output)) if output.is_dir() else []:
        with contextlib.suppress(OSError):
            f.unlink()


__all__ = ["Plan", "Step", "Observer", "StageResult", "RunResult", "plan", "execute", "run"]
