"""The equipment classifier (dtpipe.stages._classes): features that care for shape only, the shipped
model on views it never saw, its file format and its commands."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dtpipe.errors import BadInput
from dtpipe.stages import _classes as C


def _turned(points: np.ndarray, yaw: float, shift) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return points @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + shift


def _surface(kind: str, seed: int, n: int = 3000) -> np.ndarray:
    import trimesh

    from dtpipe.synth.shapes import ALL_KINDS

    part = ALL_KINDS[kind](np.random.default_rng(seed))
    return np.asarray(trimesh.Trimesh(part.vertices, part.faces).sample(n, seed=seed))


def test_features_do_not_care_where_the_object_stands_or_how_it_is_turned():
    pts = _surface("machine_tool", 1)
    f = C.features(pts)
    assert f.shape == (C.N_FEATURES,) and np.isfinite(f).all()
    for yaw, shift in ((0.7, (30.0, -12.0, 0.0)), (np.pi, (0.0, 0.0, 0.0)), (-2.0, (5.0, 5.0, 0.0))):
        np.testing.assert_allclose(C.features(_turned(pts, yaw, shift)), f, atol=1e-6)


@pytest.mark.parametrize(
    "points",
    [np.zeros((4, 3)), np.c_[np.linspace(0, 1, 50), np.zeros((50, 2))],  # one spot, a line
     np.c_[np.random.default_rng(0).uniform(0, 1, (500, 2)), np.zeros(500)]],  # a flat patch
    ids=["spot", "line", "plane"],
)  # fmt: skip
def test_degenerate_clouds_give_finite_features_and_a_class(points):
    f = C.features(points)
    assert f.shape == (C.N_FEATURES,) and np.isfinite(f).all()
    label, score, probs = C.Classifier.load(C.SHIPPED).predict(points)
    assert label in (*probs, C.UNKNOWN) and 0 < score <= 1 and abs(sum(probs.values()) - 1) < 1e-9


@pytest.mark.slow
def test_the_shipped_model_names_views_it_was_not_trained_on(tmp_path):
    """Scans of freshly drawn equipment of every kind (seed 99: none of these objects was in the
    training views), as `dtpipe synth objects` makes them: at least 90 % named right, none of
    any kind below 2 of 3."""
    from dtpipe.synth.objects import make_pairs, write_index
    from dtpipe.synth.shapes import ALL_KINDS

    rng = np.random.default_rng(99)
    sources = [(f"{k}_{i}", f(rng)) for k, f in ALL_KINDS.items() for i in range(3)]
    write_index(
        tmp_path,
        make_pairs(tmp_path, sources, views=2, seed=99, n_points=1024),
        {"seed": 99, "n_points": 1024},
    )
    feats, labels, _ = C.training_set([tmp_path], per_object=3, seed=5)
    model = C.Classifier.load(C.SHIPPED)
    said = np.array(model.classes)[model.probabilities(feats).argmax(1)]
    right = said == np.array(labels)
    assert right.mean() >= 0.9, list(zip(labels, said, strict=True))
    for k in ALL_KINDS:
        assert right[np.array(labels) == k].mean() >= 2 / 3, k


@pytest.mark.slow
def test_training_learns_and_the_file_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    feats = np.r_[rng.normal(0, 1, (60, C.N_FEATURES)), rng.normal(3, 1, (60, C.N_FEATURES))]
    labels = ["a"] * 60 + ["b"] * 60
    model = C.train(feats, labels, members=2, epochs=60, min_score=0.6, trained={"by": "test"})
    assert (np.array(model.classes)[model.probabilities(feats).argmax(1)] == np.array(labels)).mean() > 0.95
    back = C.Classifier.load(model.save(tmp_path / "m.json"))
    assert back.classes == ("a", "b") and back.min_score == 0.6 and back.trained == {"by": "test"}
    np.testing.assert_allclose(back.probabilities(feats), model.probabilities(feats), atol=1e-5)


@pytest.mark.parametrize(
    "text", ["not json", '{"format": 1, "features": 3}', '{"format": 1, "features": 56}']
)
def test_a_file_that_is_no_model_is_refused_by_name(tmp_path, text):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(BadInput, match=r"bad\.json: not a dtpipe classifier"):
        C.Classifier.load(path)


def _dtpipe(*args, cwd):
    return subprocess.run([sys.executable, "-m", "dtpipe", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)  # fmt: skip


@pytest.mark.slow
def test_train_classifier_and_eval_classes_commands(tmp_path):
    """`dtpipe synth objects --kinds`, `dtpipe train-classifier`, and `dtpipe eval classes --json`
    with an alias and a class the model does not know (right when left unknown)."""
    for folder, kinds, seed in (("a", "tank,table", "1"), ("b", "tank,table,bin", "2")):
        r = _dtpipe("synth", "objects", folder, "--objects", "6", "--views", "2", "--points", "512",
                    "--kinds", kinds, "--seed", seed, cwd=tmp_path)  # fmt: skip
        assert r.returncode == 0, r.stderr
    r = _dtpipe("train-classifier", "a", "--out", "m.json", "--members", "2", "--epochs", "100", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert C.Classifier.load(tmp_path / "m.json").classes == ("table", "tank")
    r = _dtpipe(
        "eval", "classes", "b", "--classifier", "m.json", "--alias", "tank=tank", "--json", cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    rows = {row["class"]: row for row in doc["rows"]}
    assert rows["bin"]["expected"] == "unknown" and rows["tank"]["expected"] == "tank"
    assert doc["samples"] == sum(row["samples"] for row in doc["rows"]) == 3 * 2 * 6
    assert rows["tank"]["right"] >= rows["tank"]["samples"] * 0.75
    bad = _dtpipe("eval", "classes", "b", "--alias", "tank", cwd=tmp_path)
    assert bad.returncode == 2 and "--alias" in bad.stderr
    one = _dtpipe("synth", "objects", "c", "--objects", "2", "--views", "1", "--kinds", "tank", cwd=tmp_path)
    assert one.returncode == 0, one.stderr
    r = _dtpipe("train-classifier", "c", "--out", "x.json", cwd=tmp_path)
    assert r.returncode == 2 and "two classes" in r.stderr and not (tmp_path / "x.json").exists()
