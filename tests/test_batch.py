"""`dtpipe batch`: folders found, one corrupt scan isolated, retries, resume, batch.json."""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import shutil
import subprocess
import sys
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dtpipe import batch as b
from dtpipe.errors import ConfigError

PIPELINE = """name: light
inputs: [scans/*]
stages:
  - type: ingest
  - type: register
  - type: downsample
    ratio: 0.5
  - type: export
    name: cloud
"""


def make_archive(root: Path, n: int = 6, corrupt: int | None = 2) -> Path:
    """`n` site folders of two small PLY scans each (plus a truth/ subfolder in the first); the
    second scan of site `corrupt` is a PLY header without coordinates."""
    from dtpipe.io import RawScan, write_scan

    rng = np.random.default_rng(0)
    for i in range(n):
        d = root / "archive" / f"site_{i}"
        d.mkdir(parents=True)
        for j in range(2):
            write_scan(
                d / f"s{j}.ply", RawScan(rng.uniform(0, 1, (1500, 3)), None, None, None, f"s{j}", None)
            )
    (root / "archive" / "site_0" / "truth").mkdir()
    write_scan(
        root / "archive/site_0/truth/mesh.ply",
        RawScan(rng.uniform(0, 1, (20, 3)), None, None, None, "m", None),
    )
    if corrupt is not None:
        (root / f"archive/site_{corrupt}/s1.ply").write_bytes(
            b"ply\nformat ascii 1.0\nelement vertex 5\nend_header\n"
        )
    (root / "light.yaml").write_text(PIPELINE)
    return root / "archive"


def dtpipe(root: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "DTPIPE_CACHE": str(root / "cache"), "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "dtpipe", *args], capture_output=True, text=True, env=env,
                          cwd=root, timeout=300)  # fmt: skip


def test_folders_are_the_shallowest_ones_holding_scans(tmp_path):
    archive = make_archive(tmp_path, n=3, corrupt=None)
    names = [p.name for p in b.folders(archive)]
    assert names == ["site_0", "site_1", "site_2"]  # site_0/truth belongs to site_0
    assert [p.name for p in b.folders(archive, "site_[12]")] == ["site_1", "site_2"]
    assert b.folders(archive, exclude=[archive / "site_1"]) == [archive / "site_0", archive / "site_2"]
    with pytest.raises(ConfigError, match="no folder matches --pattern 'hall_\\*'"):
        b.jobs(archive, tmp_path / "light.yaml", tmp_path / "out", tmp_path / "cache", pattern="hall_*")


def test_folders_holding_recordings_and_ros2_bags_are_scan_folders(tmp_path):
    from dtpipe.io import RawScan
    from dtpipe.io.recording import write_recording

    frame = RawScan(np.zeros((4, 3)), None, None, None, "f", None, time=0.0)
    for name in ("walk_a", "walk_b", "walk_c"):
        (tmp_path / name).mkdir()
    write_recording(tmp_path / "walk_a" / "walk.mcap", [frame])
    write_recording(tmp_path / "walk_b" / "bag", [frame])  # sqlite3 storage: no scan suffix inside
    write_recording(tmp_path / "walk_c" / "bag", [frame], storage="mcap")  # its .mcap is the bag's own
    assert [p.name for p in b.folders(tmp_path)] == ["walk_a", "walk_b", "walk_c"]
    assert [p.name for p in b.scans_in(tmp_path / "walk_b")] == ["bag"]


EXECUTORS = {
    "one-worker": ["--jobs", "1"],
    "processes": ["--jobs", "2"],
    "dask": ["--scheduler", "local", "--jobs", "2"],
}


