"""Metrics against independent references: evo itself (ATE/RPE), the KITTI devkit figures, invariances."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import shared_path
from nfvo.errors import TrajectoryError
from nfvo.io.association import associate
from nfvo.io.trajectory import from_poses, read_trajectory
from nfvo.metrics.align import align, umeyama
from nfvo.metrics.ate_rpe import Stats, ate_errors, rpe, rpe_pairs
from nfvo.metrics.evaluate import EvalOptions, evaluate
from nfvo.metrics.kitti import kitti_metric

REL = 1e-6

# (ground truth, estimate, evo reader of each); the estimate of V102 repeats 4 timestamps, see _evo_pair.
CASES = {
    "fr1_xyz-rgbdslam": ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "tum"),
    "fr1_xyz-ORB_mono": ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", "tum"),
    "fr2_desk-ORB": ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "tum"),
    "KITTI_00-ORB": ("KITTI_00_gt.txt", "KITTI_00_ORB.txt", "kitti"),
    "V102": ("V102_groundtruth.csv", "V102.txt", "euroc"),
}
EVO_ALIGN = {"se3": (True, False), "sim3": (True, True)}


def _evo():
    return (
        pytest.importorskip("evo.core.metrics"),
        pytest.importorskip("evo.core.sync"),
        pytest.importorskip("evo.tools.file_interface"),
    )


def _evo_pair(case: str):
    """evo's own reading and association of a case (the reference)."""
    _, sync, fi = _evo()
    gt_name, est_name, kind = CASES[case]
    gt_path = shared_path("trajectories", gt_name)
    est_path = shared_path("trajectories", est_name)
    if kind == "kitti":
        return fi.read_kitti_poses_file(str(gt_path)), fi.read_kitti_poses_file(str(est_path))
    ref = (
        fi.read_euroc_csv_trajectory(str(gt_path))
        if kind == "euroc"
        else fi.read_tum_trajectory_file(str(gt_path))
    )
    est = fi.read_tum_trajectory_file(str(est_path))
    # nfvo keeps the later of poses sharing a timestamp (a one-to-one match); hand evo the same poses.
    t = est.timestamps
    keep = np.nonzero(np.append(np.diff(t) != 0, True))[0]
    est.reduce_to_ids(keep)
    return sync.associate_trajectories(ref, est, max_diff=0.01)


def _nfvo(case: str):
    gt_name, est_name, _ = CASES[case]
    return read_trajectory(shared_path("trajectories", est_name)), read_trajectory(
        shared_path("trajectories", gt_name)
    )


def _close(ours: dict, theirs: dict) -> None:
    for k in ("rmse", "mean", "median", "std", "min", "max"):
        assert ours[k] == pytest.approx(theirs[k], rel=REL, abs=1e-12), k


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("mode", ["se3", "sim3"])
def test_ate_rpe_equal_evo(case, mode):
    metrics, _, _ = _evo()
    import copy

    ref, est = _evo_pair(case)
    a, s = EVO_ALIGN[mode]
    est = copy.deepcopy(est)
    est.align(ref, correct_scale=s)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))

    est_n, gt_n = _nfvo(case)
    for unit, delta in (("frames", 1), ("meters", 1.0)):
        res = evaluate(est_n, gt_n, EvalOptions(align=mode, delta=delta, delta_unit=unit))
        assert res.matched == ref.num_poses
        _close(res.ate.as_dict(), ape.get_all_statistics())
        evo_unit = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
        for rel, ours in (
            (metrics.PoseRelation.translation_part, res.rpe.trans),
            (metrics.PoseRelation.rotation_angle_deg, res.rpe.rot),
        ):
            m = metrics.RPE(rel, delta, evo_unit, all_pairs=False)
            m.process_data((ref, est))
            assert ours.n == len(m.error)
            _close(ours.as_dict(), m.get_all_statistics())


