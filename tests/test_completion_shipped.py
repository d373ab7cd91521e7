"""The model shipped inside the package: it loads without pickle, is the `small` preset, and
completes procedural objects it never saw better than their partial scans do."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dtpipe.completion import checkpoint
from dtpipe.completion.data import PairSet
from dtpipe.completion.evaluate import score
from dtpipe.completion.model import PRESETS
from dtpipe.completion.shipped import SHIPPED


def test_the_shipped_model_is_the_small_preset_with_a_matching_hash():
    doc = json.loads(SHIPPED.with_suffix(".json").read_text())
    model, info = checkpoint.load(SHIPPED)
    assert model.config == PRESETS["small"]
    assert info["weights_sha256"] == doc["weights_sha256"] == checkpoint.weights_sha256(SHIPPED)
    assert doc["init"], "the shipped model is fine-tuned from a pretrained one"


@pytest.fixture(scope="module")
def unseen(tmp_path_factory):
    """28 pairs of 7 procedural objects (one per class, 4 views), drawn with a seed no training used."""
    from dtpipe.synth.objects import make_pairs, write_index
    from dtpipe.synth.shapes import KINDS

    root = tmp_path_factory.mktemp("unseen")
    rng = np.random.default_rng(2026)
    sources = [(f"{k}_000", KINDS[k](rng)) for k in KINDS]
    entries = make_pairs(root, sources, 4, 2026)
    write_index(root, entries, {"seed": 2026, "n_points": 2048})
    return PairSet.load(root)


@pytest.mark.slow
def test_the_shipped_model_completes_unseen_objects_better_than_their_scans(unseen):
    model, _ = checkpoint.load(SHIPPED)
    table = score(model, unseen)
    got, net, identity, mirror = (table["mean"][k] for k in ("model", "network", "identity", "mirror"))
    # measured: CD-l2 321 against the identity's 544 and the mirror's 409 (x 1e4), UCD-l2 43;
    # an untrained network's blob scores UCD-l2 above 300 (docs/completion.md)
    assert net["cd_l2"] < 0.7 * identity["cd_l2"] and net["ucd_l2"] < 80
    # as the complete stage adds it (the scan, plus what its scanner could not see); measured:
    # CD-l2 294, CD-l1 531 against the identity's 544 and 773, UCD-l2 10
    assert got["cd_l2"] < 0.6 * identity["cd_l2"] and got["cd_l1"] < 0.75 * identity["cd_l1"]
    assert got["cd_l2"] < mirror["cd_l2"] and got["ucd_l2"] < net["ucd_l2"]


HELD_OUT = ["kuka_kr6r900sixx", "ur10e", "ifra_conveyor", "aws_desk_c", "gz_cabinet"]  # docs/model-card.md


@pytest.mark.slow
def test_the_shipped_model_completes_held_out_cad_meshes_as_the_stage_adds_it(shared_data, tmp_path):
    """The CAD meshes no training step saw, three views each with a seed no training used: the
    completion as the complete stage adds it beats the identity in CD-l2 and CD-l1, in every class."""
    from dtpipe.synth.library import load_meshes
    from dtpipe.synth.objects import make_pairs, write_index

    sources = [(m.name, m.part) for m in load_meshes(shared_data / "meshes", HELD_OUT)]
    write_index(tmp_path, make_pairs(tmp_path, sources, 3, 2027), {"seed": 2027, "n_points": 2048})
    model, _ = checkpoint.load(SHIPPED)
    table = score(model, PairSet.load(tmp_path))
    got, identity = table["mean"]["model"], table["mean"]["identity"]
    # measured: CD-l2 0.45x and CD-l1 0.67x the identity's (24 views a mesh, the model card: 0.36x, 0.66x)
    assert got["cd_l2"] < 0.5 * identity["cd_l2"] and got["cd_l1"] < 0.85 * identity["cd_l1"]
    assert all(r["model"]["cd_l1"] < r["identity"]["cd_l1"] for r in table["rows"])
