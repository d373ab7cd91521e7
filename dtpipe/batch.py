"""Batch reprocessing: one run of a pipeline per scan folder, handed to an executor.

`folders(root)` finds the scan folders; `jobs(...)` turns each into a `Job` (its scans as the
pipeline's inputs, OUTPUT/<folder> as its output, one cache for all); `run_batch` runs them on an
`Executor`: a pool of local worker processes (`Processes`, what `dtpipe batch` uses, so that a
native crash costs one folder), Dask distributed (`Dask`: an existing cluster, or a LocalCluster
started for the batch), or this process (`InProcess`, for scripts). Every run
uses the same cache, which is safe to share (writers of an entry hold its key's lock, and an entry
counts only once its marker is written, after its files), so work two folders share is done once.

A folder whose run fails is retried up to `retries` times (not when the failure is bad input or
configuration, which fail the same way every time), then recorded as failed with its error, and
the batch goes on. A worker that dies breaks a process pool and every folder in flight with it; as
the pool cannot say whose run killed it, those folders run again without spending a retry, up to
LOST_LIMIT times each (Dask charges the dead worker's task alone, and reruns it itself).

A folder whose outputs are up to date (its last run succeeded and every stage is cached under the
current configuration) is not run again: a re-run of a batch after a crash or a failure runs only
what is left. OUTPUT/batch.json is rewritten (atomically) after every event, so it always says
what finished; OUTPUT/batch.mcap holds the events as foxglove.Log messages.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from dtpipe.errors import ConfigError, MissingDependency, shown

if TYPE_CHECKING:
    from dtpipe.config import Pipeline

STATE = "batch.json"
PAGE = "batch.html"  # one row per folder, linking its report.html
RECORD = "batch.mcap"  # a foxglove.Log message on /dtpipe/log per folder event
FORMAT = 1
LOST_LIMIT = 3  # times a folder may be lost with a broken process pool before a loss spends a retry


@dataclass(frozen=True)
class Job:
    """One folder's run. Paths are absolute, so a job runs the same on any worker."""

    name: str  # the folder, relative to the batch root (posix)
    pipeline: str
    inputs: tuple[str, ...]
    output: str
    cache: str
    overrides: tuple[str, ...] = ()
    command: str = "dtpipe batch"  # what to run again: the engine names it in a failed stage's message
    cwd: str = field(default_factory=os.getcwd)  # where a file given with --set is relative to
    report: bool = True  # write the folder's report.html after its run


def load(job: Job) -> Pipeline:
    """The folder's pipeline, as `dtpipe batch` was asked for it (in whichever folder this worker runs)."""
    from dtpipe import config

    return config.load(
        job.pipeline, overrides=job.overrides, output=job.output, inputs=job.inputs, here=job.cwd
    )


@dataclass
class Outcome:
    """What became of a folder. status: 'ok', 'failed', 'cached' (up to date, not run), 'running'
    or 'pending' (waiting for its first run or a retry)."""

    name: str
    status: str = "pending"
    attempts: int = 0
    seconds: float = 0.0
    stages_run: int = 0
    error: str | None = None
    exit_code: int = 0
    summary: str | None = None
    lost: int = 0  # times it was in flight when a pool worker died (run again without spending a retry)


def run_job(job: Job) -> Outcome:
    """Run one folder's pipeline (in whatever process this is). Never raises for a failed run: the
    outcome carries the one-line error and its exit code (2: bad input or configuration)."""
    from dtpipe import engine
    from dtpipe.cache import Cache
    from dtpipe.errors import DtpipeError, FileSystemError, StageFailed

    t0 = time.perf_counter()
    summary = Path(job.output) / engine.SUMMARY
    if not job.inputs:  # never fall back to the pipeline file's own inputs
        return Outcome(job.name, "failed", 1, error=f"{job.name}: no scan files in this folder; check --pattern",
                       exit_code=2)  # fmt: skip

    def failed(error: str, code: int) -> Outcome:
        return Outcome(job.name, "failed", 1, time.perf_counter() - t0, error=error, exit_code=code,
                       summary=str(summary) if summary.is_file() else None)  # fmt: skip

    try:
        result = engine.run(load(job), Cache(job.cache), command=job.command)
    except DtpipeError as e:  # a failed stage as "tag: cause" (a rerun of the batch resumes it)
        return failed(f"{e.tag}: {e.reason}" if isinstance(e, StageFailed) else str(e), e.exit_code)
    except OSError as e:  # an unreadable scan, a full disk: the file and what to do
        return failed(str(FileSystemError(e)), FileSystemError.exit_code)
    except Exception as e:  # a bug or a crash inside a stage's library: still one folder's failure
        return failed(f"{type(e).__name__}: {e}", 1)
    ran = sum(st["status"] == "run" for st in result.summary["stages"])
    if job.report:
        _report(job)
    return Outcome(job.name, "ok", 1, time.perf_counter() - t0, stages_run=ran, summary=str(summary))