@pytest.mark.parametrize("case", ["fr1_xyz-rgbdslam", "KITTI_00-ORB"])
def test_all_pairs_scale_first_n_origin_equal_evo(case):
    metrics, _, _ = _evo()
    import copy

    ref, est0 = _evo_pair(case)
    est_n, gt_n = _nfvo(case)
    for opts, prep in (
        (EvalOptions(align="scale"), lambda e: e.align(ref, correct_scale=True, correct_only_scale=True)),
        (EvalOptions(align="se3", align_first=50), lambda e: e.align(ref, n=50)),
        (EvalOptions(align="none", align_origin=True), lambda e: e.align_origin(ref)),
        (
            EvalOptions(align="scale", align_origin=True),
            lambda e: (e.align(ref, correct_scale=True, correct_only_scale=True), e.align_origin(ref)),
        ),
    ):
        est = copy.deepcopy(est0)
        prep(est)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))
        res = evaluate(est_n, gt_n, opts)
        _close(res.ate.as_dict(), ape.get_all_statistics())
    est = copy.deepcopy(est0)
    est.align(ref, correct_scale=True)
    delta = 10 if case.startswith("KITTI") else 0.2
    unit = metrics.Unit.meters
    for all_pairs in (True, False):
        m = metrics.RPE(metrics.PoseRelation.translation_part, delta, unit, all_pairs=all_pairs)
        m.process_data((ref, est))
        res = evaluate(est_n, gt_n, EvalOptions(delta=delta, delta_unit="meters", all_pairs=all_pairs))
        np.testing.assert_array_equal(res.rpe.pairs[:, 1], m.delta_ids)
        assert res.rpe.trans.n == len(m.error)
        _close(res.rpe.trans.as_dict(), m.get_all_statistics())
    m = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, 5, metrics.Unit.frames, all_pairs=True)
    m.process_data((ref, est))
    res = evaluate(est_n, gt_n, EvalOptions(delta=5, all_pairs=True))
    _close(res.rpe.rot.as_dict(), m.get_all_statistics())


def _reference_rows():
    text = shared_path("trajectories", "kitti_odom", "REFERENCE.md").read_text()
    rows = re.findall(r"\| (example_\d) \| (\d\d) \| (\w+) \| ([\d.]+) \| ([\d.]+) \|", text)
    assert len(rows) == 12
    return rows


def test_kitti_devkit_reference_figures():
    for ex, seq, mode, t_rel, r_rel in _reference_rows():
        est = read_trajectory(shared_path("trajectories", "kitti_odom", ex, f"{seq}.txt"))
        gt = read_trajectory(shared_path("trajectories", "kitti_odom", "gt_poses", f"{seq}.txt"))
        res = evaluate(est, gt, EvalOptions(align=mode if mode != "none" else "none", kitti=True))
        assert res.kitti.t_rel == pytest.approx(float(t_rel), rel=1e-4), (ex, seq, mode)
        assert res.kitti.r_rel == pytest.approx(float(r_rel), rel=1e-4), (ex, seq, mode)


def test_kitti_metric_closed_form():
    # Straight 1000 m drive at 1 m/frame, the estimate 2 % too long, r_rel = 0. A segment of length L ends
    # at the first frame whose distance EXCEEDS L, i.e. after L + 1 m, so its error is 0.02 (L + 1) / L.
    n = 1001
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.arange(n, dtype=float)
    E = T.copy()
    E[:, 2, 3] *= 1.02
    k = kitti_metric(E, T)
    counts = {L: len(range(0, n - L - 1, 10)) for L in range(100, 900, 100)}
    expected = sum(c * 2.0 * (L + 1) / L for L, c in counts.items()) / sum(counts.values())
    assert k.t_rel == pytest.approx(expected, rel=1e-12)
    assert k.r_rel == pytest.approx(0.0, abs=1e-9)
    assert k.n_segments == sum(counts.values())
    with pytest.raises(TrajectoryError, match="shorter than the shortest"):
        kitti_metric(E[:50], T[:50])


