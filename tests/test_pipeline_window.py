"""The sliding window of ``scale=window``: step lengths on a rendered stop-and-go drive with exact normal flow,
resume identity, and degenerate stretches (a standing camera, a textureless stretch, fast rotation)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import EXAMPLE, EXAMPLE_CALIB, example_images, write_frames
from nfvo.errors import InputError
from nfvo.geometry.lie import relative_poses
from nfvo.io.sequences import open_sequence
from nfvo.pipeline.config import TrackConfig
from nfvo.pipeline.track import track

FAST = {"flow": "dis-fast", "max_pixels": 600}


@pytest.fixture(scope="module")
def stop_and_go(tmp_path_factory):
    """A rendered drive that brakes from 0.8 to 0.08 m/frame, stands for ~30 frames (part of it turning on the
    spot) and drives off again at 0.3-0.6 m/frame, with its exact ground truth."""
    from nfvo.synth.layouts import synthesize

    out = tmp_path_factory.mktemp("synth") / "sag"
    synthesize(out, "tartanair", profile="driving", speed_profile="stop-and-go", frames=160, size=(320, 240),
               seed=203)
    return out


def _steps(seq, config, tmp_path):
    poses = []
    track(seq, tmp_path / "traj.txt", config, on_pose=lambda pose, done: poses.append(pose))
    return poses


def test_window_measures_steps_through_a_stop_with_exact_flow(stop_and_go, tmp_path):
    seq = open_sequence(stop_and_go)
    gt = np.linalg.norm(relative_poses(seq.ground_truth.poses)[:, :3, 3], axis=1)
    assert gt.max() / gt[gt > 0.02].min() > 9  # the sequence does change speed tenfold
    poses = _steps(seq, TrackConfig(flow="groundtruth"), tmp_path)
    est = np.array([p.pair.scale for p in poses[1:]])
    assert np.isfinite([p.T_wc for p in poses]).all()
    moving = np.flatnonzero((gt[1:] > 0.05) & (gt[:-1] > 0.05))
    err = np.abs((est[moving + 1] / est[moving]) / (gt[moving + 1] / gt[moving]) - 1)
    # measured: median 0.14 %, 90th percentile 0.4 %; the one pair braking 2x in a frame is off by 18 %
    assert np.median(err) < 0.005 and np.percentile(err, 90) < 0.01 and (err > 0.01).mean() < 0.05
    stood = np.flatnonzero(gt < 0.005)
    before, after = slice(stood[0] - 12, stood[0] - 2), slice(stood[-1] + 12, stood[-1] + 22)
    ratio = est / np.maximum(gt, 1e-9)
    assert np.median(ratio[after]) / np.median(ratio[before]) == pytest.approx(1.0, abs=0.05)  # carried over
    assert not any(p.window["scale_reset"] for p in poses[1:])
    assert est[stood].max() < 0.02 * np.median(est[gt > 0.2])


def test_window_resume_gives_the_same_bytes(tmp_path, monkeypatch):
    from nfvo.pipeline import track as track_module

    monkeypatch.setattr(track_module, "CHECKPOINT_SECONDS", 0.0)  # a checkpoint at every consistent point
    from conftest import interrupted_then_resumed

    seq = open_sequence(EXAMPLE, **EXAMPLE_CALIB)
    config = TrackConfig(**FAST, window=4)
    _, summary, full, resumed = interrupted_then_resumed(seq, config, tmp_path, 11)
    assert 0 < summary.resumed_from <= 11  # the window's checkpoint is the last consistent point before the kill
    assert resumed == full


def test_a_standing_camera_gives_finite_zero_steps(tmp_path):
    images = example_images()
    folder = write_frames(tmp_path / "frames", [images[0]] * 6)
    poses = []
    with pytest.raises(InputError, match="nothing could be measured"):  # the run is refused, its steps still zero
        track(open_sequence(folder, **EXAMPLE_CALIB), tmp_path / "traj.txt", TrackConfig(**FAST, window=4),
              on_pose=lambda pose, done: poses.append(pose))
    assert len(poses) == 6 and np.isfinite([p.T_wc for p in poses]).all()
    assert {p.pair.policy for p in poses[1:]} == {"static"}
    np.testing.assert_allclose(np.array([p.T_wc for p in poses]), np.tile(np.eye(4), (6, 1, 1)), atol=1e-12)


def test_a_textureless_stretch_re_anchors_and_flags(tmp_path):
    images = example_images()
    grey = np.full_like(images[0], 128)
    folder = write_frames(tmp_path / "frames", images[:6] + [grey] * 3 + images[6:12])
    poses = _steps(open_sequence(folder, **EXAMPLE_CALIB), TrackConfig(**FAST, window=4), tmp_path)
    assert len(poses) == 15 and np.isfinite([p.T_wc for p in poses]).all()
    policies = [p.pair.policy for p in poses[1:]]
    assert policies[6:9] == ["repeat-previous"] * 3  # from a grey frame: no gradient, nothing to measure
    first_after = next(p for p in poses[9:] if p.pair.policy == "solved")
    assert first_after.window["scale_reset"]  # no patch survives a guessed motion: the scale is re-anchored
    steps = np.array([p.pair.scale for p in poses[1:]])
    assert steps.max() < 10 * np.median(steps[steps > 0])  # never a blown-up step


def test_fast_handheld_rotation_keeps_steps_bounded(shared_data, tmp_path):
    """The TUM piece turns up to 6 deg/frame with ~2.5 mm/frame of translation: steps stay finite and bounded."""
    seq = open_sequence(shared_data("tum", "rgbd_dataset_freiburg1_rpy"), stop=30)
    poses = _steps(seq, TrackConfig(), tmp_path)
    assert len(poses) == 30 and np.isfinite([p.T_wc for p in poses]).all()
    steps = np.array([p.pair.scale for p in poses[1:]])
    assert steps.max() < 20 * max(np.median(steps), 1e-9)


def test_a_turn_on_the_spot_gets_no_step(tmp_path):
    """A hand-held camera that stops translating for ~30 frames while it keeps turning 4 deg/frame: with exact
    flow, the pairs of the turn get no step (a fast turn's flow is not taken for parallax), and the first step
    after a turn that leaves no patch in view is re-anchored near the steps before it and flagged."""
    from nfvo.synth.layouts import synthesize

    out = tmp_path / "hand"
    synthesize(out, "tartanair", profile="handheld", rot_rate=4.0, speed=0.015, frames=100, size=(320, 240),
               seed=1002)
    seq = open_sequence(out)
    gt = np.linalg.norm(relative_poses(seq.ground_truth.poses)[:, :3, 3], axis=1)
    turn = np.flatnonzero(gt < 1e-4)
    assert len(turn) > 20 and np.ptp(turn) == len(turn) - 1  # one stretch of turning on the spot
    poses = _steps(seq, TrackConfig(flow="groundtruth"), tmp_path)
    est = np.array([p.pair.scale for p in poses[1:]])
    assert np.isfinite([p.T_wc for p in poses]).all()
    moving = np.median(est[gt > 0.01])
    assert est[turn].max() < 0.01 * moving  # measured: 0 (the old first-order test gave ~0.3 of a moving step)
    after = next(k for k in range(turn[-1], len(est)) if est[k] > 0)
    assert poses[after + 1].window["scale_reset"]  # 4 deg/frame for 30+ frames: no patch stays in view
    assert 0.5 < est[after] / gt[after] / np.median((est / np.maximum(gt, 1e-12))[5:20]) < 2.0


def _patch_pair(V, step=0.5, kind="moving"):
    from nfvo.pipeline.pair import LayerPose, PairResult
    from nfvo.pipeline.window import _Pair

    pair = PairResult(index0=0, index1=1, t0=0.0, t1=0.1, V=np.asarray(V, float), scale=1.0, Omega=np.zeros(3),
                      T_rel=np.eye(4), layer=LayerPose.failed("test"), policy="solved", valid_pixels=100)
    return _Pair(0, pair, kind, float(np.log(step)))


def test_only_the_approach_ends_a_patch():
    """A patch measures steps until the camera has come APPROACH_LIMIT of its depth nearer; a step backwards or
    sideways (or a stop) does not wear it out (limiting the path travelled let long runs' scale grow x24)."""
    from types import SimpleNamespace

    from nfvo.pipeline.window import APPROACH_LIMIT, WindowBackend, _empty_patches

    assert _patch_pair((0, 0, 1)).approach == pytest.approx(0.5)
    assert _patch_pair((0.6, 0, 0.8)).approach == pytest.approx(0.4)
    assert _patch_pair((0, 0, -1)).approach == 0.0 and _patch_pair((1, 0, 0)).approach == 0.0
    assert _patch_pair((0, 0, 1), kind="still").approach == 0.0

    backend = WindowBackend(TrackConfig(), None)
    depth = 10.0
    patches = _empty_patches()
    patches.update(uid=np.array([0]), host=np.array([0]), anchor=np.array([0]), B=np.array([[0.0, 0.0, 1.0]]),
                   log_d=np.array([-np.log(depth)]), log_d_unit=np.array([0.0]), depth=np.array([depth]),
                   travel=np.zeros(1), frozen=np.zeros(1, bool), solved=np.ones(1, bool), alive=np.ones(1, bool),
                   center=np.array([[160.0, 120.0]]), offsets=np.zeros((1, 6, 2)))
    backend.patches = patches
    nf = SimpleNamespace(flow=np.zeros((240, 320, 2), np.float32), mask=np.ones((240, 320), bool))
    for _ in range(50):  # backing away 50 x 0.5 = 2.5 depths
        backend._track(nf, _patch_pair((0, 0, -1)).approach)
    assert backend.patches["alive"][0]
    step = 0.4 * APPROACH_LIMIT * depth
    backend._track(nf, step), backend._track(nf, step)
    assert backend.patches["alive"][0]  # 0.8 of the limit
    backend._track(nf, step)
    assert not backend.patches["alive"][0]  # 1.2 of the limit
