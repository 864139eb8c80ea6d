"""`nfvo track` and `nfvo pose` end to end on the shipped example: outputs, --gt/--plot, JSON, bad input."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import EXAMPLE, EXAMPLE_CALIB, example_images, write_frames
from nfvo.cli import cli
from nfvo.io.trajectory import read_trajectory

CALIB = ["--intrinsics", ",".join(str(v) for v in EXAMPLE_CALIB.values())]
FAST = ["--set", "flow=dis-fast", "--scale", "gt", "--set", "max_pixels=600"]


def _run(args):
    return CliRunner().invoke(cli, args, catch_exceptions=False)


def test_track_example_with_gt_plot_and_json(tmp_path):
    out, plot = tmp_path / "traj.txt", tmp_path / "traj.png"
    gt = EXAMPLE / "pose_left.txt"
    r = _run(["track", str(EXAMPLE), *CALIB, *FAST, "--out", str(out), "--gt", str(gt), "--plot", str(plot),
              "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["frames"] == 20 and d["pairs"] == 19 and d["eval"]["matched"] == 20
    assert set(d["stage_ms"]) >= {"read", "flow", "sample", "init", "solve", "write"}
    assert sum(d["policies"].values()) == 19
    traj = read_trajectory(out, "tum")
    np.testing.assert_allclose(traj.poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(traj.timestamps, np.arange(20) / 10.0)
    assert np.isfinite(traj.poses).all()
    # the same figures as `nfvo eval` on the written file
    e = json.loads(_run(["eval", str(out), str(gt), "--json"]).stdout)
    assert e["ate"]["rmse"] == pytest.approx(d["eval"]["ate"]["rmse"], rel=1e-12)
    assert d["eval"]["ate"]["rmse"] < 0.5  # the sample moves ~1 m: a sane trajectory, not a guess
    assert plot.stat().st_size > 10_000
    assert not list(tmp_path.glob("*.partial*"))


def test_pose_csv_and_json(tmp_path):
    out = tmp_path / "rel.csv"
    r = _run(["pose", str(EXAMPLE), *CALIB, *FAST, "--gt", str(EXAMPLE / "pose_left.txt"), "--stop", "6",
              "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 5 and rows[0]["index0"] == "0" and rows[0]["index1"] == "1"
    for row in rows:
        V = np.array([float(row[k]) for k in ("vx", "vy", "vz")])
        assert row["policy"] != "solved" or abs(np.linalg.norm(V) - 1) < 1e-6
        starts = ("essential", "rotation", "previous")  # a start the layer did not improve on is kept as itself
        assert float(row["scale"]) >= 0 and row["init"] in (*starts, "search", "none", *(f"{s}-kept" for s in starts))
    assert json.loads(r.stdout)["pairs"][0].keys() == rows[0].keys()


def _bad(args, out: Path):
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("nfvo: warning:")]
    assert len(lines) == 1 and lines[0].startswith("nfvo: error:"), r.stderr
    assert "Traceback" not in r.output
    assert not out.exists() and not list(out.parent.glob(out.name + "*"))


def test_bad_input_one_line_exit_2_no_output(tmp_path):
    out = tmp_path / "o" / "traj.txt"
    _bad(["track", str(tmp_path / "missing"), *CALIB, "--out", str(out)], out)
    unreadable = tmp_path / "unreadable"
    unreadable.mkdir()
    (unreadable / "000000.png").write_bytes(b"not a png")
    (unreadable / "000001.png").write_bytes(b"not a png")
    _bad(["track", str(unreadable), *CALIB, "--out", str(out)], out)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00junk")
    _bad(["track", str(EXAMPLE), *CALIB, "--set", f"flow_weights={junk}", "--out", str(out)], out)
    _bad(["track", str(EXAMPLE), *CALIB, "--config", "paper", "--set", f"posenet_weights={junk}", "--out", str(out)],
         out)
    mixed = tmp_path / "mixed"
    shutil.copytree(EXAMPLE / "image_left", mixed)
    img = cv2.imread(str(mixed / "000005_left.png"))
    cv2.imwrite(str(mixed / "000005_left.png"), cv2.resize(img, (160, 120)))
    _bad(["track", str(mixed), "--layout", "folder", *CALIB, "--scale", "none", "--out", str(out)], out)
    _bad(["track", str(EXAMPLE), *CALIB, "--scale", "gt", "--layout", "folder", "--out", str(out)], out)


def test_choices_module_imports_no_numpy():
    """The one list of choices is what --help reads: it must load without NumPy or torch."""
    import subprocess
    import sys

    code = "import sys, nfvo.choices, nfvo.cli; print('numpy' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_track_with_essential_start_on_the_example(tmp_path):
    out = tmp_path / "traj.txt"
    r = CliRunner().invoke(cli, ["track", str(EXAMPLE), "--out", str(out), *CALIB, "--set", "init=essential",
                                 "--set", "flow=dis-fast", "--scale", "none", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    assert summary["inits"].get("essential", 0) > 0
    assert np.isfinite(read_trajectory(out, "tum").poses).all()


def test_an_output_another_live_run_holds_is_refused_and_a_dead_runs_lock_is_taken_over(tmp_path):
    import os
    import socket

    out = tmp_path / "same.txt"
    lock = tmp_path / "same.txt.lock"
    lock.write_text(f"{os.getpid()} {socket.gethostname()}")  # a live process (this one) is writing OUT
    args = ["track", str(EXAMPLE), *CALIB, *FAST, "--gt", str(EXAMPLE / "pose_left.txt"), "--stop", "4",
            "--out", str(out)]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2 and "is writing this output" in r.stderr, r.output
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert lock.read_text() == f"{os.getpid()} {socket.gethostname()}"  # the holder's lock is left alone
    assert not out.exists() and not list(tmp_path.glob("same.txt.partial*"))
    # a lock left by a killed run (its process is gone) is taken over
    lock.write_text(f"{2**22 + os.getpid()} {os.uname().nodename}")
    r = _run(args)
    assert r.exit_code == 0 and not lock.exists()
    assert len(read_trajectory(out, "tum")) == 4


def test_total_failure_is_an_error_not_identity_poses(tmp_path):
    black = np.zeros((240, 320, 3), np.uint8)
    folder = write_frames(tmp_path / "frames", [black] * 6)
    out = tmp_path / "traj.txt"
    r = CliRunner().invoke(cli, ["track", str(folder), "--fov", "90", "--set", "flow=dis-fast", "--out", str(out)])
    assert r.exit_code == 2 and "no pair of the sequence could be measured" in r.stderr, r.output
    assert not out.exists() and not list(tmp_path.glob("traj.txt*"))


def test_pose_counts_are_what_was_written(tmp_path):
    images = example_images(10)
    folder = write_frames(tmp_path / "frames", images)
    (folder / "000004.png").write_bytes(b"not a png")  # one unreadable frame, skipped
    out = tmp_path / "traj.txt"
    r = CliRunner().invoke(cli, ["track", str(folder), *CALIB, "--set", "flow=dis-fast", "--skip-bad", "--out", str(out),
                                 "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["poses"] == len(read_trajectory(out, "tum")) == 9 and d["frames"] == 10
    assert "wrote 9 poses for 10 selected frames" in r.stderr
    r = CliRunner().invoke(cli, ["track", str(EXAMPLE), *CALIB, "--set", "flow=dis-fast", "--start", "17",
                                 "--out", str(out), "--json"])
    assert json.loads(r.stdout)["poses"] == len(read_trajectory(out, "tum")) == 3


def test_kitti_format_output_reads_back(tmp_path):
    tum, kitti = tmp_path / "t.txt", tmp_path / "k.txt"
    for out, fmt in ((tum, "tum"), (kitti, "kitti")):
        r = _run(["track", str(EXAMPLE), *CALIB, *FAST, "--gt", str(EXAMPLE / "pose_left.txt"), "--stop", "6",
                  "--format", fmt, "--out", str(out)])
        assert r.exit_code == 0, r.output
    a, b = read_trajectory(tum, "tum"), read_trajectory(kitti, "kitti")
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-12)
    assert len(kitti.read_text().split("\n")[0].split()) == 12


def test_kitti_output_with_a_skipped_frame_is_evaluated_by_its_frame_record(tmp_path):
    folder = write_frames(tmp_path / "frames", example_images(8))
    (folder / "000003.png").write_bytes(b"not a png")  # a gap: KITTI rows alone cannot say where
    out = tmp_path / "k.txt"
    gt = EXAMPLE / "pose_left.txt"
    r = CliRunner().invoke(cli, ["track", str(folder), *CALIB, *FAST, "--skip-bad", "--format", "kitti",
                                 "--gt", str(gt), "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    record = json.loads((tmp_path / "k.txt.json").read_text())
    assert d["poses"] == 7 and record["frames"] == [0, 1, 2, 4, 5, 6, 7] and d["eval"]["matched"] == 7
    e = json.loads(CliRunner().invoke(cli, ["eval", str(out), str(gt), "--json"]).stdout)
    assert e["matched"] == 7 and e["ate"]["rmse"] == d["eval"]["ate"]["rmse"]


def test_outside_a_terminal_progress_is_plain_lines_before_the_end(tmp_path):
    import subprocess
    import sys

    deep = tmp_path / ("a-rather-long-folder-name-" * 4) / "traj.txt"
    cmd = [sys.executable, "-m", "nfvo", "track", str(EXAMPLE), *CALIB, "--set", "flow=dis-fast", "--out", str(deep)]
    p = subprocess.run(cmd, capture_output=True, text=True, env={**__import__("os").environ, "COLUMNS": "80"})
    assert p.returncode == 0, p.stderr
    progress = [ln for ln in p.stderr.splitlines() if ln.startswith("track: ")]
    assert len(progress) >= 3 and "/20 frames" in progress[0]  # a line every tenth of the run
    assert str(deep) in p.stdout  # the summary is not wrapped in mid-path


def test_ctrl_c_exits_130_and_says_how_to_resume(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    # the 20 example frames forwards and backwards, 3 times: the run still has most of its frames to go when
    # the signal comes, however slow the machine (on 20 frames a starved test could signal a finished run)
    frames = tmp_path / "frames"
    frames.mkdir()
    images = sorted((EXAMPLE / "image_left").glob("*.png"))
    order = [*range(20), *range(18, 0, -1)] * 2
    for k, i in enumerate(order[:60]):
        (frames / f"{k:06d}.png").symlink_to(images[i])
    out = tmp_path / "traj.txt"
    # Ctrl-C's KeyboardInterrupt, which Python installs only where SIGINT was not ignored before it started (a
    # script's background job, such as a CI runner's, ignores it)
    main = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler); from nfvo.cli import main; main()"
    cmd = [sys.executable, "-c", main, "track", str(frames), *CALIB, "--set", "flow=dis-fast", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    partial = tmp_path / "traj.txt.partial"
    deadline = time.monotonic() + 120  # a loaded machine takes long to start torch and fill the window
    while time.monotonic() < deadline and proc.poll() is None:
        if partial.exists() and len(partial.read_text().splitlines()) > 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, err
    assert "--resume" in err and "Aborted" not in err and "Traceback" not in err
    assert 3 < len(partial.read_text().splitlines()) < 60
    r = _run(["track", str(frames), *CALIB, "--set", "flow=dis-fast", "--out", str(out), "--resume"])
    assert r.exit_code == 0 and len(read_trajectory(out, "tum")) == 60


def test_pose_summary_is_words_not_a_dict(tmp_path):
    r = _run(["pose", str(EXAMPLE), *CALIB, *FAST, "--gt", str(EXAMPLE / "pose_left.txt"), "--stop", "5",
              "--out", str(tmp_path / "rel.csv")])
    assert r.exit_code == 0 and "{" not in r.stdout and "solved" in r.stdout