def _report(job: Job) -> None:
    """The folder's report.html; one that fails costs the folder nothing (a warning in its log)."""
    import logging

    from dtpipe import report
    from dtpipe.cache import Cache

    try:
        report.write(Path(job.output), Cache(job.cache))
    except Exception as e:  # the run's results are written; the page is extra
        logging.getLogger(__name__).warning(
            "%s: report.html not written: %s: %s", job.name, type(e).__name__, e
        )


@dataclass(frozen=True)
class Preview:
    """What running a folder now would do (`dtpipe batch --dry-run`): `to_run` of `stages` stages,
    `why` the first of them runs (or why the folder cannot run); up to date: nothing to do."""

    name: str
    scans: int
    up_to_date: bool
    to_run: int = 0
    stages: int = 0
    why: str | None = None


def preview(job: Job) -> Preview:
    """Plan the folder's run without running it. A folder is up to date when its last run succeeded
    and nothing of it would run again now (same configuration and scans, every stage cached)."""
    from dtpipe import engine
    from dtpipe.cache import Cache
    from dtpipe.errors import DtpipeError, FileSystemError

    if not job.inputs:
        return Preview(job.name, 0, False, why="no scan files in this folder")
    try:
        pipe = load(job)
        plan = engine.plan(pipe, Cache(job.cache))
    except DtpipeError as e:
        return Preview(job.name, len(job.inputs), False, why=str(e))
    except OSError as e:  # an unreadable scan: the run will say so, by name
        return Preview(job.name, len(job.inputs), False, why=str(FileSystemError(e)))
    previous = engine.previous_summary(Path(job.output))
    todo = plan.to_run
    if todo:
        why = f"{todo[0].tag}: {todo[0].reason}"
    elif not previous or previous.get("status") != "ok":
        why = "every stage cached; its outputs are written"
    elif previous.get("config_hash") != engine.config_hash(pipe):
        why = "every stage cached; the configuration changed, its outputs are rewritten"
    else:
        why = None
    return Preview(job.name, len(job.inputs), why is None, len(todo), len(plan.steps), why)


def up_to_date(job: Job) -> bool:
    """Whether the folder's last run succeeded and nothing of it would run again now (`preview`)."""
    return preview(job).up_to_date


# ---------------------------------------------------------------------------------- folders


def scans_in(folder: Path) -> list[Path]:
    """The scan files directly in `folder` (by suffix, see dtpipe.io.SUFFIXES) and the ROS 2 bag
    folders in it, sorted."""
    from dtpipe.io import SUFFIXES, is_bag_folder

    return sorted(p for p in folder.iterdir() if (p.is_file() and p.suffix.lower() in SUFFIXES) or is_bag_folder(p))


def folders(root: Path, pattern: str | None = None, exclude: Iterable[Path] = ()) -> list[Path]:
    """The scan folders under `root`: those matching `pattern` (a glob relative to root), or else
    every folder that holds scan files and is not inside another such folder (a site's `truth/`
    belongs to the site). Folders under `exclude` (the batch's output) are left out."""
    root = root.resolve()
    skip = [Path(p).resolve() for p in exclude]

    def excluded(p: Path) -> bool:
        return any(p == s or s in p.parents for s in skip)

    if pattern:
        return sorted(p.resolve() for p in root.glob(pattern) if p.is_dir() and not excluded(p.resolve()))
    from dtpipe.io import SUFFIXES, is_bag_folder

    found = root.rglob("*")
    holding = sorted({f.parent for f in found if (f.suffix.lower() in SUFFIXES and f.is_file()) or is_bag_folder(f)})
    chosen: list[Path] = []
    for d in holding:  # a bag's own folder (its .mcap storage) belongs to the folder holding the bag
        if not excluded(d) and not is_bag_folder(d) and not any(c in d.parents for c in chosen):
            chosen.append(d)
    return chosen


def jobs(root: Path, pipeline: Path, output: Path, cache: Path, *, pattern: str | None = None,
         overrides: Sequence[str] = (), command: str = "dtpipe batch") -> list[Job]:  # fmt: skip
    """One job per scan folder under `root`. Raises ConfigError when there is none."""
    root, output = root.resolve(), output.resolve()
    if not root.is_dir():
        raise ConfigError("not a folder; give the folder that holds the scan folders", file=root)
    found = folders(root, pattern, exclude=[output])
    if not found:
        what = f"no folder matches --pattern {pattern!r}" if pattern else "no folder holds scan files"
        raise ConfigError(f"{what}; check ROOT and --pattern", file=root)
    out = []
    for d in found:
        # As text for batch.json, the table and OUTPUT/<name>; the scans keep their own bytes, and a
        # folder that is not UTF-8 fails as its run refuses the file names.
        name = shown(d.relative_to(root).as_posix() if d != root else d.name)
        scans = tuple(str(p) for p in scans_in(d))
        out.append(
            Job(
                name,
                str(pipeline.resolve()),
                scans,
                str(output / name),
                str(cache),
                tuple(overrides),
                command,
            )
        )
    return out


