"""Trajectory readers/writers: real files, round trips of every format, bad input, association."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import shared_path
from nfvo.errors import TrajectoryError
from nfvo.io.association import associate
from nfvo.io.trajectory import (
    FORMATS,
    detect_format,
    from_poses,
    read_trajectory,
    write_trajectory,
)


def _random_poses(rng, n):
    from scipy.spatial.transform import Rotation

    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    T[:, :3, 3] = rng.normal(scale=50, size=(n, 3))
    return T


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 30), fmt=st.sampled_from(FORMATS))
def test_write_read_round_trip(tmp_path_factory, seed, n, fmt):
    rng = np.random.default_rng(seed)
    t = 1.3e9 + np.cumsum(rng.uniform(0.01, 1.0, size=n)) if fmt in ("tum", "euroc") else np.arange(n) / 10.0
    traj = from_poses(t, _random_poses(rng, n), fmt)
    path = tmp_path_factory.mktemp("rt") / (
        "traj.csv" if fmt == "euroc" else "pose_left.txt" if fmt == "tartanair" else "traj.txt"
    )
    write_trajectory(path, traj, fmt)
    assert detect_format(path) == fmt
    back = read_trajectory(path, fps=10.0)
    assert back.format == fmt and len(back) == n
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-12)
    np.testing.assert_allclose(back.timestamps, traj.timestamps, atol=1e-6 if fmt == "euroc" else 1e-9)


def test_real_files_and_conventions():
    kitti = read_trajectory(shared_path("trajectories", "KITTI_00_gt.txt"))
    assert (kitti.format, len(kitti), kitti.timed) == ("kitti", 4541, False)
    assert kitti.length_m == pytest.approx(3724.187, abs=1e-3)
    timed = read_trajectory(
        shared_path("trajectories", "KITTI_00_gt.txt"),
        times_path=shared_path("trajectories", "KITTI_00_gt_times.txt"),
    )
    assert timed.timed and timed.timestamps[1] == pytest.approx(0.1037359)
    euroc = read_trajectory(shared_path("trajectories", "V102_groundtruth.csv"))
    assert euroc.format == "euroc" and euroc.timestamps[0] == pytest.approx(1403715524.907143168)
    # q_RS is w x y z in the csv: first row 0.161996 0.789985 -0.205376 0.554528
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat([0.789985, -0.205376, 0.554528, 0.161996]).as_matrix()
    np.testing.assert_allclose(euroc.poses[0, :3, :3], R, atol=1e-5)
    np.testing.assert_allclose(euroc.positions[0], [0.515356, 1.996773, 0.971104])
    # 13-column KITTI (frame index first) keeps its frame numbers
    ex = read_trajectory(shared_path("trajectories", "kitti_odom", "example_0", "09.txt"))
    assert ex.frames[0] == 2 and ex.timestamps[0] == pytest.approx(0.2)


def test_tartanair_ned_to_camera():
    p = shared_path("tartanair", "P000", "pose_left.txt")
    tr = read_trajectory(p)
    raw = np.loadtxt(p)
    assert tr.format == "tartanair" and len(tr) == len(raw)
    # camera x = NED y (right), y = NED z (down), z = NED x (forward)
    np.testing.assert_allclose(tr.positions, raw[:, [1, 2, 0]], atol=1e-12)
    # the camera looks along its own z: in NED the body x axis is forward
    from scipy.spatial.transform import Rotation

    fwd_ned = Rotation.from_quat(raw[:, 3:7]).as_matrix()[:, :, 0]
    np.testing.assert_allclose(tr.poses[:, :3, 2], fwd_ned[:, [1, 2, 0]], atol=1e-12)


def test_duplicate_timestamps_keep_the_later(tmp_path):
    p = tmp_path / "d.txt"
    p.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n2.0 2 0 0 0 0 0 1\n3.0 3 0 0 0 0 0 1\n")
    warnings = []
    tr = read_trajectory(p, warn=warnings.append)
    assert tr.positions[:, 0].tolist() == [0.0, 2.0, 3.0]
    assert len(warnings) == 1 and "line 2" in warnings[0]


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty"),
        ("# only a comment\n", "empty"),
        ("0 1 2 3 0 0 0 1\n1 1 2 x 0 0 0 1\n", r":2: not a number: 'x'"),
        ("0 1 2 3 0 0 0 1\n1 1 2 3 0 0 1\n", r":2: 7 columns"),
        ("0 1 2 3 4\n", "cannot tell the format"),
        ("0 1 2 nan 0 0 0 1\n", ":1: NaN or infinite"),
        ("0 1 2 3 0 0 0 1\n1 1 2 inf 0 0 0 1\n", ":2: NaN or infinite"),
        ("0 1 2 3 0 0 0 0\n", ":1: zero quaternion"),
        ("0 1 2 3 0 0 0 2\n", r":1: non-unit \(norm 2\)"),
        ("0 1 2 3 0 0 0 1\n2 1 2 3 0 0 0 1\n1 1 2 3 0 0 0 1\n", ":3: timestamp 1.000000 is before"),
        ("1 0 0 0 0 1 0 0 0 0 2 0\n", "not a rotation"),
    ],
)
def test_bad_input_one_line_errors(tmp_path, text, match):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(TrajectoryError, match=match) as info:
        read_trajectory(p)
    assert "\n" not in str(info.value)


def test_near_unit_quaternion_normalised_with_warning(tmp_path):
    p = tmp_path / "q.txt"
    p.write_text("0 1 2 3 0 0 0 1.01\n1 1 2 3 0 0 0 1\n")
    warnings = []
    tr = read_trajectory(p, warn=warnings.append)
    np.testing.assert_allclose(tr.poses[0, :3, :3], np.eye(3))
    assert len(warnings) == 1 and "normalised" in warnings[0]


def test_missing_file():
    with pytest.raises(TrajectoryError, match="no such file"):
        read_trajectory("/nonexistent/traj.txt")


def test_associate_matches_evo_and_is_one_to_one():
    sync = pytest.importorskip("evo.core.sync")
    gt = read_trajectory(shared_path("trajectories", "fr2_desk_groundtruth.txt"))
    est = read_trajectory(shared_path("trajectories", "fr2_desk_ORB.txt"))
    for offset, max_diff in ((0.0, 0.01), (0.013, 0.02)):
        a = associate(est, gt, max_diff=max_diff, offset=offset)
        i_short, i_long = sync.matching_time_indices(est.timestamps, gt.timestamps, max_diff, -offset)
        np.testing.assert_array_equal(a.est_idx, i_short)
        np.testing.assert_array_equal(a.gt_idx, i_long)
        assert len(np.unique(a.gt_idx)) == len(a)
    # two GT stamps (the shorter side) competing for one estimated pose: only the closer keeps it
    g = from_poses([0.995, 1.004], np.tile(np.eye(4), (2, 1, 1)))
    e = from_poses([1.0, 2.0, 3.0], np.tile(np.eye(4), (3, 1, 1)))
    a = associate(e, g)
    assert a.est_idx.tolist() == [0] and a.gt_idx.tolist() == [1]


def test_associate_by_frame_index():
    gt = read_trajectory(shared_path("trajectories", "kitti_odom", "gt_poses", "09.txt"))
    est = read_trajectory(shared_path("trajectories", "kitti_odom", "example_0", "09.txt"))
    a = associate(est, gt)
    assert a.by == "index" and len(a) == len(est)
    np.testing.assert_array_equal(gt.frames[a.gt_idx], est.frames)


def test_timed_estimate_meets_untimed_ground_truth_by_nominal_time():
    """An output of TartanAir frames 80-99 (stamped 8.0-9.9 s) must meet rows 80-99, not rows 0-19."""
    gt = read_trajectory(shared_path("tartanair", "P000", "pose_left.txt"))
    est = from_poses(np.arange(80, 100) * 0.1, gt.poses[80:100])
    a = associate(est, gt)
    assert a.by == "time"
    assert a.gt_idx.tolist() == list(range(80, 100))


def test_untimed_kitti_meets_a_timed_trajectory_of_equal_length_row_by_row(tmp_path):
    T = np.tile(np.eye(4), (30, 1, 1))
    T[:, 0, 3] = np.arange(30.0)
    kitti = tmp_path / "gt.txt"
    write_trajectory(kitti, from_poses(np.arange(30.0), T), "kitti")
    gt = read_trajectory(kitti)
    assert not gt.timed
    timed = from_poses(np.arange(30) * 0.1036576, T)
    a = associate(timed, gt)
    assert a.by == "index" and a.est_idx.tolist() == a.gt_idx.tolist() == list(range(30)) and "row by row" in a.note
    # fewer poses: back to the nominal frame / 10 Hz clock, which only meets where the two clocks agree
    b = associate(from_poses(timed.timestamps[5:], T[5:]), gt)
    assert b.by == "time" and len(b) < 10


@pytest.mark.parametrize("t0", [0.0, 1305031229.0, 1403715274.0])
def test_tenth_of_a_second_timestamps_are_written_and_read_back_exactly(tmp_path, t0):
    """At epoch scale a float64 holds 1403715274.1 as ...0999999046; it must print as .100000000."""
    t = t0 + np.arange(30) / 10
    T = np.tile(np.eye(4), (30, 1, 1))
    tum, euroc = tmp_path / "t.txt", tmp_path / "e.csv"
    write_trajectory(tum, from_poses(t, T), "tum")
    write_trajectory(euroc, from_poses(t, T), "euroc")
    stamps = [line.split()[0] for line in tum.read_text().splitlines()[1:]]
    assert stamps[1] == f"{t0 + 0.1:.1f}00000000" and all(s.endswith("00000000") for s in stamps)
    ns = [line.split(",")[0] for line in euroc.read_text().splitlines()[1:]]
    assert ns[1] == str(int(t0) * 10**9 + 10**8)
    np.testing.assert_array_equal(read_trajectory(tum).timestamps, t)
    np.testing.assert_array_equal(read_trajectory(euroc).timestamps, t)


def test_euroc_nanoseconds_become_the_nearest_float64_seconds():
    from fractions import Fraction

    path = shared_path("trajectories", "V102_groundtruth.csv")
    ns = [int(line.split(",")[0]) for line in path.read_text().splitlines() if line[:1].isdigit()]
    tr = read_trajectory(path)
    assert len(tr) == len(ns)
    assert [float(Fraction(n, 10**9)) for n in ns] == tr.timestamps.tolist()


@pytest.mark.parametrize("name", ["gt.txt", "gt.csv"])
def test_comma_separated_tum_is_tum_not_euroc(tmp_path, name):
    src = shared_path("trajectories", "freiburg1_xyz-groundtruth.txt")
    lines = src.read_text().splitlines()
    commas = tmp_path / name
    commas.write_text("\n".join(ln if ln.startswith("#") else ",".join(ln.split()) for ln in lines) + "\n")
    assert detect_format(commas) == "tum"
    a, b = read_trajectory(commas), read_trajectory(src)
    assert a.format == "tum" and len(a) == len(b) == 3000
    np.testing.assert_array_equal(a.timestamps, b.timestamps)
    np.testing.assert_array_equal(a.poses, b.poses)


def test_euroc_detection_keeps_real_and_written_files(tmp_path):
    assert detect_format(shared_path("trajectories", "V102_groundtruth.csv")) == "euroc"
    assert detect_format(shared_path("euroc", "micro", "mav0", "state_groundtruth_estimate0", "data.csv")) == "euroc"
    written = tmp_path / "small.txt"  # nfvo's EuRoC writer from 0 s: small nanoseconds, but its header says so
    write_trajectory(written, from_poses(np.arange(5) / 10, np.tile(np.eye(4), (5, 1, 1))), "euroc")
    assert detect_format(written) == "euroc"