@pytest.mark.parametrize("executor", list(EXECUTORS))
@pytest.mark.slow
def test_a_corrupt_scan_fails_its_folder_only_and_a_rerun_retries_only_it(tmp_path, executor):
    how = EXECUTORS[executor]
    archive = make_archive(tmp_path)
    r = dtpipe(tmp_path, "batch", str(archive), "--pipeline", "light.yaml", "--output", "out", *how)
    assert r.returncode == 3, r.stderr
    assert f"failed site_2: ingest: {archive / 'site_2/s1.ply'}: vertex element has no x, y, z" in r.stdout
    assert (
        "│ ingest: site_2/s1.ply: vertex element has no x, y, z (no properties); re-export" in r.stdout
    )  # the table
    doc = json.loads((tmp_path / "out" / "batch.json").read_text())
    status = {f["name"]: f for f in doc["folders"]}
    assert doc["counts"]["ok"] == 5 and doc["counts"]["failed"] == 1
    assert status["site_2"]["status"] == "failed" and status["site_2"]["exit_code"] == 2
    assert status["site_2"]["attempts"] == 1  # bad input is not retried: it fails the same way
    assert "site_2/s1.ply" in status["site_2"]["error"]
    for i in (0, 1, 3, 4, 5):
        assert status[f"site_{i}"]["status"] == "ok" and status[f"site_{i}"]["stages_run"] == 4
        assert json.loads((tmp_path / f"out/site_{i}/summary.json").read_text())["status"] == "ok"
    before = {i: (tmp_path / f"out/site_{i}/summary.json").stat().st_mtime_ns for i in (0, 1, 3, 4, 5)}
    # batch.mcap: a foxglove.Log per event (6 started, 6 ended) and one for the end of the batch
    from mcap.reader import make_reader

    with open(tmp_path / "out" / "batch.mcap", "rb") as f:
        logs = [(s.name, m) for s, _, m in make_reader(f).iter_messages(topics=["/dtpipe/log"])]
    assert len(logs) == 13 and {name for name, _ in logs} == {"foxglove.Log"}
    assert sum(b"site_2: failed" in m.data for _, m in logs) == 1

    # the second invocation runs nothing for the five and runs the failed one again
    r = dtpipe(tmp_path, "batch", str(archive), "-p", "light.yaml", "-o", "out", *how)
    assert r.returncode == 3
    doc = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert doc["counts"] == {"ok": 0, "cached": 5, "failed": 1, "pending": 0, "running": 0}
    assert before == {i: (tmp_path / f"out/site_{i}/summary.json").stat().st_mtime_ns for i in before}

    # fixed, it runs; the others still do not
    from dtpipe.io import RawScan, write_scan

    write_scan(archive / "site_2/s1.ply", RawScan(np.random.default_rng(1).uniform(0, 1, (1500, 3)), None, None,
                                                   None, "s1", None))  # fmt: skip
    r = dtpipe(tmp_path, "batch", str(archive), "-p", "light.yaml", "-o", "out", *how)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert doc["counts"]["ok"] == 1 and doc["counts"]["cached"] == 5


def test_a_matched_folder_without_scans_fails_without_using_the_files_inputs(tmp_path):
    make_archive(tmp_path, n=1, corrupt=None)
    (tmp_path / "archive" / "site_9").mkdir()
    r = dtpipe(tmp_path, "batch", "archive", "-p", "light.yaml", "-o", "out", "--pattern", "site_*")
    assert r.returncode == 3
    doc = json.loads((tmp_path / "out" / "batch.json").read_text())
    bad = next(f for f in doc["folders"] if f["name"] == "site_9")
    assert bad["status"] == "failed" and "no scan files" in bad["error"] and bad["exit_code"] == 2


def test_usage_errors_exit_2(tmp_path):
    make_archive(tmp_path, n=1, corrupt=None)
    r = dtpipe(tmp_path, "batch", "nowhere", "-p", "light.yaml", "-o", "out")
    assert r.returncode == 2 and "not a folder" in r.stderr
    r = dtpipe(tmp_path, "batch", "archive", "-p", "light.yaml", "-o", "out", "--set", "downsample.ratio=3")
    assert r.returncode == 2 and "ratio" in r.stderr


class Scripted:
    """An executor whose jobs end as scripted: outcomes[name] is a list, one per attempt."""

    slots = 2

    def __init__(self, outcomes: dict[str, list[b.Outcome]]) -> None:
        self.outcomes, self.submitted = outcomes, []

    def submit(self, job: b.Job) -> cf.Future:
        self.submitted.append(job.name)
        f: cf.Future = cf.Future()
        got = self.outcomes[job.name].pop(0)
        if isinstance(got, BaseException):
            f.set_exception(got)
        else:
            f.set_result(got)
        return f

    def close(self) -> None:
        pass