# -------------------------------------------------------------------------------- executors


class Executor(Protocol):
    """Where jobs run. `slots`: how many run at once; `submit` returns a concurrent.futures.Future
    of the job's Outcome; `close` waits for nothing and frees the workers."""

    slots: int

    def submit(self, job: Job) -> cf.Future: ...
    def close(self) -> None: ...


class InProcess:
    """One job at a time, in this process (no start-up cost; a crash of a native library ends the batch)."""

    slots = 1

    def submit(self, job: Job) -> cf.Future:
        f: cf.Future = cf.Future()
        f.set_result(run_job(job))
        return f

    def close(self) -> None:
        pass


class Processes:
    """A pool of `n` local worker processes (spawned: no state shared with this one). A worker that
    dies (a segfault, the OOM killer) fails the jobs it held, and the pool is started again."""

    def __init__(self, n: int) -> None:
        self.slots = n
        self._pool = self._start()

    def _start(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(self.slots, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, job: Job) -> cf.Future:
        try:
            return self._pool.submit(run_job, job)
        except BrokenProcessPool:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._start()
            return self._pool.submit(run_job, job)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class Dask:
    """Jobs on Dask distributed: the scheduler at `address` (``tcp://host:8786``), or a LocalCluster
    of `n` single-threaded worker processes started for the batch when `address` is "local". Jobs
    whose pipeline runs a stage on CUDA ask for one `GPU` resource, so they land only on workers
    started with ``--resources GPU=1``. Every submission is a new task (``pure=False``): a retry
    runs again instead of returning the failed result."""

    def __init__(self, address: str, n: int = 1, *, gpu: bool = False) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise MissingDependency(
                "--scheduler needs Dask distributed: pip install 'dtpipe[dask]' (or drop --scheduler)"
            ) from None
        self.cluster = None
        if address == "local":
            resources = None
            if gpu:
                import torch

                if not torch.cuda.is_available():
                    raise ConfigError("the pipeline runs a stage on CUDA but this machine has no GPU; "
                                      "set the stage's device: cpu or use a --scheduler with GPU workers")  # fmt: skip
                resources = {"GPU": 1}
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, resources=resources,
                                        dashboard_address=None)  # fmt: skip
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(address, timeout=10)
            except OSError as e:
                raise ConfigError(
                    f"cannot reach the Dask scheduler at {address}: {e}; check --scheduler"
                ) from None
        workers = self.client.scheduler_info()["workers"].values()
        if gpu and not any(w.get("resources", {}).get("GPU") for w in workers):
            self.close()
            raise ConfigError(f"the pipeline runs a stage on CUDA but no worker of {address} has a GPU resource; "
                              "start GPU workers with --resources GPU=1")  # fmt: skip
        self.slots = max(1, sum(w.get("nthreads", 1) for w in workers))
        self._resources = {"GPU": 1} if gpu else None

    def submit(self, job: Job) -> cf.Future:
        """The outcome is fetched, then the task released at once: a result the client still held
        would be computed again (the folder run twice) if the worker that holds it died."""
        out: cf.Future = cf.Future()
        task = self.client.submit(run_job, job, pure=False, resources=self._resources)

        def settle(task) -> None:  # on a thread of the client's
            try:
                out.set_result(task.result())
            except BaseException as e:  # the task was lost (KilledWorker) or cancelled
                out.set_exception(e)
            finally:
                task.release()

        task.add_done_callback(settle)
        return out

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def needs_gpu(pipeline: Pipeline) -> bool:
    """Whether a stage of the pipeline is set to run on a CUDA device (its `device` parameter)."""
    return any(str(getattr(n.config, "device", "cpu")).startswith("cuda") for n in pipeline.nodes)


# ----------------------------------------------------------------------------------- driver


@dataclass
class Batch:
    """The state of a batch, as written to OUTPUT/batch.json."""

    pipeline: str
    root: str
    output: str
    executor: str
    outcomes: dict[str, Outcome] = field(default_factory=dict)
    started: float = field(default_factory=time.time)
    seconds: float = 0.0

    def counts(self) -> dict[str, int]:
        c = {"ok": 0, "cached": 0, "failed": 0, "pending": 0, "running": 0}
        for o in self.outcomes.values():
            c[o.status] = c.get(o.status, 0) + 1
        return c

    def to_json(self) -> dict:
        return {"format": FORMAT, "pipeline": self.pipeline, "root": self.root, "output": self.output,
                "executor": self.executor, "started": self.started, "seconds": round(self.seconds, 3),
                "counts": self.counts(), "folders": [asdict(o) for o in self.outcomes.values()]}  # fmt: skip

    def save(self) -> None:
        """OUTPUT/batch.json, and OUTPUT/batch.html for people."""
        from dtpipe.atomic import write_atomic
        from dtpipe.report import batch_page

        path = Path(self.output) / STATE
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = self.to_json()
        write_atomic(path, json.dumps(doc, indent=1).encode())
        write_atomic(path.with_name(PAGE), batch_page(doc, path.parent))


