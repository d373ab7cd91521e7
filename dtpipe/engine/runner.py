"""Executing a plan: each selected stage taken from the cache or run, persisted, recorded, and its
files written to OUTPUT; at the end, OUTPUT/summary.json and config.resolved.yaml, whatever happened.

Stages run on the calling thread. What a finished stage leaves behind (its cache entry, its record
messages, its output files) is written by the Writer's thread, in order, while the next stage
computes, except that the entry of a stage slower than WRITE_BEHIND_BELOW is written at once: a
crash then loses at most that much work, and the write is small beside the compute. The key's lock
is held until its entry is written, so another process never computes it twice.
"""

from __future__ import annotations

import contextlib
import logging
import struct
import time
import uuid
from typing import Any

from dtpipe import __version__, progress
from dtpipe.artifacts import Artifact, Collection, Files
from dtpipe.cache import Cache, Entry, content_digest
from dtpipe.config import Pipeline
from dtpipe.engine.invoke import call, capturing
from dtpipe.engine.outputs import RECORD, OutputFolder, manifest
from dtpipe.engine.planning import Plan, Step, config_hash, plan
from dtpipe.engine.report import Observer, RunResult, StageResult, reset_peak_rss
from dtpipe.engine.writer import Writer
from dtpipe.errors import CorruptEntry, DtpipeError, StageFailed
from dtpipe.stage import providing

# A stage that computed for less than this (seconds) has its cache entry written behind the next
# stage; a slower one is written before the next stage starts, so a crash loses at most this much work.
WRITE_BEHIND_BELOW = 1.0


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
    folder = OutputFolder.open(pipe.output)
    runner = Runner(plan, cache, observer or Observer(), folder, command or f"dtpipe run {pipe.file}", record)
    runner.obs.planned(plan)
    error: StageFailed | None = None
    crash: str | None = None
    try:
        for step in plan.steps:
            runner.take(step)
    except StageFailed as e:
        error = e
        runner.log(e.tag, logging.ERROR, str(e))
    except BaseException as e:  # an engine or record failure, or Ctrl-C: still leave a true summary
        crash = _why(e)
        raise
    finally:
        runner.close(error, crash)
    if error is not None:
        raise error
    return RunResult(runner.summary, pipe.output, runner.ordered_results())


def run(pipeline: Pipeline, cache: Cache | None = None, **kwargs: Any) -> RunResult:
    """Plan and execute in one call (scripts and tests). kwargs: force, from_, until, observer, record, command."""
    cache = cache or Cache(pipeline.cache)
    plan_kw = {k: kwargs.pop(k) for k in ("force", "from_", "until") if k in kwargs}
    return execute(plan(pipeline, cache, **plan_kw), cache, **kwargs)


