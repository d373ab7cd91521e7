"""`dtpipe eval run`: the scores move when the run gets worse, and bad input is a clear error."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dtpipe.evaluate import distance_to_mesh, evaluate, sample_surface
from dtpipe.synth.shapes import box

PIPELINE = """\
name: eval-test
inputs: [scans/*.pcd]
output: out
stages:
  - type: ingest
  - type: register
    method: none
  - type: downsample
    ratio: 0.8
  - type: denoise
    radius: 0.15
    min_neighbors: 4
  - type: segment
    min_object_points: 50
"""


def dtpipe(root: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "DTPIPE_CACHE": str(root / "cache")}
    return subprocess.run([sys.executable, "-m", "dtpipe", *args], capture_output=True, text=True, env=env,
                          cwd=root, timeout=300)  # fmt: skip


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """Two PCD stations (poses recorded) of an 8 x 6 m room with two cabinets."""
    root = tmp_path_factory.mktemp("evalsite")
    r = dtpipe(root, "synth", "scene", "scans", "--seed", "4", "--stations", "2", "--objects", "2", "--kinds",
               "cabinet", "--room", "8x6", "--resolution", "0.6")  # fmt: skip
    assert r.returncode == 0, r.stderr
    (root / "p.yaml").write_text(PIPELINE)
    return root, json.loads((root / "scans" / "truth.json").read_text())


def run_and_score(root: Path, out: str, *extra: str) -> dict:
    r = dtpipe(root, "run", "p.yaml", "--output", out, *extra)
    assert r.returncode == 0, r.stderr
    r = dtpipe(root, "eval", "run", out, "--truth", "scans/truth.json")
    assert r.returncode == 0, r.stderr
    return json.loads((root / out / "eval.json").read_text())


@pytest.mark.slow
def test_a_faithful_run_scores_near_zero_error_and_finds_everything(site):
    root, truth = site
    ev = run_and_score(root, "good")
    reg = ev["registration"]
    assert reg["anchor"] == "station_1" and reg["registered"] == 2
    assert reg["max_rotation_deg"] < 1e-4 and reg["max_translation_m"] < 1e-5  # the file poses are the truth
    den = ev["denoise"]
    assert den["outliers"]["before"] > 100 and den["outliers_removed"] > 0.9 and den["surface_kept"] > 0.95
    # downsample kept 80 %: the denoise input holds about that share of the scans' outliers
    total = sum(s["counts"]["outliers"] for s in truth["stations"])
    assert abs(den["outliers"]["before"] / total - 0.8) < 0.05
    assert ev["segmentation"]["found"] == ev["segmentation"]["placed"] == 2
    assert "meshes" not in ev and not ev.get("skipped")  # no export stage: nothing to score


@pytest.mark.slow
def test_a_wrong_pose_shows_as_that_stations_error(site):
    root, truth = site
    t = np.array(truth["stations"][1]["pose"])
    yaw = math.degrees(math.atan2(t[1, 0], t[0, 0]))
    pose = [float(t[0, 3]) + 0.05, float(t[1, 3]), float(t[2, 3]), yaw + 1.0]
    ev = run_and_score(root, "shifted", "--set", f"register.poses={{station_2: {pose}}}")
    rows = {r["station"]: r for r in ev["registration"]["stations"]}
    assert rows["station_1"]["rotation_deg"] < 1e-4
    assert rows["station_2"]["rotation_deg"] == pytest.approx(1.0, abs=1e-3)
    assert rows["station_2"]["translation_m"] == pytest.approx(0.05, abs=1e-4)


@pytest.mark.slow
def test_a_run_thinned_at_ingest_is_scored_against_the_points_it_kept(site):
    root, truth = site
    good = run_and_score(root, "good")  # cached after the first test
    thin = run_and_score(root, "thin", "--set", "ingest.voxel=0.05")
    read = sum(s["points"] for s in truth["stations"])
    summary = json.loads((root / "thin" / "summary.json").read_text())
    kept = next(s for s in summary["stages"] if s["type"] == "ingest")["counts"]["points"]
    assert kept < 0.8 * read  # thinned: the truth's labels had to be matched to the points kept
    assert thin["registration"]["max_translation_m"] < 1e-5
    assert thin["segmentation"]["found"] == thin["segmentation"]["placed"] == 2
    # isolated outliers have a voxel each: nearly all would survive thinning, and denoise removes them
    every = run_and_score(root, "thin_all", "--set", "ingest.voxel=0.05", "--set", "ingest.drop_strays=false")
    assert 0.9 * good["denoise"]["outliers"]["before"] < every["denoise"]["outliers"]["before"]
    assert every["denoise"]["outliers"]["before"] <= good["denoise"]["outliers"]["before"]
    assert every["denoise"]["outliers_removed"] > 0.9 and every["denoise"]["surface_kept"] > 0.98
    # ingest drops those with no return around them where the scan is dense; the surface stays
    assert thin["denoise"]["outliers"]["before"] < 0.85 * every["denoise"]["outliers"]["before"]
    assert thin["denoise"]["surface"]["before"] > 0.995 * every["denoise"]["surface"]["before"]
    assert thin["denoise"]["outliers_removed"] > 0.9 and thin["denoise"]["surface_kept"] > 0.98


@pytest.mark.slow
def test_a_weak_denoise_leaves_outliers_in(site):
    root, _ = site
    good = run_and_score(root, "good")["denoise"]  # cached after the first test
    weak = run_and_score(root, "weak", "--set", "denoise.min_neighbors=1", "--set", "denoise.radius=0.4")[
        "denoise"
    ]
    assert weak["outliers_removed"] < good["outliers_removed"] - 0.15
    assert weak["surface_kept"] > good["surface_kept"] and weak["surface_kept"] > 0.999


def test_eval_without_a_run_or_with_a_foreign_truth_is_a_clear_error(site, tmp_path):
    root, truth = site
    r = dtpipe(root, "eval", "run", str(tmp_path), "--truth", "scans/truth.json")
    assert r.returncode == 2 and "summary.json" in r.stderr and str(tmp_path) in r.stderr
    bad = tmp_path / "truth.json"
    bad.write_text(json.dumps({"format": 1, "stations": [], "objects": []}))
    r = dtpipe(root, "eval", "run", "good", "--truth", str(bad))
    assert r.returncode == 2 and "not a dtpipe truth file" in r.stderr


def test_surface_sampling_and_point_to_mesh_distance_on_a_box():
    v, f = box((1.0, 2.0, 3.0))
    pts = sample_surface(v, f, 3000, seed=1)
    assert pts.shape == (3000, 3) and np.allclose(sample_surface(v, f, 3000, seed=1), pts)
    assert distance_to_mesh(pts, v, f).max() < 1e-5
    # uniform by area: the two 2 x 3 faces hold 12 / 22 of the area
    on_x = np.isclose(np.abs(pts[:, 0]), 0.5, atol=1e-6).mean()
    assert on_x == pytest.approx(12 / 22, abs=0.03)
    np.testing.assert_allclose(distance_to_mesh(np.array([[0.5 + 0.01, 0, 0], [0, 0, 2.0]]), v, f), [0.01, 0.5],
                               atol=1e-6)  # fmt: skip


def test_evaluate_reports_no_registration_without_a_register_stage(site, tmp_path):
    root, _ = site
    (root / "noreg.yaml").write_text(
        "name: n\ninputs: [scans/*.pcd]\noutput: noreg\nstages:\n  - type: ingest\n"
    )
    r = dtpipe(root, "run", "noreg.yaml")
    assert r.returncode == 0, r.stderr
    ev = evaluate(root / "noreg", root / "scans" / "truth.json", root / "cache")
    assert "registration" not in ev and "register" in ev["skipped"][0]


MESHED = PIPELINE + """\
  - type: mesh
    depth: 7
    normal_radius: 0.2
  - type: export
    inputs: [mesh, denoise]
    formats: [glb]
"""


@pytest.mark.slow
def test_coverage_splits_seen_and_hidden_surface_and_compare_shows_two_runs(site):
    root, truth = site
    (root / "meshed.yaml").write_text(MESHED.replace("output: out", "output: meshed"))
    r = dtpipe(root, "run", "meshed.yaml")
    assert r.returncode == 0, r.stderr
    r = dtpipe(root, "run", "meshed.yaml", "--output", "sparse", "--set", "downsample.ratio=0.2")
    assert r.returncode == 0, r.stderr
    r = dtpipe(root, "eval", "run", "meshed", "--truth", "scans/truth.json", "--compare", "sparse")
    assert r.returncode == 0, r.stderr
    assert "hidden" in r.stdout and "sparse" in r.stdout
    ev = json.loads((root / "meshed" / "eval.json").read_text())
    cov = ev["coverage"]
    rows = {s["surface"]: s for s in cov["surfaces"]}
    assert set(rows) >= {o["id"] for o in truth["objects"]} | {"floor"}
    for o in truth["objects"]:  # two stations see most of a cabinet, and miss some of it
        row = rows[o["id"]]
        assert 0.3 < row["seen_share"] < 1.0
        assert row["seen"]["5cm"] > 0.6 and row["seen"]["5cm"] > row["hidden"]["5cm"]
        assert row["seen"]["2cm"] <= row["seen"]["5cm"]
    eq = cov["equipment"]
    assert eq["area_m2"] == pytest.approx(sum(rows[o["id"]]["area_m2"] for o in truth["objects"]))
    assert cov["accuracy"]["equipment"]["p95_m"] < 0.05 and cov["f_score"]["equipment"]["5cm"] > 0.5
    sparse = json.loads((root / "sparse" / "eval.json").read_text())
    assert ev["compared_with"]["coverage"] == json.loads(json.dumps(ev["compared_with"]["coverage"]))
    assert ev["compared_with"]["output"] == "sparse"
    assert sparse["coverage"]["equipment"]["all"]["2cm"] < eq["all"]["2cm"]  # fewer points, coarser meshes


@pytest.mark.slow
def test_eval_json_prints_what_eval_json_holds_and_nothing_else(site):
    root, _ = site
    run_and_score(root, "good")  # cached after the first test
    r = dtpipe(root, "eval", "run", "good", "--truth", "scans/truth.json", "--json")
    assert r.returncode == 0, r.stderr
    printed = json.loads(r.stdout)  # stdout is one JSON document
    assert printed == json.loads((root / "good" / "eval.json").read_text())
    assert {"registration", "denoise", "segmentation"} <= set(printed)  # (this pipeline makes no meshes)
