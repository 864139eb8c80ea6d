"""The pipeline: chaining conventions on real ground truth, pixel sampling, starts, trust region, degenerate policy,
resume, lock."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import EXAMPLE
from nfvo.geometry.camera import Camera, working_camera
from nfvo.geometry.lie import relative_poses, rotation_angle
from nfvo.geometry.motion import (
    discrete_from_velocity,
    gradient_rows,
    normal_flow_magnitude,
    rotational_normal_flow,
    velocity_from_discrete,
)
from nfvo.io.trajectory import read_trajectory
from nfvo.pipeline.backend import chain
from nfvo.pipeline.config import TrackConfig
from nfvo.pipeline.frontend import (
    Frontend,
    degenerate_policy,
    groundtruth_normal_flow,
    only_turns,
    refine_pose,
    refine_sample,
    select_in_trust_region,
    solve_layer,
)
from nfvo.pipeline.output import TUM_HEADER, pose_line
from nfvo.pipeline.track import track


@pytest.mark.parametrize("parts", [("tartanair", "P000", "pose_left.txt"), ("kitti", "poses", "s1.txt")])
def test_chaining_ground_truth_relative_poses_reproduces_trajectory(shared_data, tmp_path, parts):
    raw = read_trajectory(shared_data(*parts))
    # KITTI's 3x4 rows carry 6-7 digits, so their rotation blocks are orthonormal to ~1e-6 only; the TUM
    # writer's quaternions project them onto SO(3). Compare against that projection (exact for TartanAir).
    from nfvo.io.trajectory import write_trajectory

    write_trajectory(tmp_path / "gt.txt", raw, "tum")
    gt = read_trajectory(tmp_path / "gt.txt", "tum")
    assert np.abs(gt.poses - raw.poses).max() < 5e-6
    rel = relative_poses(gt.poses)
    # through the pipeline's own parametrisation: T_rel -> (V, Omega) -> T_rel, then chain from the first pose
    V, Om = velocity_from_discrete(rel)
    poses = chain(discrete_from_velocity(V, Om), gt.poses[0])
    np.testing.assert_allclose(poses, gt.poses, atol=1e-9)
    out = tmp_path / "traj.txt"
    out.write_text(TUM_HEADER + "".join(pose_line("tum", t, T) for t, T in zip(gt.timestamps, poses, strict=True)))
    back = read_trajectory(out, "tum")
    np.testing.assert_allclose(back.poses, gt.poses, atol=1e-9)
    np.testing.assert_allclose(back.timestamps, gt.timestamps, atol=1e-9)


def test_calibrated_conversion_matches_a_calibrated_plane_wave():
    from nfvo.flow.infer import NormalFlow
    from nfvo.pose.sampling import sample_pixels, to_calibrated

    cam = Camera(300.0, 180.0, 80.0, 60.0, 160, 120)
    a, b = 7.0, -3.0  # I = f(a x + b y): the calibrated gradient direction is (a, b)/|(a, b)| everywhere
    g_px = np.array([a / cam.fx, b / cam.fy])
    g_px /= np.linalg.norm(g_px)
    u_cal = np.array([0.013, -0.02])
    u_px = u_cal * [cam.fx, cam.fy]
    n_cal, g_cal = to_calibrated(np.array(u_px @ g_px), g_px, cam)
    g_true = np.array([a, b]) / np.hypot(a, b)
    np.testing.assert_allclose(g_cal, g_true, atol=1e-12)
    np.testing.assert_allclose(n_cal, u_cal @ g_true, atol=1e-12)
    # the dense path: every pixel gets the same values
    H, W = cam.height, cam.width
    g = np.broadcast_to(g_px, (H, W, 2)).astype(np.float32)
    n = (g * (u_px @ g_px)).astype(np.float32)
    mag = np.linspace(1, 50, H * W, dtype=np.float32).reshape(H, W)
    nf = NormalFlow(n, g, mag, np.ones((H, W), bool), None, None, "test")
    s = sample_pixels(nf, cam, max_pixels=500, keep=0.25)
    assert len(s) == 500
    assert mag[s.uv[:, 1], s.uv[:, 0]].min() >= np.quantile(mag[4:-4, 4:-4], 0.74)  # top quarter by gradient
    np.testing.assert_allclose(s.n, u_cal @ g_true, rtol=1e-5)
    np.testing.assert_allclose(s.xy, cam.to_calibrated(s.uv.astype(float)), atol=1e-6)


def _synthetic_pixels(V, Om, N=3000, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.8, 0.8, (N, 2))
    g = rng.normal(size=(N, 2))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    inv_z = 1 / rng.uniform(1, 20, N)
    return normal_flow_magnitude(g, xy, inv_z, V, Om), g, xy


@pytest.mark.parametrize("V", [[0.0, 0.0, 1.0], [0.9, 0.1, 0.3], [-0.2, 0.6, -0.7]])
def test_search_starts_and_layer_recover_the_motion(V):
    from nfvo.pose.sampling import PixelSample
    from nfvo.pose.starts import Start, rotation_given_translation, search_starts, solve_multistart

    V = np.array(V) / np.linalg.norm(V)
    Om = np.array([0.01, -0.02, 0.005])
    n, g, xy = _synthetic_pixels(V, Om)
    # at the true direction, the pixels of least translational flow give the rotation to a few percent
    np.testing.assert_allclose(rotation_given_translation(n, g, xy, V[None])[0], Om, atol=3e-3)
    V0, O0 = search_starts(n, g, xy, directions=48, best=2)
    assert np.degrees(np.arccos(np.abs(V0 @ V).max())) < 25
    s = PixelSample(n.astype(np.float32), g.astype(np.float32), xy.astype(np.float32),
                    np.ones(len(n), np.float32), np.zeros((len(n), 2), int))
    res, k = solve_multistart(s, Start(V0, O0, ["search"] * len(V0)))
    assert np.degrees(np.arccos(np.clip(res.V[k].double().numpy() @ V, -1, 1))) < 2.0
    # hinge2 is flat inside the feasible set: the layer stops anywhere in it, ~0.1 deg wide here
    assert np.linalg.norm(res.Omega[k].double().numpy() - Om) < np.radians(0.2)


@pytest.fixture(scope="module")
def estimator():
    return Frontend(Camera(160.0, 160.0, 159.75, 119.75, 320, 240),
                    TrackConfig(flow="dis-fast", init="search", scale="none"))


def test_degenerate_policy_never_gives_nan():
    V, s, Om, p = degenerate_policy(np.full(3, np.nan), 1.0, np.full(3, np.nan), (), False, None, False)
    assert p == "repeat-previous" and s == 0 and np.all(V == 0) and np.all(Om == 0)  # first pair: identity
    V, s, Om, p = degenerate_policy(np.array([0, 0, 1.0]), 1.0, np.array([0, 0.01, 0]), ("no_motion",), False,
                                    None, False)
    assert p == "static" and s == 0 and np.all(Om == 0)
    V, s, Om, p = degenerate_policy(np.array([0, 0, 1.0]), 1.0, np.array([0, 0.01, 0]), ("pure_rotation",), False,
                                    None, False)
    assert p == "pure-rotation" and s == 0 and np.all(V == 0) and Om[1] == 0.01
    prev = (np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.02, 0.0]))
    for flags, V_in in ((("too_few_pixels",), np.zeros(3)), (("bad_start",), np.array([1.0, 0, 0])),
                        ((), np.full(3, np.nan))):
        V, s, Om, p = degenerate_policy(V_in, 2.0, np.zeros(3), flags, False, prev, True)
        assert p == "repeat-previous" and s == pytest.approx(0.3) and np.allclose(V, [0, 0, 1])
        assert np.allclose(Om, [0, 0.02, 0])
    V, s, Om, p = degenerate_policy(np.array([0, 0, 2.0]), 0.5, np.zeros(3), (), True, prev, True)
    assert p == "solved" and np.allclose(V, [0, 0, 1]) and s == 0.5
    T = discrete_from_velocity(s * V, Om)[0]
    assert np.isfinite(T).all() and rotation_angle(T[None, :3, :3])[0] == 0


def test_a_pair_without_texture_is_flagged_and_chained(estimator):
    from nfvo.io.sequences import Frame

    est = estimator
    est.prev, est.prev_reliable = None, False
    flat = np.full((240, 320), 100.0, np.float32)
    f0 = Frame(0, 0.0, flat, None, None, None, "a")
    f1 = Frame(1, 0.1, flat, None, None, None, "b")
    pair = est(f0, f1)
    assert pair.layer.flags == ("too_few_pixels",) and pair.policy == "repeat-previous" and pair.failed
    np.testing.assert_array_equal(pair.T_rel, np.eye(4))


def test_resume_gives_the_same_trajectory(tmp_path):
    from conftest import interrupted_then_resumed
    from nfvo.io.sequences import open_sequence

    seq = open_sequence(EXAMPLE, fx=160, fy=160, cx=159.75, cy=119.75)
    cfg = TrackConfig(flow="dis-fast", init="constant-velocity", scale="none", max_pixels=600)
    full_summary, summary, full, resumed = interrupted_then_resumed(seq, cfg, tmp_path, 9)
    assert summary.resumed_from == 9 and summary.pairs == 11
    assert summary.refined == full_summary.refined > 0  # the count survives the resume
    assert resumed == full
    assert not (tmp_path / "killed.txt.partial").exists() and not (tmp_path / "killed.txt.lock").exists()
    assert len(read_trajectory(tmp_path / "full.txt", "tum")) == 20 and summary.poses == 20


def test_rotation_trust_region_rejects_far_solutions():
    ref = np.radians([0.0, 2.0, 0.0])
    # start 1 has the lowest loss but 11 deg/frame of yaw (the spurious KITTI minimum); start 0 is near the prior
    Omega, loss = np.radians([[0.0, 2.5, 0.0], [0.0, 11.0, 0.0]]), np.array([1e-2, 1e-5])
    assert select_in_trust_region(Omega, loss, 1, ref, 2.0) == (0, False)
    Omega[0, 1] = np.radians(5.0)
    assert select_in_trust_region(Omega, loss, 1, ref, 2.0) == (1, True)
    assert select_in_trust_region(Omega, loss, 1, None, 2.0) == (1, False)  # --init search: no trust region
    assert select_in_trust_region(Omega, np.array([np.nan, 1e-5]), 1, ref, 20.0) == (1, False)
    V, s, Om, p = degenerate_policy(np.array([0.0, 0, 1]), 0.4, ref, ("rotation_jump",), False, None, False)
    assert p == "prior" and s == 0.4 and np.allclose(Om, ref)


def test_a_start_the_rank_prefers_to_every_solution_is_kept():
    from nfvo.pipeline.pair import Reference
    from nfvo.pose.sampling import PixelSample
    from nfvo.pose.starts import Start

    V, Om = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.01, 0.0])
    n, g, xy = _synthetic_pixels(V, Om)
    s = PixelSample(n.astype(np.float32), g.astype(np.float32), xy.astype(np.float32),
                    np.ones(len(n), np.float32), np.zeros((len(n), 2), int))
    off = np.array([np.sin(0.5), 0.0, np.cos(0.5)])  # 29 deg off the truth: the layer walks away from it
    start = Start(np.stack([V, off]), np.stack([Om, Om]), ["essential", "previous"])
    ref = Reference(V, Om, "essential", start.Omega)
    # a rank that prefers the direction of the second start (as the refinement's cost preferred a start over the
    # spurious minimum the layer found from it, on a KITTI pair)
    rank = lambda Vs, Os: np.degrees(np.arccos(np.clip(Vs @ off / np.linalg.norm(Vs, axis=1), -1, 1)))  # noqa: E731
    cfg = TrackConfig()
    pose = solve_layer(cfg, s, start, ref, rank)
    assert pose.init == "previous-kept" and not pose.flags
    np.testing.assert_allclose(pose.V, off, atol=1e-12)
    np.testing.assert_allclose(pose.Omega, Om, atol=1e-12)
    layer = solve_layer(cfg, s, start, ref)  # the layer's own loss ranks its solutions only
    assert layer.init in ("essential", "previous") and np.degrees(np.arccos(layer.V @ V)) < 2.0
    assert pose.iterations == solve_layer(cfg, s, Start(off[None], Om[None], ["previous"]), None).iterations
    # the trust region holds for a kept start too: one far from every centre is not taken
    far = Start(np.stack([V, off]), np.array([Om, [0.0, 0.2, 0.0]]), ["essential", "previous"])
    pose = solve_layer(cfg, s, far, Reference(V, Om, "essential", Om[None]), rank)
    assert pose.init != "previous-kept"
    # a grid point of the coarse search only seeds the layer: it is never kept
    pose = solve_layer(cfg, s, Start(start.V, start.Omega, ["essential", "search"]), ref, rank)
    assert pose.init in ("essential", "search", "essential-kept")


def test_prefetch_gives_the_same_bytes(tmp_path):
    from nfvo.io.sequences import open_sequence

    seq = open_sequence(EXAMPLE, fx=160, fy=160, cx=159.75, cy=119.75, stop=8)
    outs = []
    for prefetch in (True, False):
        cfg = TrackConfig(flow="dis-fast", init="constant-velocity", scale="none", max_pixels=600, score="gradient",
                          prefetch=prefetch)
        out = tmp_path / f"{prefetch}.txt"
        summary = track(seq, out, cfg)
        assert ("flow_wait" in summary.stage_ms) == prefetch
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    assert TrackConfig(prefetch=True).fingerprint() == TrackConfig(prefetch=False).fingerprint()


def test_confidence_ranking_scores_external_flows():
    from nfvo.io.sequences import open_sequence

    seq = open_sequence(EXAMPLE, fx=160, fy=160, cx=159.75, cy=119.75, stop=2)
    f0, f1 = list(seq.frames(depth=False))
    est = Frontend(seq.camera, TrackConfig(flow="dis-fast", init="search", scale="none", score="confidence"))
    assert est.scorer is not None
    nf = est.normal_flow(f0, f1)
    assert nf.confidence is not None and nf.confidence.shape == nf.mask.shape
    assert 0 < float(nf.confidence.min()) <= float(nf.confidence.max()) <= 1
    pair = est(f0, f1)
    assert np.isfinite(pair.T_rel).all()
    plain = Frontend(seq.camera, TrackConfig(flow="dis-fast", init="search", scale="none", score="gradient"))
    assert plain.scorer is None and plain.normal_flow(f0, f1).confidence is None


@pytest.mark.parametrize(("size", "work"), [((640, 480), (320, 240)), ((1241, 376), (640, 194)),
                                            ((752, 480), (376, 240)), ((320, 200), (320, 200))])
def test_working_size_fits_the_box_and_keeps_the_aspect(size, work):
    cam = Camera(400.0, 400.0, size[0] / 2 - 0.5, size[1] / 2 - 0.5, *size)
    w = working_camera(cam, 640, 240)
    assert (w.width, w.height) == work
    assert w.fx / w.fy == pytest.approx(1.0, abs=0.01)


def test_essential_start_recovers_real_tartanair_motion(shared_data):
    """Exact flow from P000's depth and poses: the five-point start gives the ground-truth T_rel, in nfvo's
    convention (camera t+1 in camera t's frame), not OpenCV's inverse."""
    from nfvo.flow.groundtruth import TartanAirSequence
    from nfvo.pose.starts import essential_start

    seq = TartanAirSequence(shared_data("tartanair", "P000"))
    for i in (20, 85):
        gt = seq.pair(i)
        V, Om = essential_start(gt.flow, gt.valid.astype(np.float64), seq.camera.K, seed=i)
        t = gt.T_rel[:3, 3]
        assert np.degrees(np.arccos(V @ t / np.linalg.norm(t))) < 1.0
        R = discrete_from_velocity(np.zeros(3), Om)[0][:3, :3]
        assert np.degrees(rotation_angle(R.T @ gt.T_rel[:3, :3])) < 0.05


def test_essential_start_fails_cleanly_without_parallax():
    from nfvo.pose.starts import essential_start

    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    assert essential_start(np.zeros((240, 320, 2), np.float32), np.ones((240, 320)), K) is None
    assert essential_start(np.full((240, 320, 2), np.nan, np.float32), np.ones((240, 320)), K) is None


def test_essential_start_is_deterministic_for_a_seed():
    """Noisy flow of a known motion: the RANSAC start is repeatable per seed and close to the motion."""
    from nfvo.pose.starts import essential_start

    cam = Camera(300.0, 300.0, 159.5, 119.5, 320, 240)
    rng = np.random.default_rng(3)
    v, u = np.mgrid[0:240, 0:320].astype(np.float64)
    xy = cam.to_calibrated(np.stack([u, v], -1))
    Z = 2.0 + 3.0 * rng.random((240, 320))
    T = discrete_from_velocity(np.array([0.05, -0.02, 0.2]), np.radians([0.3, -0.5, 0.2]))[0]
    X = np.concatenate([xy * Z[..., None], Z[..., None]], -1)  # points in camera t
    Xn = (X - T[:3, 3]) @ T[:3, :3]  # in camera t+1: R^T (X - t)
    flow = cam.to_pixels(Xn[..., :2] / Xn[..., 2:]) - np.stack([u, v], -1)
    flow += 0.2 * rng.normal(size=flow.shape)
    a = essential_start(flow, np.ones((240, 320)), cam.K, seed=5)
    b = essential_start(flow, np.ones((240, 320)), cam.K, seed=5)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    t = T[:3, 3] / np.linalg.norm(T[:3, 3])
    assert np.degrees(np.arccos(a[0] @ t)) < 5.0  # 0.2 px noise on 1500 points
    R = discrete_from_velocity(np.zeros(3), a[1])[0][:3, :3]
    assert np.degrees(rotation_angle(R.T @ T[:3, :3])) < 0.3  # the inverse convention would be off by 1.2 deg


def test_patch_refinement_beats_the_layer_alone_on_real_frames(shared_data, tmp_path):
    """P000 frames 40-51, NFlowNet, unit steps: the refinement (the default) against --refine none, per-pair
    errors against the ground truth (measured 4.4 deg / 0.049 deg/frame against 17.1 / 0.27)."""
    from nfvo.io.sequences import open_sequence

    seq = open_sequence(shared_data("tartanair", "P000"), start=40, stop=52)
    gt = relative_poses(seq.ground_truth.poses)
    med = {}
    for refine in ("patch", "none"):
        out = tmp_path / f"{refine}.txt"
        track(seq, out, TrackConfig(refine=refine, scale="none"))
        est = relative_poses(read_trajectory(out, "tum").poses)
        rot = np.degrees(rotation_angle(np.swapaxes(est[:, :3, :3], 1, 2) @ gt[:, :3, :3]))
        te, tg = est[:, :3, 3], gt[:, :3, 3]
        cos = (te * tg).sum(1) / np.linalg.norm(te, axis=1) / np.linalg.norm(tg, axis=1)
        med[refine] = (np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))), np.median(rot))
    assert med["patch"][0] < 0.5 * med["none"][0] and med["patch"][1] < 0.5 * med["none"][1], med
    assert med["patch"][1] < 0.1, med


def test_refinement_outside_the_trust_region_keeps_the_layer_pose():
    """A refined rotation more than max_rotation_change from the prior's is not taken."""
    from nfvo.io.sequences import open_sequence

    seq = open_sequence(EXAMPLE, fx=160, fy=160, cx=159.75, cy=119.75, stop=2)
    f0, f1 = list(seq.frames(depth=False))
    cfg = TrackConfig(flow="dis-fast", init="search", scale="none")
    est = Frontend(seq.camera, cfg)
    nf = est.normal_flow(f0, f1)
    V, Om = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    fine, patches = refine_sample(cfg, nf, est.work, 0)
    V2, Om2, taken = refine_pose(cfg, fine, patches, V, Om, np.radians([0.0, 20.0, 0.0]))
    assert not taken and V2 is V and Om2 is Om
    V3, Om3, taken = refine_pose(cfg, fine, patches, V, Om, None)
    assert taken and abs(np.linalg.norm(V3) - 1) < 1e-9 and not np.array_equal(Om3, Om)


def test_unknown_refine_is_refused():
    from nfvo.errors import NfvoError

    with pytest.raises(NfvoError, match="setting refine=bundle: choose one of patch, none"):
        Frontend(Camera(300.0, 300.0, 159.5, 119.5, 320, 240), TrackConfig(refine="bundle", flow="dis-fast"))


@pytest.mark.parametrize("turn_deg", [0.5, 6.0])
def test_only_turns_tells_a_turn_on_the_spot_from_a_slow_step(turn_deg):
    """The check behind an unreliable pair's ``pure-rotation`` policy: the refinement's pixels (patches of 6
    sharing a depth at 1-4 m, 0.5 px of noise at f = 320) of a turn with no translation, against the same turn
    with a 3 cm step; the rotation is given 0.1 deg off, as a solved one is."""
    from nfvo.geometry.lie import so3_exp
    from nfvo.pose.sampling import PixelSample

    rng = np.random.default_rng(5)
    P, M, noise = 150, 6, 0.5 / 320
    xy = np.repeat(rng.uniform(-0.8, 0.6, (P, 2)), M, 0) + rng.normal(size=(P * M, 2)) * 0.01
    g = rng.normal(size=(P * M, 2))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    inv_z = np.repeat(1.0 / rng.uniform(1.0, 4.0, P), M)
    Om = np.radians(turn_deg) * np.array([0.2, 0.9, 0.4]) / np.linalg.norm([0.2, 0.9, 0.4])
    V = np.array([0.3, 0.0, 0.95]) / np.linalg.norm([0.3, 0.0, 0.95])
    patches = np.repeat(np.arange(P), M) * 7  # labels need not be contiguous
    off = Om + np.radians(0.1) * np.array([0.0, 0.0, 1.0])
    verdicts = []
    for step in (0.0, 0.03):
        a, _ = gradient_rows(g, xy)
        n = rotational_normal_flow(g, xy, so3_exp(Om[None])[0]) + step * inv_z * (a @ V) + noise * rng.normal(
            size=P * M)
        s = PixelSample(n.astype(np.float32), g.astype(np.float32), xy.astype(np.float32),
                        np.ones(P * M, np.float32), np.zeros((P * M, 2), int), np.full(P * M, noise, np.float32))
        verdicts.append(only_turns(s, patches, V, off))
    assert verdicts == [True, False]


def test_groundtruth_flow_is_undefined_where_pixels_leave_the_view():
    """Pixels whose point leaves the image have no optical flow (NaN), not a zero flow that a tracked patch would
    read as standing still; the rest is the closed form of a sideways step at constant depth."""
    from types import SimpleNamespace

    cam = Camera(100.0, 100.0, 39.5, 29.5, 80, 60)
    depth = np.full((60, 80), 5.0, np.float32)
    T = np.eye(4)
    T[0, 3] = 0.5  # camera 1 half a metre to the right: the scene moves 100 * 0.5 / 5 = 10 px to the left
    f0 = SimpleNamespace(depth=depth, gt_pose=np.eye(4), path="f0")
    f1 = SimpleNamespace(depth=depth, gt_pose=T, path="f1")
    gray = np.tile(np.linspace(0, 255, 80, dtype=np.float32), (60, 1))
    nf = groundtruth_normal_flow(f0, f1, gray, cam)
    gone = np.zeros((60, 80), bool)
    gone[:, :10] = True  # their points land left of the image
    assert np.isnan(nf.flow[gone]).all() and not nf.mask[gone].any()
    np.testing.assert_allclose(nf.flow[~gone], np.broadcast_to([-10.0, 0.0], (int((~gone).sum()), 2)), atol=1e-4)