class Runner:
    """The state of one execution of a plan (see the module docstring).

    memory   : {tag: artefact} the outputs later stages still need
    results  : {tag: StageResult} of the stages taken so far
    contents : {tag: content digest} of each finished stage's output (a cached one's from its entry)
    notes    : {tag: [warning]} what the engine tells a stage's log before it runs
    """

    def __init__(
        self, plan: Plan, cache: Cache, observer: Observer, folder: OutputFolder, command: str, record: bool
    ) -> None:
        pipe = plan.pipeline
        self.plan, self.cache, self.obs, self.folder, self.command = plan, cache, observer, folder, command
        self.run_id = uuid.uuid4().hex[:12]
        self.config_hash = config_hash(pipe)
        self.started = time.time()
        self.max_points = pipe.record.max_points
        self.rec: Any = None
        if record:
            from dtpipe.record import Recorder

            self.rec = Recorder(folder.path / RECORD, max_points=self.max_points)
            self.rec.start(run_id=self.run_id, pipeline=pipe, plan=plan, config_hash=self.config_hash)
        self.memory: dict[str, Artifact] = {}
        self.payloads: dict[str, Any] = {}  # touched by the writer thread only
        self.results: dict[str, StageResult] = {}
        self.contents: dict[str, str | None] = {}
        self.notes: dict[str, list[str]] = {}
        self.writer = Writer()
        self.provenance: dict[str, Any] = {
            "run_id": self.run_id,
            "config_hash": self.config_hash,
            "pipeline": pipe.name,
            "dtpipe": __version__,
            "sources": [[f.name, f.sha256] for f in plan.scans.files],
        }
        self.consumers: dict[str, int] = {}  # how many selected stages still take each output
        for s in plan.steps:
            for t in s.node.inputs if s.selected else ():
                self.consumers[t] = self.consumers.get(t, 0) + 1
        self.summary: dict[str, Any] = {}

    def log(self, tag: str, level: int, message: str) -> None:
        if self.rec is not None:
            self.writer.later(self.rec.log, level, message, tag)

    def ordered_results(self) -> list[StageResult]:
        return [self.results[s.tag] for s in self.plan.steps if s.tag in self.results]

    # -- one step after the other

    def take(self, step: Step) -> None:
        """Skip `step`, run it or take it from the cache; then record it, have its files written,
        and free what no later stage needs."""
        if not step.selected:
            res = self.results[step.tag] = StageResult.skipped(step)
            self.obs.finished(step, res)
            return
        t0 = time.perf_counter()
        if step.reason is None and step.tag not in self.results:
            step.reason = self.stale_inputs(step, step.entry)  # type: ignore[arg-type]
        if step.reason is not None:
            self.artifact(step)
        elif step.tag not in self.results:  # from the cache; loaded only if a later stage needs it
            self.from_cache(step)
        res = self.results[step.tag]
        self.finish_step(step, res)
        self.obs.finished(step, res)
        self.release(step)
        self.writer.check()
        res.engine = time.perf_counter() - t0 - (res.seconds if res.status == "run" else 0.0)

    def from_cache(self, step: Step) -> None:
        """Take `step` from its entry: its counts and content digest as the entry keeps them."""
        self.obs.started(step)
        self.cache.touch(step.entry)  # type: ignore[arg-type]
        status = step.entry.status if step.entry else {}
        self.contents[step.tag] = status.get("content")
        self.results[step.tag] = StageResult.cached(step, status, lambda: self.artifact(step))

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
        """Run `step` (its inputs first), holding its key's lock until its entry is written."""
        inputs = self.inputs(step)
        built_from = [self.contents.get(t) for t in step.node.inputs]
        warnings = self.announce(step)
        lock = contextlib.ExitStack()  # released by the writer once the entry is on disk
        lock.enter_context(self.cache.lock(step.key))
        try:
            art = self.finished_meanwhile(step)
            if art is not None:
                lock.close()
                return art
            art, res = self.invoke(step, inputs, warnings)
        except BaseException:
            lock.close()
            raise
        self.memory[step.tag] = art
        self.results[step.tag] = res
        self.contents[step.tag] = content_digest(art)
        if res.seconds >= WRITE_BEHIND_BELOW:  # costly to lose: on disk before the next stage starts
            self.persist(step, art, res, lock, built_from)
        else:  # cheap to redo: written behind the next stage
            self.writer.later(self.persist, step, art, res, lock, built_from)
        return art

    def inputs(self, step: Step) -> tuple[Artifact | None, ...]:
        """What `step`'s stage takes, one artefact per port (an optional port left out: None)."""
        node = step.node
        if node.stage.is_source:
            return (self.plan.scans,)
        args: list[Artifact | None] = [None] * len(node.stage.takes)
        for tag, link, port in zip(node.inputs, node.links, node.ports, strict=True):
            a = self.artifact(self.plan.step(tag))
            args[port] = Collection.of([a], type(a)) if link == "wrap" else a
        return tuple(args)

    def announce(self, step: Step) -> list[str]:
        """Log the engine's notes for `step` and say it started; the notes begin its warnings."""
        warnings: list[str] = list(self.notes.get(step.tag, []))
        for note in warnings:
            self.obs.logged(step, logging.WARNING, note)
            self.log(step.tag, logging.WARNING, note)
        self.obs.started(step)
        return warnings

    def finished_meanwhile(self, step: Step) -> Artifact | None:
        """The entry another process finished while this one waited for the key's lock, taken as
        cached; None if there is none to take (or `step` is forced)."""
        if step.reason is None or step.reason.startswith("forced"):
            return None
        entry = self.cache.lookup(step.node.stage.type, step.key)
        if entry is None or self.stale_inputs(step, entry) is not None:
            return None
        try:
            art = self.cache.load(entry)
        except CorruptEntry:
            return None
        step.entry, step.reason = entry, None
        self.memory[step.tag] = art
        self.contents[step.tag] = entry.status.get("content")
        self.results[step.tag] = StageResult.cached(step, entry.status, lambda: art)
        return art

    def invoke(
        self, step: Step, inputs: tuple[Artifact | None, ...], warnings: list[str]
    ) -> tuple[Artifact, StageResult]:
        """Call the stage, its logs and progress sent to the observer and the record; a failure is
        raised as StageFailed, with how to resume."""
        node = step.node

        def on_log(record: logging.LogRecord) -> None:
            msg = record.getMessage()
            if record.levelno >= logging.WARNING:
                warnings.append(msg)
            self.obs.logged(step, record.levelno, msg)
            self.log(node.tag, record.levelno, msg)

        reset_peak_rss()
        t0 = time.perf_counter()
        try:
            with (
                capturing(node.stage.module, on_log),
                progress.reporting(lambda f, n: self.obs.progressed(step, f, n)),
                providing({**self.provenance, "key": step.key}),
            ):
                art = call(node, inputs, self.plan.pipeline.memory)
        except Exception as e:
            res = self.results[node.tag] = StageResult.failed(step, time.perf_counter() - t0, warnings)
            self.obs.finished(step, res)
            raise StageFailed(
                node.tag, node.stage.type, list(node.inputs), e, self.resume_hint(node.tag)
            ) from e
        return art, StageResult.ran(step, time.perf_counter() - t0, art.counts(), warnings)

    def resume_hint(self, tag: str) -> str:
        return f"Finished stages are cached; after fixing it, run `{self.command}` again to resume at '{tag}'"

    def persist(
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
                info["outputs"] = manifest(art)
            step.entry = self.cache.put(step.node.stage.type, step.key, art, step.components, info, extras)
            res.record += t2 - t1
            res.persist += time.perf_counter() - t2

    # -- recording and output files

    def finish_step(self, step: Step, res: StageResult) -> None:
        """Queue the record of `step` and the output files it owes; load its output only if needed."""
        files: Files | None = None
        if step.node.stage.gives is Files:
            fresh = self.memory.get(step.tag)
            if isinstance(fresh, Files):  # just computed: the writer compares it with OUTPUT
                files = fresh
            elif self.folder.stale(
                self.wanted(step, step.entry, None)
            ):  # cached: loaded only if OUTPUT lacks its files
                files = self.artifact(step)  # type: ignore[assignment]
        # The writer gets the entry as it is now: the main thread may yet find it damaged and drop it.
        self.writer.later(self.record_step, step, step.entry, res, files)

    def wanted(self, step: Step, entry: Entry | None, files: Files | None) -> dict[str, list] | None:
        """{name: [size, sha256]} of the files a Files step owes OUTPUT: of `files` when given (the
        output itself), else as its entry lists them."""
        art = files if files is not None else self.memory.get(step.tag)
        if isinstance(art, Files):
            return manifest(art)
        return entry.status.get("outputs") if entry else None

    def record_step(self, step: Step, entry: Entry | None, res: StageResult, files: Files | None) -> None:
        """(writer thread) Record a stage's output and write its files under OUTPUT."""
        t0 = time.perf_counter()
        if self.rec is not None:
            self.record(step, entry, res)
        if files is not None and self.folder.stale(self.wanted(step, entry, files)):
            self.folder.write(files)
        self.folder.own(step.tag, self.wanted(step, entry, files) or {})
        res.record += time.perf_counter() - t0

    def record(self, step: Step, entry: Entry | None, res: StageResult) -> None:
        """(writer thread) Write `step`'s messages to the record: the payload encoded as it ran, else
        its entry's (encoded again if recorded with another max_points)."""
        from dtpipe.record import encode

        payload = self.payloads.get(step.tag)
        try:
            if payload is None and entry is not None:
                payload = self.stored_payload(entry)
            if payload is None and entry is not None:
                payload = encode(self.cache.load(entry), self.max_points)
        except CorruptEntry as e:
            self.rec.log(
                logging.WARNING, f"{e.stage}/{e.key[:12]} is damaged ({e.found}): not recorded", step.tag
            )
        if payload is not None:
            self.rec.stage(step.node, payload, res)

    def stored_payload(self, entry: Entry) -> Any:
        """The record payload kept in `entry`, if it was encoded with this run's max_points."""
        from dtpipe.record import Payload

        raw = self.cache.extra(entry, "record")
        with contextlib.suppress(ValueError, KeyError, struct.error):
            if raw is not None and (p := Payload.from_bytes(raw)).max_points == self.max_points:
                return p
        return None

    # -- the end

    def close(self, error: StageFailed | None, crash: str | None) -> None:
        """Wait for the writer, finish the record, and write summary.json, config.resolved.yaml and
        the cache's run list, each attempted whatever failed before; raise the first failure of
        these if the run had none of its own."""
        t_drain = time.perf_counter()
        late: list[Exception] = []  # what failed after the stages (a full disk): the first is raised
        try:
            self.writer.drain()
        except Exception as e:  # a write failed (disk full, ...): the run failed, say why
            late.append(e)
        results = self.ordered_results()
        self.summary = summary = self.make_summary(results, t_drain)
        _failed(summary, error, crash, late)
        if self.rec is not None:
            try:
                self.rec.finish(results, summary)
                summary["outputs"].append({"path": RECORD, "stage": None})
            except Exception as e:
                self.rec.abort()
                late.append(e)
                _failed(summary, error, crash, late)
        steps = [(s.node.stage.type, s.key) for s in self.plan.steps if s.tag in self.results]
        for write in (
            lambda: self.folder.write_summary(summary),
            lambda: self.folder.write_resolved(self.plan.pipeline, self.run_id),
            lambda: self.cache.record_run(self.run_id, self.plan.pipeline.name, steps),
        ):
            try:
                write()
            except Exception as e:  # still try the others: each says what it can
                late.append(e)
        if late and error is None and crash is None:
            raise late[0]

    def make_summary(self, results: list[StageResult], t_drain: float) -> dict[str, Any]:
        """OUTPUT/summary.json of a run that ended (its status is set by `_failed`)."""
        pipe = self.plan.pipeline
        return {
            "pipeline": pipe.name,
            "file": str(pipe.file),
            "run_id": self.run_id,
            "dtpipe": __version__,
            "status": "ok",
            "error": None,
            "started": self.started,
            "seconds": round(time.time() - self.started, 3),
            "drain_seconds": round(time.perf_counter() - t_drain, 4),  # waiting for the writer at the end
            "cache": str(self.cache.root),
            "config_hash": self.config_hash,
            "inputs": [{"name": f.name, "sha256": f.sha256, "size": f.size} for f in self.plan.scans.files],
            "stages": [r.as_json() for r in results],
            "outputs": self.folder.listing(),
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
