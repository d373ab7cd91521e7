"""Training, checkpoints, fine-tuning and the completion scores, on tiny data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dtpipe.cli import app
from dtpipe.completion import checkpoint
from dtpipe.completion.data import Augment, PairSet, box_frame, normalise
from dtpipe.completion.evaluate import WHO, added, metrics, score
from dtpipe.completion.losses import LossConfig
from dtpipe.completion.model import PRESETS, FMPNet, FMPNetConfig
from dtpipe.completion.train import FINETUNE, TrainConfig, param_groups, schedules, train
from dtpipe.errors import BadInput

TINY = FMPNetConfig(n_points=256, groups=16, group_size=16, width=32, embed=(16, 32, 64), heads=2, fpn=32,
                    decoder_depth=1, decoder_heads=2, mlp_ratio=2.0, global_dim=64, input_queries=8,
                    predicted_queries=8, points_per_query=16)  # fmt: skip
LOSS = LossConfig(visible=5, completion=9, latent_patches=2)


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    """12 pairs of 3 procedural objects, 256 points each."""
    from dtpipe.synth.objects import make_pairs, write_index
    from dtpipe.synth.shapes import KINDS

    root = tmp_path_factory.mktemp("pairs")
    rng = np.random.default_rng(0)
    sources = [(f"{k}_0", KINDS[k](rng)) for k in ("cabinet", "tank", "table")]
    entries = make_pairs(root, sources, 4, 0, n_points=256, neighbours=0)
    write_index(root, entries, {"seed": 0, "n_points": 256})
    return root


@pytest.fixture
def tiny(monkeypatch):
    monkeypatch.setitem(PRESETS, "tiny", TINY)
    return TrainConfig(preset="tiny", steps=2, batch=4, log_every=1, checkpoint_every=1, loss=LOSS)


def test_pairs_load_split_by_object_and_keep_their_index_positions(pairs):
    data = PairSet.load(pairs)
    assert data.partial.shape == data.complete.shape == (12, 256, 3) and len(data) == 12
    train_set, test_set = data.split({"tank_0"})
    assert set(test_set.objects) == {"tank_0"} and "tank_0" not in train_set.objects
    assert test_set.positions == (4, 5, 6, 7)
    assert data.sensors.shape == (12, 3) and np.allclose(test_set.sensors, data.sensors[4:8])
    with pytest.raises(BadInput, match="no index.json"):
        PairSet.load(pairs / "cabinet_0")


def test_pairs_without_sensors_load_and_broken_sensors_are_refused(pairs, tmp_path):
    import shutil

    root = tmp_path / "p"
    shutil.copytree(pairs, root)
    doc = json.loads((root / "index.json").read_text())
    for p in doc["pairs"]:
        del p["sensor"]
    (root / "index.json").write_text(json.dumps(doc))
    assert PairSet.load(root).sensors is None
    doc["pairs"][0]["sensor"] = [1.0, "x"]
    for p in doc["pairs"][1:]:
        p["sensor"] = [0.0, 0.0, 1.0]
    (root / "index.json").write_text(json.dumps(doc))
    with pytest.raises(BadInput, match="sensor positions"):
        PairSet.load(root)


def test_only_what_the_scanner_could_not_see_is_added():
    """A wall of points at x = 1 seen from the origin: a guess in front of it was seen empty, one
    on it adds nothing, one behind it and one outside the scanner's view of the wall are added."""
    y, z = np.meshgrid(np.linspace(-0.5, 0.5, 40), np.linspace(-0.5, 0.5, 40))
    wall = np.stack([np.ones(y.size), y.ravel(), z.ravel()], 1)
    guess = np.array([[0.6, 0.0, 0.0], [1.0, 0.01, 0.01], [1.3, 0.1, 0.0], [1.4, 0.0, 0.2]])
    assert added(guess, wall, np.zeros(3)).tolist() == [False, False, True, True]
    # from the other side, the wall hides the first guess and the others stand in front of it
    assert added(guess, wall, np.array([2.5, 0.0, 0.0])).tolist() == [True, False, False, False]