def test_failures_are_retried_up_to_retries_and_bad_input_is_not(tmp_path):
    def job(name: str) -> b.Job:
        return b.Job(
            name, str(tmp_path / "p.yaml"), (), str(tmp_path / "out" / name), str(tmp_path / "cache")
        )

    flaky, broken, bad, lost = (
        b.Outcome(n, "failed", error="boom", exit_code=1) for n in ("a", "b", "c", "d")
    )
    ex = Scripted({
        "a": [flaky, b.Outcome("a", "ok", seconds=1.0)],  # fails once, then succeeds
        "b": [broken, broken, broken],  # fails every time
        "c": [replace(bad, exit_code=2)],  # bad input: never retried
        "d": [BrokenProcessPool("worker died"), b.Outcome("d", "ok")],  # lost with its pool once
        "e": [BrokenProcessPool("worker died")] * 6,  # breaks the pool every time
    })  # fmt: skip
    state = b.Batch("p.yaml", str(tmp_path), str(tmp_path / "out"), "scripted")
    events = []
    b.run_batch(
        [job(n) for n in "abcde"], ex, state, retries=2, on_event=lambda k, o, _: events.append((k, o.name))
    )
    got = {n: (o.status, o.attempts, o.lost) for n, o in state.outcomes.items()}
    # a loss with a broken pool does not spend a retry, up to LOST_LIMIT (3) times; then each does
    assert got == {"a": ("ok", 2, 0), "b": ("failed", 3, 0), "c": ("failed", 1, 0), "d": ("ok", 1, 1),
                   "e": ("failed", 3, 3)}  # fmt: skip
    assert sorted(ex.submitted) == ["a", "a", "b", "b", "b", "c", "d", "d"] + ["e"] * 6
    assert ("retry", "a") in events and ("retry", "c") not in events and ("lost", "d") in events
    assert "worker lost: BrokenProcessPool" in state.outcomes["e"].error
    doc = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert doc["counts"]["ok"] == 2 and doc["counts"]["failed"] == 3
    with pytest.raises(ConfigError):
        b.run_batch([], ex, state, retries=-1)


def test_a_pipeline_with_a_cuda_stage_asks_for_a_gpu(tmp_path):
    from dtpipe import config

    archive = make_archive(tmp_path, n=1, corrupt=None)
    scans = [str(p) for p in b.scans_in(archive / "site_0")]
    stages = "stages:\n  - type: ingest\n  - type: register\n  - type: segment\n  - type: complete\n"
    (tmp_path / "cpu.yaml").write_text("name: c\ninputs: [x]\n" + stages)
    (tmp_path / "gpu.yaml").write_text("name: g\ninputs: [x]\n" + stages + "    device: cuda\n")
    assert not b.needs_gpu(config.load(tmp_path / "cpu.yaml", inputs=scans))
    assert b.needs_gpu(config.load(tmp_path / "gpu.yaml", inputs=scans))


def test_file_parameters_given_with_set_reach_workers_as_absolute_paths(tmp_path, monkeypatch):
    """A file given with --set is relative to where `dtpipe batch` was run, wherever the job runs."""
    archive = make_archive(tmp_path, n=1, corrupt=None)
    stages = "stages:\n  - type: ingest\n  - type: register\n  - type: segment\n  - type: complete\n"
    (tmp_path / "c.yaml").write_text("name: c\ninputs: [x]\n" + stages)
    (tmp_path / "models").mkdir()
    shutil.copy(b.__file__, tmp_path / "models" / "m.safetensors")  # any file: only its path matters here
    monkeypatch.chdir(tmp_path)
    sets = ["complete.model=models/m.safetensors", "complete.seed=3"]
    (job,) = b.jobs(archive, tmp_path / "c.yaml", tmp_path / "out", tmp_path / "cache", overrides=sets)
    monkeypatch.chdir(archive)  # a worker elsewhere
    node = b.load(job).node("complete")
    assert node.config.model == tmp_path / "models" / "m.safetensors" and node.config.seed == 3


