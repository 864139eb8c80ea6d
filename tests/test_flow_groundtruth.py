"""Normal-flow ground truth of TartanAir-layout sequences: against the renderer's exact flow, and on real P000."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import shared_path
from nfvo.errors import SequenceError
from nfvo.flow.groundtruth import TartanAirSequence, pair_ground_truth, photometric_check
from nfvo.synth.layouts import synthesize
from nfvo.synth.render import pair_flow, render
from nfvo.synth.scenes import make_scene
from nfvo.synth.textures import make_bank


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("gt") / "seq"
    return synthesize(root, "tartanair", profile="drone", frames=6, size=(128, 96), seed=4)


def test_sequence_ground_truth_equals_the_renderers_exact_flow(synthetic):
    """Read back from disk (PNG, npy depth, NED poses), the flow equals the flow of the in-memory render."""
    from nfvo.synth.camera_paths import make_path

    seq = TartanAirSequence(synthetic.path)
    assert seq.camera == synthetic.camera and len(seq) == 6
    path = make_path("drone", 6, 4)
    bank = make_bank(4, data_dir=None)
    scene = make_scene("clutter", path.poses[:, :3, 3], np.random.default_rng([4, 0x5CE]), len(bank), path.focus)
    i = 2
    v0, v1 = render(scene, bank, seq.camera, path.poses[i]), render(scene, bank, seq.camera, path.poses[i + 1])
    exact, exact_valid = pair_flow(v0, v1, np.linalg.inv(path.poses[i]) @ path.poses[i + 1], seq.camera)
    gt = seq.pair(i)
    np.testing.assert_allclose(gt.T_rel, np.linalg.inv(path.poses[i]) @ path.poses[i + 1], atol=1e-9)
    both = gt.valid & exact_valid
    assert both.sum() > 0.8 * exact_valid.sum()
    np.testing.assert_allclose(gt.flow[both], exact[both], atol=1e-3)
    # the protocol's 5 % depth test disagrees with the exact same-face test only at occlusion borders
    assert (gt.valid ^ exact_valid).mean() < 0.05
    # normal flow is the projection of the flow on the unit gradient of frame i
    g = gt.grad / np.maximum(np.linalg.norm(gt.grad, axis=-1, keepdims=True), 1e-12)
    m = gt.grad_mask
    np.testing.assert_allclose((gt.normal_flow * g).sum(-1)[m], (gt.flow * g).sum(-1)[m], atol=1e-4)
    np.testing.assert_array_equal(gt.normal_flow[~gt.valid], 0.0)
    assert gt.eval_mask.sum() == pytest.approx(0.3 * gt.valid.sum(), rel=0.05)


def test_zero_motion_gives_zero_flow():
    depth = np.full((20, 30), 3.0, np.float32)
    from nfvo.geometry import Camera

    cam = Camera(30.0, 30.0, 14.5, 9.5, 30, 20)
    gray = np.random.default_rng(0).uniform(0, 255, (20, 30)).astype(np.float32)
    gt = pair_ground_truth(gray, depth, depth, np.eye(4), cam)
    assert gt.valid.all()
    np.testing.assert_allclose(gt.flow, 0.0, atol=1e-12)
    check = photometric_check(gray, gray, gt.flow, gt.valid)
    assert check.mean_before == 0.0 and check.mean_after < 1e-6


def test_bad_sequence_is_one_clear_error(tmp_path):
    with pytest.raises(SequenceError, match="no images"):
        TartanAirSequence(tmp_path)


def test_real_p000_ground_truth_warps_frame_i_plus_1_onto_frame_i():
    """The sanity check of docs/EVALUATION.md: mean |error| 2-3.5 grey levels after the warp vs 9-10 without."""
    seq = TartanAirSequence(shared_path("tartanair", "P000"))
    assert (seq.camera.fx, seq.camera.cx, seq.camera.cy) == (320.0, 320.0, 240.0)
    before, after, flows = [], [], []
    for i in range(80, 99, 3):  # validation pairs, a subset to stay fast
        gt = seq.pair(i)
        c = photometric_check(seq.gray(i), seq.gray(i + 1), gt.flow, gt.valid)
        before.append(c.mean_before)
        after.append(c.mean_after)
        flows.append(np.linalg.norm(gt.flow, axis=-1)[gt.valid].mean())
        # on textured pixels every pair improves (on flat walls the median is exposure noise either way)
        textured = photometric_check(seq.gray(i), seq.gray(i + 1), gt.flow, gt.eval_mask)
        assert textured.median_after < 0.5 * textured.median_before
    assert np.mean(after) < 3.5 and np.mean(before) > 7.0
    assert np.mean(after) < 0.4 * np.mean(before)
    assert 10.0 < np.mean(flows) < 40.0


def test_cli_writes_normal_flow_and_masks(synthetic, tmp_path):
    from nfvo.cli import cli

    out = tmp_path / "gt"
    r = CliRunner().invoke(cli, ["gt-flow", str(synthetic.path), "--out", str(out), "--optical", "--png", "--json"])
    assert r.exit_code == 0, r.output
    import json

    import cv2

    summary = json.loads(r.output)
    assert summary["pairs"] == 5 and summary["photometric_mean_after"] < 0.5 * summary["photometric_mean_before"]
    n = np.load(out / "000002.npy")
    assert n.shape == (96, 128, 2) and n.dtype == np.float32
    valid = cv2.imread(str(out / "000002_valid.png"), cv2.IMREAD_UNCHANGED) > 0
    gt = TartanAirSequence(synthetic.path).pair(2)
    np.testing.assert_array_equal(valid, gt.valid)
    np.testing.assert_array_equal(n, gt.normal_flow)
    assert (out / "000002_flow.npy").is_file() and (out / "000002_preview.png").is_file()
    assert (out / "summary.json").is_file()
    r = CliRunner().invoke(cli, ["gt-flow", str(synthetic.path), "--out", str(out)])
    assert r.exit_code == 2 and "not empty" in r.output
