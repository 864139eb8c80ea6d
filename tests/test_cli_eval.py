"""``nfvo eval`` end to end: JSON schema, gates and exit codes, bad input, plot and aligned output."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import shared_path
from nfvo.cli import cli

STATS = {"rmse", "mean", "median", "std", "min", "max"}


def _run(*args):
    return CliRunner().invoke(cli, ["eval", *map(str, args)])


def _fr1():
    return shared_path("trajectories", "freiburg1_xyz-rgbdslam.txt"), shared_path(
        "trajectories", "freiburg1_xyz-groundtruth.txt"
    )


def test_json_schema_and_values():
    est, gt = _fr1()
    r = _run(est, gt, "--json", "--align", "se3")
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["matched"] == 785 and d["align"]["mode"] == "se3" and d["align"]["scale"] == 1.0
    for key in ("ate", "rpe_trans", "rpe_rot"):
        assert set(d[key]) >= STATS and all(isinstance(v, float) for v in d[key].values())
    assert d["kitti"] is None
    # `evo_ape tum gt est -a` prints rmse 0.013470 (all figures are checked to 1e-6 in test_metrics)
    assert d["ate"]["rmse"] == pytest.approx(0.013470, abs=5e-7)


def test_kitti_json_and_table():
    est = shared_path("trajectories", "kitti_odom", "example_1", "10.txt")
    gt = shared_path("trajectories", "kitti_odom", "gt_poses", "10.txt")
    d = json.loads(_run(est, gt, "--json", "--kitti", "--align", "none").output)
    assert d["kitti"]["t_rel"] == pytest.approx(2.293174110927859, rel=1e-9)
    assert d["kitti"]["r_rel"] == pytest.approx(0.3693346740063347, rel=1e-9)
    r = _run(est, gt, "--kitti")
    assert r.exit_code == 0 and "t_rel" in r.output and "ATE (m)" in r.output


def test_gates_exit_codes():
    est, gt = _fr1()
    ok = _run(est, gt, "--max-ate", "1", "--max-rpe-trans", "1", "--max-rpe-rot", "10")
    assert ok.exit_code == 0
    bad = _run(est, gt, "--max-ate", "0.001", "--json")
    assert bad.exit_code == 1
    assert "gate failed: ATE RMSE" in bad.stderr and "> 0.001 m" in bad.stderr
    assert json.loads(bad.stdout)["ate"]["rmse"] > 0.001
    k = _run(
        shared_path("trajectories", "KITTI_00_ORB.txt"),
        shared_path("trajectories", "KITTI_00_gt.txt"),
        "--max-t-rel",
        "0.1",
    )
    assert k.exit_code == 1 and "KITTI t_rel" in k.stderr


def _write(path, text):
    path.write_text(text)
    return path


def _tum(n, dt=0.1, t0=0.0, static=False):
    rows = []
    for i in range(n):
        x = 0.0 if static else float(i)
        y = 0.0 if static else float(i * i) / 10
        rows.append(f"{t0 + i * dt:.6f} {x} {y} 0 0 0 0 1")
    return "\n".join(rows) + "\n"


@pytest.mark.parametrize(
    "est_text, gt_text, extra, match",
    [
        (None, _tum(10), (), "no such file"),
        ("", _tum(10), (), "empty"),
        ("0 1 2 3 0 0 0 1\n0.1 a 2 3 0 0 0 1\n", _tum(10), (), "not a number"),
        ("0 1 2 3 0 0 0\n", _tum(10), ("--format", "tum"), "7 columns"),
        ("0 1 2 nan 0 0 0 1\n", _tum(10), (), "NaN"),
        ("0 1 2 3 0 0 0 0\n", _tum(10), (), "zero quaternion"),
        (_tum(10) + "0.05 1 1 1 0 0 0 1\n", _tum(10), (), ":11: timestamp 0.050000 is before the previous"),
        (_tum(10, t0=50.0), _tum(10), (), r"no matching timestamps.*--offset"),
        (_tum(2), _tum(10), (), "only 2 matched"),
        (_tum(10, static=True), _tum(10), ("--align", "sim3"), "does not move"),
        (_tum(10), _tum(10), ("--align", "se3", "--align-origin"), "cannot be combined"),
        (_tum(10), _tum(10), ("--max-ate", "-1"), "--max-ate must be >= 0, got -1"),
        (_tum(10), _tum(10), ("--max-rpe-rot", "-0.5"), "--max-rpe-rot must be >= 0"),
        (_tum(10), _tum(10), ("--max-t-rel", "-2"), "--max-t-rel must be >= 0"),
        (_tum(10), _tum(10), ("--max-diff", "-0.01"), "--max-diff must be >= 0"),
    ],
)
def test_bad_input_exit_2_one_line_nothing_written(tmp_path, est_text, gt_text, extra, match):
    est = tmp_path / "est.txt"
    if est_text is not None:
        _write(est, est_text)
    gt = _write(tmp_path / "gt.txt", gt_text)
    out_png, out_txt = tmp_path / "out" / "p.png", tmp_path / "out" / "a.txt"
    r = _run(est, gt, *extra, "--plot", out_png, "--save-aligned", out_txt)
    assert r.exit_code == 2, r.output
    err = r.stderr.strip()
    assert err.startswith("nfvo: error:") and "\n" not in err and "Traceback" not in r.output

    assert re.search(match, err), err
    assert not out_png.exists() and not out_txt.exists()
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_kitti_on_a_short_path_gives_ate_rpe_and_says_why_there_is_no_kitti_figure(tmp_path):
    est, gt = _write(tmp_path / "e.txt", _tum(10)), _write(tmp_path / "g.txt", _tum(10))
    length = sum(np.hypot(1.0, (2 * i + 1) / 10) for i in range(9))  # x = i, y = i^2 / 10: 12.6 m of path
    r = _run(est, gt, "--kitti", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["kitti"] is None and f"({length:.1f} m over" in d["kitti_absent"]
    assert "shortest KITTI segment (100 m)" in d["kitti_absent"]
    assert d["matched"] == 10 and d["ate"]["rmse"] < 1e-9
    table = _run(est, gt, "--kitti")
    assert table.exit_code == 0 and "ATE (m)" in table.output and "KITTI: no figure" in table.output
    gate = _run(est, gt, "--max-t-rel", "5")
    assert gate.exit_code == 1 and "KITTI t_rel not computed" in gate.stderr


def test_save_aligned_as_kitti(tmp_path):
    """The aligned estimate as KITTI rows: 12 numbers, the 3x4 block of the TUM file's poses."""
    from nfvo.io.trajectory import read_trajectory

    est = shared_path("trajectories", "kitti_odom", "example_1", "10.txt")
    gt = shared_path("trajectories", "kitti_odom", "gt_poses", "10.txt")
    k, t = tmp_path / "a_kitti.txt", tmp_path / "a_tum.txt"
    assert _run(est, gt, "--save-aligned", k, "--aligned-format", "kitti").exit_code == 0
    assert _run(est, gt, "--save-aligned", t).exit_code == 0
    rows = np.loadtxt(k)
    assert rows.shape == (1201, 12)
    np.testing.assert_allclose(rows.reshape(-1, 3, 4), read_trajectory(t, "tum").poses[:, :3, :], atol=1e-9)
    d = json.loads(_run(k, gt, "--align", "none", "--json").stdout)
    aligned = json.loads(_run(est, gt, "--json").stdout)
    assert d["matched"] == 1201 and d["ate"]["rmse"] == pytest.approx(aligned["ate"]["rmse"], rel=1e-9)