def run_batch(batch_jobs: Sequence[Job], executor: Executor, batch: Batch, *, retries: int = 0,
              on_event: Callable[[str, Outcome, Batch], None] | None = None) -> Batch:  # fmt: skip
    """Run every job not already up to date on `executor`, `executor.slots` at a time, retrying
    failures (except bad input and configuration, exit code 2) up to `retries` times. `on_event(kind,
    outcome, batch)` is called with kind 'cached', 'started', 'lost', 'retry', 'ok' or 'failed'. Returns the
    batch, also saved to OUTPUT/batch.json after every event."""
    import logging

    from dtpipe.record import Recorder

    if retries < 0:
        raise ConfigError(f"--retries must be >= 0, got {retries}")
    t0 = time.perf_counter()
    Path(batch.output).mkdir(parents=True, exist_ok=True)
    record = Recorder(Path(batch.output) / RECORD)
    record.open("batch", {"pipeline": batch.pipeline, "root": batch.root, "executor": batch.executor,
                          "folders": json.dumps([j.name for j in batch_jobs])})  # fmt: skip

    def event(kind: str, outcome: Outcome) -> None:
        batch.seconds = time.perf_counter() - t0
        batch.save()
        level = {"failed": logging.ERROR, "retry": logging.WARNING, "lost": logging.WARNING}
        text = f"{outcome.name}: {kind}" + (f" (attempt {outcome.attempts})" if outcome.attempts else "")
        if kind in level:
            text += f": {outcome.error}"
        record.log(level.get(kind, logging.INFO), text, "batch")
        if on_event:
            on_event(kind, outcome, batch)

    running: dict[cf.Future, tuple[Job, int]] = {}
    try:
        todo: list[Job] = []
        for job in batch_jobs:
            batch.outcomes[job.name] = Outcome(job.name)
        for job in batch_jobs:
            if up_to_date(job):
                o = batch.outcomes[job.name]
                o.status, o.summary = "cached", str(Path(job.output) / "summary.json")
                event("cached", o)
            else:
                todo.append(job)
        queue = [(job, 1) for job in todo]
        while queue or running:
            while queue and len(running) < executor.slots:
                job, attempt = queue[0]
                running[executor.submit(job)] = queue.pop(0)
                o = batch.outcomes[job.name]
                o.status, o.attempts = "running", attempt
                event("started", o)
            done, _ = cf.wait(list(running), return_when=cf.FIRST_COMPLETED)
            for f in done:
                job, attempt = running.pop(f)
                lost = batch.outcomes[job.name].lost
                try:
                    got: Outcome = f.result()
                except Exception as e:  # the worker died or the scheduler lost it
                    why = f"worker lost: {type(e).__name__}: {e}"
                    if isinstance(e, BrokenProcessPool) and lost < LOST_LIMIT:
                        o = batch.outcomes[job.name] = Outcome(
                            job.name, "pending", attempt, error=why, lost=lost + 1
                        )
                        queue.append((job, attempt))
                        event("lost", o)
                        continue
                    got = Outcome(job.name, "failed", error=why, exit_code=1)
                got = replace(got, attempts=attempt, lost=lost)
                if got.status == "failed" and got.exit_code != 2 and attempt <= retries:
                    batch.outcomes[job.name] = replace(got, status="pending")
                    queue.append((job, attempt + 1))
                    event("retry", batch.outcomes[job.name])
                    continue
                batch.outcomes[job.name] = got
                event(got.status, got)
        batch.seconds = time.perf_counter() - t0
        batch.save()
        c = batch.counts()
        record.log(logging.ERROR if c["failed"] else logging.INFO,
                   f"batch finished: {c['ok']} ran, {c['cached']} up to date, {c['failed']} failed", "batch")  # fmt: skip
    except KeyboardInterrupt:  # the folders in flight did not finish: batch.json must not say "running"
        for job, _ in running.values():
            o = batch.outcomes[job.name]
            o.status, o.error = "pending", "interrupted"
        batch.seconds = time.perf_counter() - t0
        batch.save()
        record.log(logging.WARNING, f"batch interrupted; {len(running)} folder(s) in flight run again next time",
                   "batch")  # fmt: skip
        raise
    finally:  # interrupted too: the events so far are in the record
        record.close()
    return batch