def test_augmentation_moves_partial_and_complete_together_and_renormalises():
    x = torch.rand(3, 100, 3)
    x = normalise(x, *box_frame(x))
    aug = Augment(noise=0.0, resample=False)
    a, b = aug(x, torch.Generator().manual_seed(0), x.clone())
    torch.testing.assert_close(a, b)  # same cloud in, same cloud out
    centre, scale = box_frame(a)
    torch.testing.assert_close(scale, torch.ones(3))
    torch.testing.assert_close(centre, torch.zeros(3, 3), atol=1e-6, rtol=0)
    assert not torch.allclose(a, x)


def test_schedules_follow_the_paper():
    c = TrainConfig()
    assert schedules(c, 0) == (1.0, 0.9)
    lr, bn = schedules(c, 20)
    assert lr == pytest.approx(0.9) and bn == pytest.approx(0.9 * 0.5 ** (20 / 21))
    assert schedules(c, 10_000) == (0.02, 0.01)


@pytest.mark.slow
def test_two_training_steps_write_a_model_that_loads_and_resumes(pairs, tiny, tmp_path):
    data = PairSet.load(pairs)
    desc = train(data, tmp_path, tiny)
    assert desc["steps"] == 2 and len(json.loads((tmp_path / "curves.json").read_text())) == 2
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    model, doc = checkpoint.load(tmp_path / "model")
    assert doc["weights_sha256"] == checkpoint.weights_sha256(tmp_path / "model.json")
    assert model.config == TINY and not model.training
    # resuming to 3 steps takes one more step from the saved state, not three from scratch
    train(data, tmp_path, tiny.replace(steps=3))
    history = json.loads((tmp_path / "curves.json").read_text())
    assert [h["step"] for h in history] == [1, 2, 3]
    again, _ = checkpoint.load(tmp_path / "model")
    assert any(
        not torch.equal(a, b)
        for a, b in zip(model.state_dict().values(), again.state_dict().values(), strict=True)
    )
    with pytest.raises(BadInput, match="another configuration"):
        train(data, tmp_path, tiny.replace(lr=1e-3))


def test_a_checkpoint_round_trips_exactly_and_refuses_damaged_weights(tmp_path):
    model = FMPNet(TINY)
    checkpoint.save(tmp_path / "m", model, {"note": "x"})
    loaded, doc = checkpoint.load(tmp_path / "m.safetensors")
    assert doc["note"] == "x"
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    blob = bytearray((tmp_path / "m.safetensors").read_bytes())
    blob[-1] ^= 1
    (tmp_path / "m.safetensors").write_bytes(bytes(blob))
    with pytest.raises(BadInput, match="do not match the SHA-256"):
        checkpoint.load(tmp_path / "m")
    assert b"pickle" not in (tmp_path / "m.json").read_bytes()


@pytest.mark.slow
def test_finetuning_freezes_encoder_levels_and_sets_their_rates(pairs, tiny, tmp_path):
    model = FMPNet(TINY)
    checkpoint.save(tmp_path / "pre" / "model", model)
    config = tiny.replace(
        init=str(tmp_path / "pre" / "model"), freeze=FINETUNE["freeze"], level_lr=FINETUNE["level_lr"]
    )
    groups = param_groups(FMPNet(TINY), config)
    assert sorted(g["lr"] for g in groups) == [1e-5, 1e-4]
    before = {k: v.clone() for k, v in model.state_dict().items()}
    train(PairSet.load(pairs), tmp_path / "ft", config)
    after, doc = checkpoint.load(tmp_path / "ft" / "model")
    sd = after.state_dict()
    assert torch.equal(sd["geo.0.net.0.weight"], before["geo.0.net.0.weight"])  # level 1: frozen
    assert torch.equal(sd["embed.first.0.weight"], before["embed.first.0.weight"])
    assert not torch.equal(sd["geo.5.net.0.weight"], before["geo.5.net.0.weight"])  # level 6 learns
    assert not torch.equal(sd["head.0.weight"], before["head.0.weight"])  # the decoder learns
    assert doc["init"] == checkpoint.weights_sha256(tmp_path / "pre" / "model")


