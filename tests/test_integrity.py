"""No silent corruption: damaged cache entries are found when read, what was built from them follows,
and nothing outside dtpipe's own temporaries is ever removed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TOY_CHAIN

from dtpipe import config, engine
from dtpipe.atomic import owner_alive, temp_path
from dtpipe.cache import Cache, content_digest
from dtpipe.errors import CorruptEntry


def run(path: Path, *, overrides=(), **kw) -> engine.RunResult:
    return engine.run(config.load(path, overrides=overrides), Cache(), **kw)


def reasons(path: Path, **kw) -> dict[str, str | None]:
    return {s.tag: s.reason for s in engine.plan(config.load(path), Cache(), **kw).steps}


def final_points(result: engine.RunResult) -> np.ndarray:
    store = Cache()
    step = result.summary["stages"][-1]
    return np.asarray(store.load(store.lookup(step["type"], step["key"])).points)


def entry_of(stage: str):
    return next(e for e in Cache().entries() if e.stage == stage)


def flip(path: Path, at: float = 0.5) -> None:
    """Flip one byte in place: the file keeps its size (and .npy header, when `at` is past it)."""
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0x5A
    path.write_bytes(bytes(data))


def points_file(entry) -> Path:
    index = json.loads((entry.path / "artifact.json").read_text())
    return entry.path / index["blobs"]["points"]["file"]


# ---------------------------------------------------------------------------- damaged entries


def test_a_byte_flipped_in_a_cached_array_is_found_on_load_and_never_reaches_the_output(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    clean = final_points(run(p))  # toy_slow's label changes its key, not its output
    sample = entry_of("toy_sample")
    flip(points_file(sample), 0.7)  # past the header: same size, loads fine without the check
    with pytest.raises(CorruptEntry, match=r"toy_sample/\w+ is damaged: b0000.npy: content does not match"):
        Cache().load(sample)
    r = run(p, overrides=["toy_slow.label=b"])  # toy_slow runs and needs toy_sample's output
    got = {s["tag"]: s for s in r.summary["stages"]}
    assert got["toy_sample"]["status"] == "run"
    assert got["toy_sample"]["reason"].startswith("cache entry damaged (b0000.npy: content does not match")
    assert any("is damaged" in w and "recomputed" in w for w in got["toy_sample"]["warnings"])
    assert r.summary["status"] == "ok"
    np.testing.assert_array_equal(final_points(r), clean)
    assert Cache().verify(Cache().lookup("toy_sample", sample.key)) is None


def test_entries_built_from_a_damaged_one_are_dropped_with_it(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    store = Cache()
    shift = entry_of("toy_shift")
    below = {e.stage for e in store.downstream([shift.key])}
    assert below == {"toy_sample", "toy_slow"}
    flip(points_file(shift), 0.8)
    r = run(p, overrides=["toy_slow.label=c"])  # toy_slow loads toy_sample: toy_shift is never read
    assert r.ran == ["toy_slow"]
    # `cache verify` drops the damaged entry and everything built from it.
    out = subprocess.run(
        [sys.executable, "-m", "dtpipe", "cache", "verify"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 1, out.stderr
    assert "toy_shift" in out.stdout and "3 built from them dropped" in out.stdout
    why = reasons(p)
    assert why["toy_shift"] == why["toy_sample"] == "cache entry corrupt"
    assert why["toy_source"] is None and why["toy_merge"] is None and why["toy_slow"] is not None
    assert run(p).ran == ["toy_shift", "toy_sample", "toy_slow"]


@pytest.mark.parametrize("rounds", range(3))
def test_a_cached_entry_with_a_damaged_npy_header_is_recomputed_without_an_internal_error(
    toy_pipeline, rounds
):
    """The writer thread records cached stages while the main thread finds one damaged and drops it."""
    p = toy_pipeline(TOY_CHAIN)
    clean = final_points(run(p))
    for stage in ("toy_shift", "toy_sample"):
        f = points_file(entry_of(stage))
        data = bytearray(f.read_bytes())
        data[10:30] = b"?" * 20  # inside the .npy header's dict
        f.write_bytes(bytes(data))
    r = run(p, overrides=["toy_slow.label=d"])
    assert r.summary["status"] == "ok"
    assert r.ran == ["toy_shift", "toy_sample", "toy_slow"]
    np.testing.assert_array_equal(final_points(r), clean)


def test_a_blob_path_leading_out_of_its_entry_is_never_followed(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    store = Cache()
    sample, shift = entry_of("toy_sample"), entry_of("toy_shift")
    # Tamper like someone who knows the format: point a blob at another entry's file and fix the
    # marker's digest of artifact.json so that the index itself passes its check.
    index = json.loads((sample.path / "artifact.json").read_text())
    index["blobs"]["points"]["file"] = f"../{shift.key}/{points_file(shift).name}"
    data = json.dumps(index).encode()
    (sample.path / "artifact.json").write_bytes(data)
    status = json.loads((sample.path / "status.json").read_text())
    from dtpipe.cache import HashingWriter

    w = HashingWriter()
    w.write(data)
    status["files"]["artifact.json"] = [len(data), w.hexdigest()]
    (sample.path / "status.json").write_text(json.dumps(status))
    entry = store.lookup("toy_sample", sample.key)
    with pytest.raises(CorruptEntry, match="is not a file of the entry"):
        store.load(entry)
    assert "is not a file of the entry" in store.verify(entry)
    # A marker listing a file outside the entry makes no entry at all.
    status["files"]["../../escape"] = [0, "0" * 32]
    (sample.path / "status.json").write_text(json.dumps(status))
    assert store.lookup("toy_sample", sample.key) is None


def test_content_digest_is_what_the_marker_keeps(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    store = Cache()
    for e in store.entries():
        assert e.status["content"] == content_digest(store.load(e))


# ---------------------------------------------------------------------------- what a key holds


def test_the_file_beside_a_model_counts_in_the_key_and_the_twin_follows(toy_pipeline, tmp_path):
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "w.txt").write_text("2.0")
    (tmp_path / "models" / "w.json").write_text('{"gain": 1.0}')
    p = toy_pipeline(TOY_CHAIN + "- type: toy_weigh\n  weights: models/w.txt\n- type: toy_lift\n")
    first = run(p)
    (tmp_path / "models" / "w.json").write_text('{"gain": 3.0}')
    assert reasons(p)["toy_weigh"] == "weights file changed (w.json)"
    r = run(p)
    assert r.ran == ["toy_weigh", "toy_lift"]
    assert not np.allclose(final_points(r), final_points(first))


def test_complete_counts_its_models_json():
    from dtpipe import registry
    from dtpipe.completion.shipped import SHIPPED

    stage = registry.get("complete")
    files = stage.asset_files("model", SHIPPED.with_suffix(".safetensors"))
    assert sorted(f.suffix for f in files) == [".json", ".safetensors"]


def test_forcing_a_stage_whose_output_changed_reruns_what_follows(toy_pipeline, monkeypatch):
    """A stage's code changed without a VERSION bump; `--force` it, and what follows must rerun."""
    p = toy_pipeline(TOY_CHAIN)
    first = final_points(run(p))
    same = run(p, force=["toy_shift"])  # same output: what follows stays cached
    assert same.ran == ["toy_shift"]
    monkeypatch.setenv("DTPIPE_TEST_DRIFT", "6.0")
    r = run(p, force=["toy_shift"])
    assert r.ran == ["toy_shift", "toy_sample", "toy_slow"]
    assert r.summary["stages"][3]["reason"] == "upstream output changed (toy_shift)"
    np.testing.assert_allclose(final_points(r), first + 6.0)


