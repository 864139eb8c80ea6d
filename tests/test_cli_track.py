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

from nfvo.cli import cli
from nfvo.io.trajectory import read_trajectory

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "tartanair_p000_val"
CALIB = ["--fx", "160", "--fy", "160", "--cx", "159.75", "--cy", "119.75"]
FAST = ["--flow", "dis-fast", "--scale", "gt", "--max-pixels", "600"]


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
        assert float(row["scale"]) >= 0 and row["init"] in ("search", "previous", "posenet", "none")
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
    _bad(["track", str(EXAMPLE), *CALIB, "--weights", str(junk), "--out", str(out)], out)
    _bad(["track", str(EXAMPLE), *CALIB, "--init", "posenet", "--posenet-weights", str(junk), "--out", str(out)],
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
    r = CliRunner().invoke(cli, ["track", str(EXAMPLE), "--out", str(out), *CALIB, "--init", "essential",
                                 "--flow", "dis-fast", "--scale", "none", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    assert summary["inits"].get("essential", 0) > 0
    assert np.isfinite(read_trajectory(out, "tum").poses).all()
