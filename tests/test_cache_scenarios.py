"""Cache behaviour as scenarios: which stages run, which come from the cache, and why."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TOY_CHAIN

from dtpipe import config, engine, registry
from dtpipe.cache import Cache

ALL = ["toy_source", "toy_merge", "toy_shift", "toy_sample", "toy_slow"]


def run(path: Path, *, overrides=(), output=None, **kw) -> engine.RunResult:
    pipe = config.load(path, overrides=overrides, output=output)
    return engine.run(pipe, Cache(), **kw)


def reasons(path: Path, *, overrides=(), **kw) -> dict[str, str | None]:
    pipe = config.load(path, overrides=overrides)
    return {s.tag: s.reason for s in engine.plan(pipe, Cache(), **kw).steps}


def final_points(result: engine.RunResult) -> np.ndarray:
    store = Cache()
    step = result.summary["stages"][-1]
    return store.load(store.lookup(step["type"], step["key"])).points


def test_first_run_runs_every_stage(toy_pipeline):
    r = run(toy_pipeline(TOY_CHAIN))
    assert r.ran == ALL and r.cached == []
    assert [s["status"] for s in r.summary["stages"]] == ["run"] * 5


def test_nothing_changed_nothing_runs(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    first = run(p)
    again = run(p)
    assert again.ran == []
    assert again.cached == ALL
    assert [s["key"] for s in again.summary["stages"]] == [s["key"] for s in first.summary["stages"]]
    np.testing.assert_array_equal(final_points(first), final_points(again))


def test_one_param_changed_reruns_that_stage_and_downstream_upstream_stays_cached(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    r = run(p, overrides=["toy_shift.offset=2.5"])
    assert r.ran == ["toy_shift", "toy_sample", "toy_slow"]
    assert r.cached == ["toy_source", "toy_merge"]


def test_editing_the_file_is_the_same_as_an_override(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p, overrides=["toy_sample.ratio=0.25"])
    p.write_text(p.read_text().replace("ratio: 0.5", "ratio: 0.25"))
    assert run(p).ran == []


def test_a_default_written_out_changes_nothing(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    p.write_text(p.read_text().replace("- type: toy_slow", "- type: toy_slow\n    label: a"))
    assert run(p).ran == []


def test_stage_version_bump_reruns_that_stage_and_downstream(toy_pipeline, monkeypatch):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    import dtpipe_toy_stages

    monkeypatch.setattr(dtpipe_toy_stages.sample, "VERSION", 2)
    registry.get.cache_clear()
    why = reasons(p)
    assert why["toy_sample"] == "stage version changed (1 -> 2)"
    assert why["toy_slow"] == "upstream changed"
    r = run(p)
    assert r.ran == ["toy_sample", "toy_slow"]
    assert r.cached == ["toy_source", "toy_merge", "toy_shift"]


def test_input_file_changed_reruns_everything_from_the_source(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    scan = p.parent / "scans" / "a.txt"
    scan.write_text(scan.read_text() + "\n7 7 7")
    why = reasons(p)
    assert why["toy_source"] == "input changed (modified a.txt)"
    assert run(p).ran == ALL


def test_input_touched_but_unchanged_is_still_cached(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    scan = p.parent / "scans" / "a.txt"
    os.utime(scan, (time.time() + 5, time.time() + 5))
    assert run(p).ran == []


def test_added_input_file_is_named(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    (p.parent / "scans" / "c.txt").write_text("1 2 3\n4 5 6\n")
    assert reasons(p)["toy_source"] == "input changed (added c.txt)"


def test_dry_run_reasons(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    assert set(reasons(p).values()) == {"not in cache"}
    run(p)
    assert set(reasons(p).values()) == {None}
    why = reasons(p, overrides=["toy_shift.offset=3"])
    assert why == {
        "toy_source": None,
        "toy_merge": None,
        "toy_shift": "param offset changed (1.0 -> 3.0)",
        "toy_sample": "upstream changed",
        "toy_slow": "upstream changed",
    }
    why = reasons(p, overrides=["toy_sample.ratio=0.3", "toy_sample.seed=4"])
    assert why["toy_sample"] == "params ratio, seed changed"
    assert reasons(p, force=["toy_merge"])["toy_merge"] == "forced"
    assert reasons(p, force=["toy_merge"])["toy_shift"] is None


def test_dry_run_runs_nothing_and_writes_nothing(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    reasons(p)
    assert not (p.parent / "out").exists()
    assert Cache().entries() == []


def test_force_reruns_only_that_stage(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    first = run(p)
    r = run(p, force=["toy_shift"])
    assert r.ran == ["toy_shift"]
    assert r.summary["stages"][2]["reason"] == "forced"
    np.testing.assert_array_equal(final_points(first), final_points(r))


def test_from_reruns_that_stage_and_everything_downstream(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    r = run(p, from_="toy_shift")
    assert r.ran == ["toy_shift", "toy_sample", "toy_slow"]
    assert r.summary["stages"][3]["reason"] == "forced (--from toy_shift)"


def test_until_runs_only_what_that_stage_needs(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    r = run(p, until="toy_merge")
    assert r.ran == ["toy_source", "toy_merge"]
    assert [s["status"] for s in r.summary["stages"]][2:] == ["skipped"] * 3
    assert run(p).ran == ["toy_shift", "toy_sample", "toy_slow"]


def test_seeded_stochastic_stage_gives_the_same_result_cached_and_fresh(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    first = final_points(run(p))
    fresh = final_points(run(p, force=["toy_sample"]))
    np.testing.assert_array_equal(first, fresh)
    other = final_points(run(p, overrides=["toy_sample.seed=1"]))
    assert not np.array_equal(first, other)


def test_cache_and_project_move_to_another_machine(toy_pipeline, tmp_path, monkeypatch):
    p = toy_pipeline(TOY_CHAIN)
    first = run(p)
    moved = tmp_path / "elsewhere"
    shutil.copytree(p.parent, moved, ignore=shutil.ignore_patterns("cache", "out"))
    shutil.copytree(tmp_path / "cache", tmp_path / "cache2")
    monkeypatch.setenv("DTPIPE_CACHE", str(tmp_path / "cache2"))
    r = run(moved / p.name)
    assert r.ran == []
    assert [s["key"] for s in r.summary["stages"]] == [s["key"] for s in first.summary["stages"]]


def test_a_failed_stage_keeps_finished_work_and_says_how_to_resume(toy_pipeline):
    from dtpipe.errors import StageFailed

    p = toy_pipeline(TOY_CHAIN)
    with pytest.raises(StageFailed) as err:
        run(p, overrides=["toy_shift.fail=true"])
    msg = str(err.value)
    assert "stage 'toy_shift' (toy_shift) failed on toy_merge: RuntimeError: shift was asked to fail" in msg
    assert "resume at 'toy_shift'" in msg and err.value.exit_code == 1
    summary = json.loads((p.parent / "out" / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert [s["status"] for s in summary["stages"]] == ["run", "run", "failed"]
    r = run(p)
    assert r.ran == ["toy_shift", "toy_sample", "toy_slow"]


def test_a_corrupt_entry_is_found_by_verify_and_recomputed(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    store = Cache()
    entry = next(e for e in store.entries() if e.stage == "toy_merge")
    blob = next(entry.path.glob("b*.npy"))
    data = bytearray(blob.read_bytes())
    data[-1] ^= 0xFF
    blob.write_bytes(bytes(data))
    assert store.verify(entry) is not None
    assert all(store.verify(e) is None for e in store.entries() if e.key != entry.key)
    store.invalidate(entry)
    assert reasons(p)["toy_merge"] == "cache entry corrupt"
    r = run(p)
    assert r.ran == ["toy_merge"]
    assert store.verify(store.lookup("toy_merge", entry.key)) is None


def test_an_entry_without_its_marker_is_never_read(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    first = run(p)
    store = Cache()
    entry = next(e for e in store.entries() if e.stage == "toy_sample")
    (entry.path / "status.json").unlink()
    for f in entry.path.glob("b*.npy"):
        f.write_bytes(b"garbage")
    assert store.lookup("toy_sample", entry.key) is None
    r = run(p)
    assert r.ran == ["toy_sample"]
    np.testing.assert_array_equal(final_points(first), final_points(r))


def test_gc_keeps_the_entries_of_the_last_runs(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    run(p, overrides=["toy_shift.offset=5"])
    store = Cache()
    assert len(store.entries()) == 8
    removed, freed = store.gc(keep_last=1)
    assert sorted(e.stage for e in removed) == ["toy_sample", "toy_shift", "toy_slow"] and freed > 0
    assert run(p, overrides=["toy_shift.offset=5"]).ran == []


def test_gc_max_size_drops_least_recently_used_first(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    store = Cache()
    entries = sorted(store.entries(), key=lambda e: e.last_used)
    newest = entries[-1]
    removed, _ = store.gc(max_size=newest.size)
    assert [e.key for e in store.entries()] == [newest.key]
    assert len(removed) == 4


def _cli(*args: str, env: dict | None = None, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "dtpipe", *args],
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def test_killed_run_leaves_no_entry_that_a_later_run_reads_and_keeps_finished_ones(toy_pipeline, tmp_path):
    p = toy_pipeline(TOY_CHAIN)
    flag = tmp_path / "in-slow-stage"
    proc = _cli("run", str(p), env={"DTPIPE_TEST_SIGNAL": str(flag), "DTPIPE_TEST_PAUSE": "60"})
    deadline = time.time() + 60
    while not flag.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "the run never reached the slow stage"
        time.sleep(0.05)
    store = Cache()
    # Entries are written behind the running stage; the ones finished by now must survive the kill.
    while len(store.entries()) < 4 and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert sorted(e.stage for e in store.entries()) == ["toy_merge", "toy_sample", "toy_shift", "toy_source"]
    assert not (p.parent / "out" / "run.mcap").exists()
    # As if the kill had come while the entry was being written: a folder without its marker.
    slow_key = next(s for s in engine.plan(config.load(p), store).steps if s.tag == "toy_slow").key
    half = store.root / "entries" / "toy_slow" / slow_key
    half.mkdir(parents=True)
    (half / "b0000.npy").write_bytes(b"\x93NUMPY half")
    r = run(p)
    assert r.ran == ["toy_slow"]
    assert r.cached == ["toy_source", "toy_merge", "toy_shift", "toy_sample"]
    assert store.verify(store.lookup("toy_slow", slow_key)) is None


def test_a_weights_file_counts_by_content_not_path(toy_pipeline, tmp_path):
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "w.txt").write_text("2.0")
    p = toy_pipeline(TOY_CHAIN + "- type: toy_weigh\n  weights: models/w.txt\n")
    first = run(p)
    assert config.load(p).node("toy_weigh").config.weights == tmp_path / "models" / "w.txt"
    (tmp_path / "models" / "w.txt").write_text("3.0")
    assert reasons(p)["toy_weigh"] == "weights file changed (w.txt)"
    assert run(p).ran == ["toy_weigh"]
    # the same content under another folder is the same key
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "w.txt").write_text("2.0")
    p.write_text(p.read_text().replace("models/w.txt", "other/w.txt"))
    again = run(p)
    assert again.ran == [] and again.summary["stages"][-1]["key"] == first.summary["stages"][-1]["key"]


def test_a_file_given_with_set_is_relative_to_the_current_folder(toy_pipeline, tmp_path, monkeypatch):
    """In the pipeline file a path is relative to the file; on the command line (--set), as with
    --input, to where the command runs."""
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "w.txt").write_text("2.0")
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "mine.txt").write_text("4.0")
    p = toy_pipeline(TOY_CHAIN + "- type: toy_weigh\n  weights: models/w.txt\n")
    monkeypatch.chdir(tmp_path / "work")
    assert config.load(p).node("toy_weigh").config.weights == tmp_path / "models" / "w.txt"
    got = config.load(p, overrides=["toy_weigh.weights=mine.txt"]).node("toy_weigh").config.weights
    assert got == tmp_path / "work" / "mine.txt"


def test_a_missing_weights_file_is_a_config_error(toy_pipeline):
    from dtpipe.errors import ConfigError

    p = toy_pipeline(TOY_CHAIN + "- type: toy_weigh\n  weights: models/none.txt\n")
    with pytest.raises(
        ConfigError,
        match=r"toy.yaml:13: stages\[5\] \(toy_weigh\): 'weights': no such file 'models/none.txt'",
    ):
        config.load(p)


def test_a_stage_another_process_finished_while_this_run_waited_is_taken_from_the_cache(
    toy_pipeline, tmp_path
):
    """Planned before another run finished the same work (two batch workers on one folder's
    stages): each stage finds the entry under its lock, takes it, and reports it as cached."""
    p = toy_pipeline(TOY_CHAIN)
    pipe = config.load(p, output=tmp_path / "late")
    store = Cache()
    late = engine.plan(pipe, store)  # nothing cached yet: every stage would run
    assert all(s.reason for s in late.steps)
    first = run(p)  # the other process
    r = engine.execute(late, store)
    assert r.ran == [] and r.cached == ALL
    assert [s["key"] for s in r.summary["stages"]] == [s["key"] for s in first.summary["stages"]]
    np.testing.assert_array_equal(final_points(first), final_points(r))


def test_a_stage_runs_once_per_item_on_its_second_port(toy_pipeline):
    """toy_lift's cloud port is its second (the first, a mesh, is optional): each item of the
    source's collection goes to that port, the first stays empty."""
    r = run(toy_pipeline("- type: toy_source\n- type: toy_lift\n  dz: 2.5\n"))
    store = Cache()
    source, lift = (store.load(store.lookup(st["type"], st["key"])) for st in r.summary["stages"])
    assert [c.name for c in lift] == [c.name for c in source] == ["scans/a.txt", "scans/b.txt"]
    for before, after in zip(source, lift, strict=True):
        np.testing.assert_allclose(after.points, before.points + [0, 0, 2.5])
