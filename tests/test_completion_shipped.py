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