def test_stats_match_definitions():
    e = np.array([1.0, 2.0, 2.0, 7.0])
    s = Stats.of(e)
    assert (s.rmse, s.mean, s.median, s.min, s.max) == (pytest.approx(np.sqrt(58 / 4)), 3.0, 2.0, 1.0, 7.0)
    assert s.std == pytest.approx(np.sqrt(((e - 3) ** 2).mean()))


def test_rpe_pairs_frames_and_errors():
    np.testing.assert_array_equal(rpe_pairs(np.tile(np.eye(4), (7, 1, 1)), 3), [[0, 3], [3, 6]])
    np.testing.assert_array_equal(
        rpe_pairs(np.tile(np.eye(4), (5, 1, 1)), 3, all_pairs=True), [[0, 3], [1, 4]]
    )
    # Estimate rotating 1 degree per frame more than a static ground truth: 1 degree, 0 m per pair.
    n = 6
    gt = np.tile(np.eye(4), (n, 1, 1))
    est = gt.copy()
    for i in range(n):
        c, s = np.cos(np.deg2rad(i)), np.sin(np.deg2rad(i))
        est[i, :2, :2] = [[c, -s], [s, c]]
    r = rpe(est, gt)
    np.testing.assert_allclose(r.rot_errors_deg, 1.0, rtol=1e-12)
    np.testing.assert_allclose(r.trans_errors, 0.0, atol=1e-15)


def _random_trajectory(rng, n=40):
    from scipy.spatial.transform import Rotation

    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    return T


def _random_sim3(seed, with_scale):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    S = np.eye(4)
    S[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    S[:3, 3] = rng.normal(scale=100, size=3)
    return S, (float(np.exp(rng.uniform(-3, 3))) if with_scale else 1.0)


def _transform(T, S, s):
    out = T.copy()
    out[:, :3, :3] = S[:3, :3] @ T[:, :3, :3]
    out[:, :3, 3] = s * T[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    return out


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), mode=st.sampled_from(["se3", "sim3"]))
def test_ate_invariant_under_transform_of_estimate(seed, mode):
    rng = np.random.default_rng(seed)
    gt = _random_trajectory(rng)
    est = gt.copy()
    est[:, :3, 3] += rng.normal(scale=0.3, size=(len(gt), 3))
    t = np.arange(len(gt), dtype=float)
    base = evaluate(from_poses(t, est), from_poses(t, gt), EvalOptions(align=mode))
    S, s = _random_sim3(seed + 1, with_scale=mode == "sim3")
    moved = evaluate(from_poses(t, _transform(est, S, s)), from_poses(t, gt), EvalOptions(align=mode))
    assert moved.ate.rmse == pytest.approx(base.ate.rmse, rel=1e-8)
    assert moved.rpe.trans.rmse == pytest.approx(base.rpe.trans.rmse, rel=1e-8)


def test_umeyama_recovers_similarity_and_rejects_static():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 3))
    S, s = _random_sim3(3, True)
    y = s * x @ S[:3, :3].T + S[:3, 3]
    R, t, c = umeyama(x, y, with_scale=True)
    np.testing.assert_allclose(R, S[:3, :3], atol=1e-10)
    assert c == pytest.approx(s, rel=1e-10)
    T = np.tile(np.eye(4), (5, 1, 1))
    with pytest.raises(TrajectoryError, match="does not move"):
        align(T, _random_trajectory(rng, 5), "sim3")
    assert ate_errors(T, T).max() == 0.0


def test_too_few_matches_and_no_overlap():
    T = np.tile(np.eye(4), (10, 1, 1))
    T[:, 0, 3] = np.arange(10.0)
    T[:, 1, 3] = np.arange(10.0) ** 2
    gt = from_poses(np.arange(10.0), T)
    with pytest.raises(TrajectoryError, match="only 2 matched"):
        evaluate(from_poses([3.0, 4.0], T[:2]), gt)
    with pytest.raises(TrajectoryError, match=r"no matching timestamps.*0\.000000\.\.9\.000000.*`offset`"):
        associate(from_poses(np.arange(10.0) + 100, T), gt)
