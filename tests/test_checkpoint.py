"""nfvo.checkpoint: one save/load for NFlowNet, PoseNet and the confidence scorer (round trip, bad files)."""

from __future__ import annotations

import os

import pytest

from nfvo import checkpoint
from nfvo.errors import ModelError

torch = pytest.importorskip("torch")


def _nflownet():
    from nfvo.flow.nflownet import NFlowNet, NFlowNetConfig, load_nflownet, save_checkpoint

    torch.manual_seed(0)
    model = NFlowNet(NFlowNetConfig(base=8)).eval()
    return model, lambda p: save_checkpoint(p, model, {"steps": 3}), lambda p: load_nflownet(p)[0], "NFlowNet"


def _posenet():
    from nfvo.pose.posenet import NFPoseNet, load_posenet, save_posenet

    torch.manual_seed(0)
    model = NFPoseNet(width=8).eval()
    meta = {"arch_kwargs": {"width": 8}}
    return model, lambda p: save_posenet(model, p, meta), lambda p: load_posenet(p).model, "PoseNet"


def _confidence():
    from nfvo.flow.confidence import load_confidence, save_confidence
    from nfvo.flow.confidence.calibration import Calibration
    from nfvo.flow.confidence.net import make_net

    torch.manual_seed(0)
    net = make_net(8).eval()
    cal = Calibration([0.0, 1.0], [0.5, 2.0])
    return net, lambda p: save_confidence(p, net, cal, {"steps": 3}), lambda p: load_confidence(p).net, "confidence"


MODELS = {"nflownet": _nflownet, "posenet": _posenet, "confidence": _confidence}


@pytest.mark.parametrize("name", MODELS)
def test_round_trip_keeps_every_tensor(name, tmp_path):
    model, save, load, _ = MODELS[name]()
    path = tmp_path / "m.pt"
    save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]  # the temporary file was renamed, none left
    loaded = load(path)
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert k == k2
        # PoseNet and the scorer store float16: the stored values are exactly the rounded ones
        ref = a.half().float() if name != "nflownet" and a.is_floating_point() else a
        assert torch.equal(ref, b), k
    assert torch.load(path, weights_only=True)["format"] == f"nfvo-{name}"


@pytest.mark.parametrize("name", MODELS)
def test_missing_junk_and_wrong_kind_are_one_line_model_errors(name, tmp_path):
    _, _, load, what = MODELS[name]()
    with pytest.raises(ModelError, match=f"missing.pt: no {what} checkpoint there; ") as e:
        load(tmp_path / "missing.pt")
    assert "\n" not in str(e.value)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match=f"junk.pt: not a readable {what} checkpoint"):
        load(tmp_path / "junk.pt")
    other = next(m for m in MODELS if m != name)
    MODELS[other]()[1](tmp_path / "other.pt")
    with pytest.raises(ModelError, match=f"format 'nfvo-{other}'\\), not a {what} checkpoint"):
        load(tmp_path / "other.pt")


def test_newer_version_and_mismatched_weights(tmp_path):
    checkpoint.save(tmp_path / "v9.pt", "nfvo-nflownet", {"config": {}, "state_dict": {}}, version=9)
    with pytest.raises(ModelError, match="version 9 is newer than this nfvo reads"):
        checkpoint.load(tmp_path / "v9.pt", "nfvo-nflownet", what="NFlowNet", hint="x")
    from nfvo.flow.nflownet import load_nflownet

    checkpoint.save(tmp_path / "bad.pt", "nfvo-nflownet", {"config": {"base": 8}, "state_dict": {"w": torch.ones(1)}})
    with pytest.raises(ModelError, match="bad.pt: checkpoint does not match the NFlowNet architecture"):
        load_nflownet(tmp_path / "bad.pt")


class _Payload:
    """Anything pickled as an object: weights_only loading must refuse it rather than run its code."""


def test_pickled_objects_are_refused(tmp_path):
    torch.save({"format": "nfvo-nflownet", "version": 1, "obj": _Payload()}, tmp_path / "obj.pt")
    with pytest.raises(ModelError, match="obj.pt: not a readable NFlowNet checkpoint"):
        checkpoint.load(tmp_path / "obj.pt", "nfvo-nflownet", what="NFlowNet", hint="x")


def test_a_failed_save_leaves_the_old_file(tmp_path):
    path = tmp_path / "m.pt"
    checkpoint.save(path, "nfvo-test", {"x": torch.zeros(2)})
    before = path.read_bytes()
    with pytest.raises(Exception):  # noqa: B017 - whatever torch raises for an unpicklable value
        checkpoint.save(path, "nfvo-test", {"x": lambda: 0})
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["m.pt"]


@pytest.mark.parametrize("name", ["nflownet.pt", "posenet.pt", "confidence.pt"])
def test_shipped_checkpoints_load_without_pickled_code(name):
    path = checkpoint.shipped(name)
    if not path.is_file():
        pytest.skip(f"no shipped {name}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    assert {"format", "kind"} & set(state)