@pytest.mark.slow
def test_two_batches_at_once_on_one_cache_finish_with_identical_outputs(tmp_path):
    """Two `dtpipe batch` processes on the same folders and cache, started together, each with two
    workers: both succeed, every folder's exported cloud is the same bytes in both outputs, and
    every cache entry re-hashes clean (writers of one entry serialise; readers see whole entries)."""
    from dtpipe.cache import Cache

    archive = make_archive(tmp_path, n=6, corrupt=None)
    env = {**os.environ, "DTPIPE_CACHE": str(tmp_path / "cache")}
    procs = [
        subprocess.Popen([sys.executable, "-m", "dtpipe", "batch", str(archive), "-p", "light.yaml", "-o", out,
                          "--jobs", "2"], cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for out in ("one", "two")
    ]  # fmt: skip
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()
    for i in range(6):
        a, b_ = (sorted((tmp_path / out / f"site_{i}").glob("cloud_*")) for out in ("one", "two"))
        assert [f.name for f in a] == [f.name for f in b_] and a
        assert all(x.read_bytes() == y.read_bytes() for x, y in zip(a, b_, strict=True))
    store = Cache(tmp_path / "cache")
    entries = store.entries()
    assert entries and [e for e in entries if store.verify(e)] == []
    # identical stage work was done once: one entry per (stage, key), six folders' worth
    assert len({(e.stage, e.key) for e in entries}) == len(entries) == 6 * 4


def _workers(pid: int) -> list[int]:
    """The pool's worker processes among `pid`'s children (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid and b"spawn_main" in cmd:
            out.append(int(d.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds worker processes in /proc")
@pytest.mark.parametrize("executor", ["processes", "dask"])
@pytest.mark.slow
def test_killing_a_worker_mid_batch_loses_no_finished_folder(tmp_path, executor):
    """SIGKILL one worker while folders are running. The pool fails the dead worker's folders and
    dtpipe retries them; Dask's nanny restarts the worker and the scheduler reruns its task. Either
    way the batch ends with every folder done, and what had finished is neither lost nor redone."""
    import signal
    import time

    from dtpipe.io import RawScan, write_scan

    archive = make_archive(tmp_path, n=8, corrupt=None)
    rng = np.random.default_rng(3)
    for d in sorted(archive.glob("site_*")):  # bigger scans: a folder takes long enough to be caught running
        for j in range(2):
            write_scan(
                d / f"s{j}.ply", RawScan(rng.uniform(0, 1, (60_000, 3)), None, None, None, f"s{j}", None)
            )
    env = {**os.environ, "DTPIPE_CACHE": str(tmp_path / "cache")}
    proc = subprocess.Popen([sys.executable, "-m", "dtpipe", "batch", str(archive), "-p", "light.yaml", "-o", "out",
                             *EXECUTORS[executor], "--retries", "1"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    state = tmp_path / "out" / "batch.json"
    finished: dict[str, int] = {}
    killed = 0
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        try:
            doc = json.loads(state.read_text())
        except (OSError, ValueError):
            doc = {"folders": []}
        ok = [f["name"] for f in doc["folders"] if f["status"] == "ok"]
        running = [f["name"] for f in doc["folders"] if f["status"] == "running"]
        workers = _workers(proc.pid)
        if ok and running and workers:
            finished = {n: (tmp_path / "out" / n / "summary.json").stat().st_mtime_ns for n in ok}
            killed = workers[0]
            os.kill(killed, signal.SIGKILL)
            break
        time.sleep(0.02)
    out, err = proc.communicate(timeout=300)
    assert finished, "the batch ended before a worker could be killed mid-run"
    assert proc.returncode == 0, out.decode() + err.decode()
    doc = json.loads(state.read_text())
    assert doc["counts"]["ok"] == 8
    assert killed not in _workers(proc.pid)
    assert all(f["attempts"] == 1 for f in doc["folders"])  # a lost worker spends no retry
    if executor == "processes":  # Dask reruns the task itself: dtpipe never hears of the loss
        assert [f for f in doc["folders"] if f["lost"] == 1], "the killed worker's folders were run again"
    for name, mtime in finished.items():  # what had finished was neither lost nor redone
        assert (tmp_path / "out" / name / "summary.json").stat().st_mtime_ns == mtime


def test_the_end_table_of_a_large_batch_lists_what_did_not_succeed():
    from rich.console import Console

    from dtpipe.display import batch_table

    state = b.Batch("p.yaml", "archive", "out", "2 processes")
    for i in range(60):
        state.outcomes[f"site_{i}"] = b.Outcome(f"site_{i}", "ok", 1, 2.0, 4)
    state.outcomes["site_7"] = b.Outcome("site_7", "failed", 2, 1.0, error="station_2.e57: truncated file")
    con = Console(width=120, record=True)
    con.print(batch_table(state))
    text = con.export_text()
    assert "site_7" in text and "truncated file" in text and "site_8" not in text
    assert "59 folders that succeeded are not listed" in text
    con = Console(width=120, record=True)
    con.print(batch_table(state, max_rows=100))
    assert "site_8" in con.export_text()


def test_without_dask_the_scheduler_option_says_how_to_install_it(monkeypatch):
    from dtpipe.errors import MissingDependency

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(MissingDependency, match=r"pip install 'dtpipe\[dask\]'") as err:
        b.Dask("local", 2)
    assert err.value.exit_code == 2
    pool = b.Processes(1)  # the local executors need no Dask
    assert pool.submit(b.Job("x", "p.yaml", (), "out/x", "cache")).result().error.endswith("check --pattern")
    pool.close()


@pytest.mark.slow
def test_a_dry_run_says_per_folder_what_would_run_and_runs_nothing(tmp_path):
    archive = make_archive(tmp_path, n=3, corrupt=None)
    r = dtpipe(tmp_path, "batch", str(archive), "-p", "light.yaml", "-o", "out", "--dry-run")
    assert r.returncode == 0, r.stderr
    assert (
        r.stdout.count("runs 4 of 4 stages: ingest: not in cache") == 3
        and "3 would run, 0 up to date" in r.stdout
    )
    assert not (tmp_path / "out").exists()
    assert dtpipe(tmp_path, "batch", str(archive), "-p", "light.yaml", "-o", "out").returncode == 0
    state = (tmp_path / "out" / "batch.json").stat().st_mtime_ns
    r = dtpipe(tmp_path, "batch", str(archive), "-p", "light.yaml", "-o", "out", "-n")
    assert r.stdout.count("up to date") == 4 and "0 would run, 3 up to date" in r.stdout  # 3 rows + the line
    r = dtpipe(
        tmp_path,
        "batch",
        str(archive),
        "-p",
        "light.yaml",
        "-o",
        "out",
        "-n",
        "--set",
        "downsample.ratio=0.4",
    )
    assert r.stdout.count("runs 2 of 4 stages: downsample: param ratio changed (0.5 -> 0.4)") == 3
    assert (tmp_path / "out" / "batch.json").stat().st_mtime_ns == state  # nothing was written


class Interrupted:
    """Two slots: the first job never finishes, submitting the second is a Ctrl-C."""

    slots = 2

    def submit(self, job: b.Job) -> cf.Future:
        if job.name == "b":
            raise KeyboardInterrupt
        return cf.Future()

    def close(self) -> None:
        pass


def test_an_interrupted_batch_does_not_leave_folders_marked_running(tmp_path):
    jobs = [b.Job(n, "p.yaml", ("x.ply",), str(tmp_path / "out" / n), str(tmp_path / "cache")) for n in "abc"]
    state = b.Batch("p.yaml", str(tmp_path), str(tmp_path / "out"), "scripted")
    with pytest.raises(KeyboardInterrupt):
        b.run_batch(jobs, Interrupted(), state)
    doc = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert {f["name"]: (f["status"], f["error"]) for f in doc["folders"]} == {
        "a": ("pending", "interrupted"), "b": ("pending", None), "c": ("pending", None)
    }  # fmt: skip
    assert (tmp_path / "out" / "batch.mcap").is_file()  # the record was finished