def test_a_scan_rewritten_in_place_with_its_mtime_set_back_is_noticed(toy_pipeline, tmp_path):
    p = toy_pipeline(TOY_CHAIN)
    run(p)
    scan = next(p.parent.glob("scans/*.txt"))
    st = scan.stat()
    data = scan.read_text()
    scan.write_text(data.replace("1", "2", 1))  # same size
    os.utime(scan, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert scan.stat().st_size == st.st_size and scan.stat().st_mtime_ns == st.st_mtime_ns
    assert reasons(p)["toy_source"].startswith("input changed")


# ---------------------------------------------------------------------------- temporaries


def test_cleanup_removes_only_what_dead_dtpipe_processes_left(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    out = p.parent / "out"
    out.mkdir()
    old = time.time() - 3600
    mine = out / ".notes.tmp"  # a user's own file, however old
    mine.write_text("keep me")
    live = temp_path(out / "run.mcap")  # a temporary of a live process (this one)
    live.write_text("live")
    dead_pid = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    dead = out / f".summary.json.dtpipe-{live.name.split('-')[1]}-{dead_pid.stdout.strip()}-0123abcd.tmp"
    dead.write_text("orphan")
    for f in (mine, live, dead):
        os.utime(f, (old, old))
    assert (
        owner_alive(live.name) is True and owner_alive(dead.name) is False and owner_alive(mine.name) is None
    )
    r = run(p)
    assert r.summary["status"] == "ok"
    assert mine.read_text() == "keep me" and live.read_text() == "live"
    assert not dead.exists()