def test_metrics_on_hand_made_clouds():
    pred = torch.tensor([[[0.0, 0, 0], [1, 0, 0]]])
    gt = torch.tensor([[[0.0, 0, 0]]])
    m = metrics(pred, gt)
    assert m["ucd_l2"].item() == pytest.approx(0.5e4)  # (0 + 1) / 2, prediction -> ground truth
    assert m["cd_l2"].item() == pytest.approx(0.5e4)  # + 0 from the ground truth side
    assert m["cd_l1"].item() == pytest.approx((0.5 + 0) / 2 * 1e4)


@pytest.mark.slow
def test_score_puts_the_identity_next_to_the_model_and_saves_predictions(pairs, tmp_path):
    data = PairSet.load(pairs)
    result = score(FMPNet(TINY), data, batch=5, save=tmp_path)
    assert [r["class"] for r in result["rows"]] == ["cabinet", "table", "tank"]
    assert all(r["n"] == 4 and set(r) == {"class", "n", *WHO} for r in result["rows"])
    ident, mirror = result["mean"]["identity"], result["mean"]["mirror"]
    assert ident["cd_l2"] > ident["ucd_l2"] > 0  # the partial lies on the shape but misses its back
    assert mirror["cd_l2"] < ident["cd_l2"]  # boxes and tanks are symmetric: the half-turn fills some
    # the model reading keeps the scan: an untrained network's blob lies off the shape, the scan on it
    assert result["mean"]["model"]["ucd_l2"] < result["mean"]["network"]["ucd_l2"]
    assert result["sensors"] and "could not have seen" in result["convention"]
    assert "longest bounding-box side is 1" in result["convention"]
    saved = sorted(tmp_path.glob("*.npy"), key=lambda p: int(p.stem))
    assert [p.stem for p in saved] == [str(i) for i in range(12)]
    assert np.load(saved[0]).shape == (TINY.output_points, 3)


@pytest.mark.slow
def test_cli_trains_finetunes_and_scores(pairs, tmp_path, monkeypatch):
    monkeypatch.setitem(PRESETS, "small", TINY)  # the CLI's preset, shrunk
    import dtpipe.completion.train as tr

    monkeypatch.setattr(tr, "TrainConfig", lambda **kw: TrainConfig(**kw).replace(loss=LOSS, log_every=1))
    runner = CliRunner()
    r = runner.invoke(app, ["train", str(pairs), "--out", str(tmp_path / "pre"), "--steps", "2", "--batch", "4",
                            "--exclude", "tank_0"])  # fmt: skip
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["finetune", str(pairs), "--from", str(tmp_path / "pre"), "--out", str(tmp_path / "ft"),
                            "--steps", "1", "--batch", "4", "--freeze", "1-2"])  # fmt: skip
    assert r.exit_code == 0, r.output
    out = tmp_path / "table.json"
    r = runner.invoke(app, ["eval", "completion", str(pairs), "--model", str(tmp_path / "ft"), "--json", str(out),
                            "--only", "tank_0"])  # fmt: skip
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert [row["class"] for row in doc["rows"]] == ["tank"] and doc["pairs"] == 4
    assert set(doc["mean"]) == set(WHO) and "identity baseline" in r.output and "network" in r.output
    bad = runner.invoke(app, ["finetune", str(pairs), "--from", str(tmp_path / "pre"), "--freeze", "9"])
    assert bad.exit_code == 2 and "--freeze" in bad.output


@pytest.mark.slow
def test_ablations_switch_off_what_they_name(pairs, tiny, tmp_path):
    ablated = tiny.replace(without=("pyramid", "normal-term"), steps=1)
    net = ablated.network()
    assert not net.pyramid and net.geometric_attention and net.cross_attention
    assert ablated.losses().normal == 0 and tiny.losses().normal == LOSS.normal
    desc = train(PairSet.load(pairs), tmp_path, ablated)
    model, _ = checkpoint.load(tmp_path / "model")
    assert model.config == TINY.replace(pyramid=False) and "normal" not in desc["final_loss"]
    with pytest.raises(ValueError, match="ablations"):
        tiny.replace(without=("dropout",))
    bad = CliRunner().invoke(app, ["train", str(pairs), "--without", "dropout"])
    assert bad.exit_code == 2 and "without" in bad.output