def test_usage_error_is_exit_2():
    est, gt = _fr1()
    assert _run(est, gt, "--align", "bogus").exit_code == 2


def test_plot_and_save_aligned(tmp_path):
    pytest.importorskip("matplotlib")
    est, gt = _fr1()
    png, aligned = tmp_path / "eval.png", tmp_path / "aligned.txt"
    r = _run(est, gt, "--plot", png, "--save-aligned", aligned, "--json")
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000
    # the saved estimate is already aligned: scoring it with no alignment gives the same ATE
    d = json.loads(r.stdout)
    d2 = json.loads(_run(aligned, gt, "--align", "none", "--json").stdout)
    assert d2["matched"] == d["matched"]
    assert d2["ate"]["rmse"] == pytest.approx(d["ate"]["rmse"], rel=1e-7)
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


def test_eval_does_not_import_heavy_modules():
    est, gt = shared_path("trajectories", "KITTI_00_ORB.txt"), shared_path("trajectories", "KITTI_00_gt.txt")
    code = (
        "import sys\nfrom nfvo.cli import cli\n"
        f"try:\n    cli(['eval', {str(est)!r}, {str(gt)!r}, '--kitti', '--json'], prog_name='nfvo')\n"
        "except SystemExit:\n    pass\n"
        "heavy = [m for m in ('torch', 'cv2', 'matplotlib', 'scipy') if m in sys.modules]\n"
        "print('HEAVY', heavy, file=sys.stderr)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "HEAVY []" in p.stderr, p.stderr
    assert json.loads(p.stdout)["matched"] == 4541
    assert np.isfinite(json.loads(p.stdout)["kitti"]["t_rel"])


# ----------------------------------------------------------------------------------------------- KITTI clocks

KITTI_STEP = 0.1036576  # s: a real times.txt runs at ~9.65 Hz, not the nominal 10 Hz


@pytest.fixture(scope="module")
def kitti_run(tmp_path_factory):
    """A synthetic KITTI sequence with a 9.65 Hz times.txt, and an estimate as `nfvo track` writes it: the
    sequence's (times.txt) timestamps, the ground-truth poses at half scale (Sim(3) alignment undoes that)."""
    from nfvo.io.sequences import open_sequence
    from nfvo.io.trajectory import from_poses, write_trajectory
    from nfvo.synth.layouts import synthesize

    root = tmp_path_factory.mktemp("kitti")
    res = synthesize(root / "k", "kitti", profile="driving", frames=160, size=(96, 32), seed=1)
    seq_dir = res.path / "sequences" / "00"
    (seq_dir / "times.txt").write_text("".join(f"{i * KITTI_STEP:.6e}\n" for i in range(160)))
    seq = open_sequence(seq_dir)
    assert seq.timestamps[-1] == pytest.approx(159 * KITTI_STEP) and seq.gt_frames == 160
    est = seq.ground_truth.poses.copy()
    est[:, :3, 3] *= 0.5
    est_path = root / "traj.txt"
    write_trajectory(est_path, from_poses(seq.timestamps, est), "tum")
    sub_path = root / "traj_from_20.txt"
    write_trajectory(sub_path, from_poses(seq.timestamps[20:], est[20:]), "tum")
    return est_path, sub_path, res.path / "poses" / "00.txt", seq_dir / "times.txt"


def test_kitti_ground_truth_without_times_meets_a_timed_estimate_row_by_row(kitti_run):
    est, _, gt, _ = kitti_run
    r = _run(est, gt, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["matched"] == 160 and d["associated_by"] == "index"
    assert d["ate"]["rmse"] < 1e-9 and d["align"]["scale"] == pytest.approx(2.0, rel=1e-9)
    assert "row by row" in r.stderr and "--gt-times" in r.stderr


def test_kitti_gt_times_match_by_time(kitti_run):
    est, sub, gt, times = kitti_run
    for path, n in ((est, 160), (sub, 140)):
        d = json.loads(_run(path, gt, "--gt-times", times, "--json").stdout)
        assert d["matched"] == n and d["associated_by"] == "time" and d["ate"]["rmse"] < 1e-9


def test_time_association_dropping_most_poses_is_refused(kitti_run, tmp_path):
    """140 poses stamped by times.txt against 160 rows at frame / 10 Hz: few stamps meet, so no score."""
    _, sub, gt, _ = kitti_run
    out = tmp_path / "a.txt"
    r = _run(sub, gt, "--save-aligned", out)
    assert r.exit_code == 2, r.output
    err = r.stderr.strip()
    assert err.startswith("nfvo: error: only ") and "\n" not in err and "--gt-times" in err, err
    assert not out.exists()


# ----------------------------------------------------------------------------------------------- EuRoC frames


def test_euroc_gt_sensor_scores_what_track_scores(tmp_path):
    """`nfvo eval EST data.csv --gt-sensor sensor.yaml` scores against the camera-frame ground truth that
    `nfvo track --gt data.csv` uses (body poses times T_BS); without it, the body frame (evo's default)."""
    from scipy.spatial.transform import Rotation

    from nfvo.io.sequences import open_sequence
    from nfvo.io.trajectory import from_poses, read_trajectory, write_trajectory
    from nfvo.metrics.evaluate import EvalOptions, evaluate

    root = shared_path("euroc", "micro")
    gt_csv = root / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    sensor = root / "mav0" / "cam0" / "sensor.yaml"
    seq = open_sequence(root, gt=gt_csv)
    # an estimate that walks 2 cm/frame along the camera's x and yaws 1 deg/frame, with 2 mm noise, half scale
    P = seq.ground_truth.poses.copy()
    for i in range(len(P)):
        D = np.eye(4)
        D[:3, :3] = Rotation.from_rotvec([0.0, np.radians(1.0) * i, 0.0]).as_matrix()
        D[0, 3] = 0.02 * i
        P[i] = P[i] @ D
    P[:, :3, 3] += np.random.default_rng(0).normal(scale=0.002, size=(len(P), 3))
    P[:, :3, 3] *= 0.5
    est = tmp_path / "est.txt"
    write_trajectory(est, from_poses(seq.timestamps, P), "tum")
    for align in ("sim3", "none"):
        track_side = evaluate(read_trajectory(est, "tum"), seq.ground_truth, EvalOptions(align=align))
        cam = json.loads(_run(est, gt_csv, "--gt-sensor", sensor, "--align", align, "--json").stdout)
        body = json.loads(_run(est, gt_csv, "--align", align, "--json").stdout)
        assert cam["matched"] == track_side.matched == 30
        for key, stats in (("ate", track_side.ate), ("rpe_trans", track_side.rpe.trans),
                           ("rpe_rot", track_side.rpe.rot)):
            assert cam[key]["rmse"] == pytest.approx(stats.rmse, rel=1e-12, abs=1e-15), key
        assert abs(body["rpe_rot"]["rmse"] - cam["rpe_rot"]["rmse"]) > 1e-4
    # unaligned, the body frame lies T_BS's 6.8 cm away from the camera
    assert abs(body["ate"]["rmse"] - cam["ate"]["rmse"]) > 0.03


def test_gt_sensor_errors(tmp_path):
    est, gt = _fr1()
    r = _run(est, gt, "--gt-sensor", tmp_path / "nope.yaml")
    assert r.exit_code == 2 and "no such sensor.yaml" in r.stderr
    (tmp_path / "s.yaml").write_text("rate_hz: 20\n")
    r = _run(est, gt, "--gt-sensor", tmp_path / "s.yaml")
    assert r.exit_code == 2 and "no T_BS" in r.stderr and "\n" not in r.stderr.strip()
