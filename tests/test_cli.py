"""The CLI surface: help, version, stages listing, the generated reference, cache commands."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TOY_CHAIN

from dtpipe import reference

REPO = Path(__file__).resolve().parents[1]


def dtpipe(*args: str, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "160", **kw.pop("env", {})}
    return subprocess.run(
        [sys.executable, "-m", "dtpipe", *args], capture_output=True, text=True, timeout=120, env=env, **kw
    )


def test_pipeline_reference_is_generated_from_the_stage_configs_and_current():
    text = (REPO / "docs" / "pipeline-reference.md").read_text()
    assert text == reference.markdown(), "run `make docs` to regenerate docs/pipeline-reference.md"
    assert "| `radius` | float | `0.05` | > 0 | radius: search radius in metres. |" in text


def test_help_lists_the_commands():
    r = dtpipe("--help")
    assert r.returncode == 0
    for cmd in ("run", "validate", "stages", "cache", "inspect"):
        assert cmd in r.stdout


def test_shell_completion_completes_commands():
    # what the script `dtpipe --install-completion` installs asks (the shell itself is detected
    # there, so a test without an interactive shell asks the same way)
    env = {
        "_DTPIPE_COMPLETE": "complete_bash",
        "COMP_WORDS": "dtpipe cac",
        "COMP_CWORD": "1",
        "SHELL": "/bin/sh",
    }
    assert dtpipe(env=env).stdout.split() == ["cache"]
    env["COMP_WORDS"], env["COMP_CWORD"] = "dtpipe cache v", "2"
    assert dtpipe(env=env).stdout.split() == ["verify"]


@pytest.mark.slow
def test_version_checks_the_native_parts():
    r = dtpipe("--version")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("dtpipe ")
    for lib in ("open3d", "torch", "usd-core (pxr)"):
        assert f"{lib}" in r.stdout and "ok" in r.stdout


def test_stages_lists_every_parameter_with_type_default_and_help():
    r = dtpipe("stages")
    assert r.returncode == 0
    for name in ("ingest", "register", "downsample", "denoise", "mesh", "decimate", "export"):
        assert name in r.stdout
    one = dtpipe("stages", "denoise")
    assert "min_neighbors" in one.stdout and "int (>= 1)" in one.stdout and "statistical" in one.stdout
    bad = dtpipe("stages", "denoize")
    assert bad.returncode == 2 and "did you mean 'denoise'?" in bad.stderr


def test_stages_keeps_the_text_in_square_brackets():
    wide = {"COLUMNS": "300"}
    assert "16 numbers (row-major 4x4) or [x, y, z, yaw_deg]" in dtpipe("stages", "register", env=wide).stdout
    assert "[glb, usdc]" in dtpipe("stages", "export", env=wide).stdout  # the default, not rich markup


def test_run_dry_run_and_cache_commands(toy_pipeline, tmp_path):
    p = toy_pipeline(TOY_CHAIN)
    dry = dtpipe("run", str(p), "--dry-run")
    assert dry.returncode == 0 and dry.stdout.count("will run because not in cache") == 5
    assert not (p.parent / "out").exists()
    ok = dtpipe("run", str(p))
    assert ok.returncode == 0, ok.stderr
    assert "Outputs in" in ok.stdout and "run.mcap, summary.json, config.resolved.yaml" in ok.stdout
    from dtpipe.record import read_info

    meta = read_info(p.parent / "out" / "run.mcap").metadata["dtpipe"]
    assert str(tmp_path) not in meta["config"] and "output:" not in meta["config"]  # no absolute path
    dry = dtpipe("run", str(p), "--dry-run", "--set", "toy_shift.offset=4")
    assert "will run because param offset changed (1.0 -> 4.0)" in dry.stdout
    assert dry.stdout.count("cached") == 2 and dry.stdout.count("upstream changed") == 2
    ls = dtpipe("cache", "ls")
    assert ls.returncode == 0 and "5 entries" in ls.stdout and "toy_merge" in ls.stdout
    ver = dtpipe("cache", "verify")
    assert ver.returncode == 0 and "5 entries checked, 0 corrupt" in ver.stdout
    gc = dtpipe("cache", "gc")
    assert gc.returncode == 2 and "--keep-last" in gc.stderr
    gc = dtpipe("cache", "gc", "--keep-last", "0")
    assert gc.returncode == 0 and "removed 5 entries" in gc.stdout


def test_a_failing_stage_exits_1_and_says_how_to_resume(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    r = dtpipe("run", str(p), "--set", "toy_shift.fail=true")
    assert r.returncode == 1
    assert "stage 'toy_shift' (toy_shift) failed on toy_merge" in r.stderr
    assert f"run `dtpipe run {p} --set toy_shift.fail=true` again to resume at 'toy_shift'" in r.stderr
    assert "Traceback" not in r.stderr
    cache = p.parent / "own-cache"  # the resume command keeps the cache and the switches given
    r = dtpipe("run", str(p), "--set", "toy_shift.fail=true", "--cache", str(cache), "--no-report")
    assert f"run `dtpipe run {p} --set toy_shift.fail=true --cache {cache} --no-report` again" in r.stderr
    failed = next(s for s in json.loads((p.parent / "out" / "summary.json").read_text())["stages"]
                  if s["status"] == "failed")  # fmt: skip
    assert failed["tag"] == "toy_shift" and failed["peak_rss_bytes"] > 0  # how far it got, in memory


def test_input_flag_replaces_the_file_inputs(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN)
    r = dtpipe("run", str(p), "--input", "scans/a.txt", "--until", "toy_source", cwd=p.parent)
    assert r.returncode == 0, r.stderr
    bad = dtpipe("run", str(p), "--input", "nothing/*.pcd", cwd=p.parent)
    assert bad.returncode == 2 and "--input: inputs[0]: 'nothing/*.pcd' matches no file" in bad.stderr


@pytest.mark.slow
def test_json_for_scripts_follows_docs_cli_json(toy_pipeline, tmp_path):
    stages = json.loads(dtpipe("stages", "--json").stdout)["stages"]
    denoise = next(st for st in stages if st["type"] == "denoise")
    assert set(denoise) == {"type", "version", "doc", "details", "takes", "gives", "parameters"}
    radius = next(q for q in denoise["parameters"] if q["name"] == "radius")
    assert radius == {**radius, "type": "float", "default": 0.05, "bounds": "> 0", "required": False}
    assert denoise["takes"] == [{"name": "cloud", "type": "PointCloud", "optional": False}]
    assert [st["type"] for st in json.loads(dtpipe("stages", "mesh", "--json").stdout)["stages"]] == ["mesh"]
    p = toy_pipeline(TOY_CHAIN)
    assert dtpipe("run", str(p)).returncode == 0
    ls = json.loads(dtpipe("cache", "ls", "--json").stdout)
    assert len(ls["entries"]) == 5 and ls["bytes"] == sum(e["bytes"] for e in ls["entries"])
    assert {e["tag"] for e in ls["entries"]} == {
        "toy_source",
        "toy_merge",
        "toy_shift",
        "toy_sample",
        "toy_slow",
    }
    assert all(len(e["key"]) == 64 and len(e["content"]) == 32 for e in ls["entries"])
    info = json.loads(dtpipe("inspect", str(p.parent / "out" / "run.mcap"), "--json").stdout)
    assert info["summary"]["status"] == "ok" and info["summary"]["ran"] == ls_tags(info)
    first = info["stages"][0]
    assert first["tag"] == "toy_source" and first["status"] == "run" and isinstance(first["counts"], dict)
    assert isinstance(first["compute_seconds"], float) and isinstance(info["run"]["keys"], dict)
    assert all({"topic", "schema", "messages"} == set(t) for t in info["topics"])


def ls_tags(info: dict) -> list[str]:
    return [st["tag"] for st in info["stages"] if st["status"] == "run"]
