"""``nfvo info``: JSON and table on the real pieces, one-line errors with exit 2, no torch at start-up."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ROOT, SHARED_DATA, shared_path
from nfvo.cli import cli

KEYS = {"layout", "frames", "width", "height", "fx", "fy", "cx", "cy", "fps", "has_gt", "gt_length_m"}


def _run(*args):
    return CliRunner().invoke(cli, ["info", *map(str, args)])


def _info_json(*args) -> dict:
    result = _run(*args, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def _assert_one_line_error(result, *needles):
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("nfvo: error: ")]
    assert len(errors) == 1 and errors[0] == lines[-1], result.stderr
    assert all(line.startswith("nfvo: warning: ") for line in lines[:-1]), result.stderr
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in errors[0], errors[0]


def _path_length(positions: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


def test_info_tartanair_json_and_resize():
    root = shared_path("tartanair", "P000")
    out = _info_json(root)
    assert KEYS <= out.keys()
    assert (out["layout"], out["frames"], out["width"], out["height"]) == ("tartanair", 100, 640, 480)
    assert (out["fx"], out["fy"], out["cx"], out["cy"]) == (320, 320, 320, 240)
    assert out["fps"] == pytest.approx(10.0) and out["has_gt"] and out["has_depth"]
    # NED -> camera is a rotation of axes: path length of the raw file's positions is the reference
    assert out["gt_length_m"] == pytest.approx(_path_length(np.loadtxt(root / "pose_left.txt")[:, :3]))
    half = _info_json(root, "--resize", "320", "--stop", "80", "--stride", "2")
    assert (half["width"], half["height"], half["fx"], half["cx"], half["frames"]) == (320, 240, 160, 159.75, 40)
    assert half["fps"] == pytest.approx(5.0)


def test_info_kitti_json_and_table():
    root = shared_path("kitti", "s1")
    result = _run(root, "--json")
    assert result.exit_code == 0
    out = json.loads(result.stdout)
    assert (out["layout"], out["frames"], out["width"], out["height"]) == ("kitti", 51, 1241, 376)
    assert (out["fx"], out["cy"]) == (718.856, 185.2157)
    gt = np.loadtxt(SHARED_DATA / "kitti" / "poses" / "s1.txt")
    assert out["gt_length_m"] == pytest.approx(_path_length(gt[:, [3, 7, 11]]))
    assert "times.txt" in result.stderr and "10 Hz" in result.stderr
    table = _run(root)
    assert table.exit_code == 0 and "kitti" in table.stdout and "718.856" in table.stdout


def test_info_euroc_json():
    out = _info_json(shared_path("euroc", "micro"))
    assert (out["layout"], out["frames"], out["width"], out["height"]) == ("euroc", 30, 752, 480)
    assert out["fps"] == pytest.approx(20.0, rel=1e-4) and out["has_gt"] and out["undistorted"]
    assert out["gt_length_m"] < 0.01  # the drone stands still in this piece
    sensor = shared_path("euroc", "micro", "mav0", "cam0", "sensor.yaml")
    assert out["gt_frame"] == f"camera frame (body poses times T_BS of {sensor})"
    assert _info_json(shared_path("kitti", "s1"))["gt_frame"] == "camera frame"


def _folder(tmp_path, n=4, size=(32, 24)):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.full((size[1], size[0]), 10 * i, np.uint8))
    return folder


def test_info_errors(tmp_path):
    _assert_one_line_error(_run(tmp_path / "missing"), "missing", "no such file")
    (tmp_path / "empty").mkdir()
    _assert_one_line_error(_run(tmp_path / "empty"), "empty", "no images")
    folder = _folder(tmp_path)
    _assert_one_line_error(_run(folder), "imgs", "--intrinsics", "--fov")
    cv2.imwrite(str(folder / "002.png"), np.zeros((20, 32), np.uint8))
    _assert_one_line_error(_run(folder, "--intrinsics", "30"), "002.png", "32x20", "same size")


def test_info_corrupt_frame_and_skip_bad(tmp_path):
    folder = _folder(tmp_path, n=5)
    (folder / "003.png").write_bytes(b"not a png")
    _assert_one_line_error(_run(folder, "--fov", "60", "--check"), "003.png", "--skip-bad")
    result = _run(folder, "--fov", "60", "--check", "--skip-bad", "--json")
    assert result.exit_code == 0 and "003.png" in result.stderr
    out = json.loads(result.stdout)
    assert out["frames_decoded"] == 4 and out["frames"] == 5


def test_info_gt_not_covering_frames_warns(tmp_path):
    folder = _folder(tmp_path, n=6)
    gt = tmp_path / "gt.txt"
    gt.write_text("".join(f"{0.1 * i:.1f} {i} 0 0 0 0 0 1\n" for i in range(3)))
    result = _run(folder, "--intrinsics", "30", "--gt", gt, "--json")
    assert result.exit_code == 0, result.output
    assert "covers 3 of 6 frames" in result.stderr
    out = json.loads(result.stdout)
    assert out["has_gt"] and out["gt_length_m"] == pytest.approx(2.0)


def test_info_does_not_import_torch():
    root = shared_path("tartanair", "P000")
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "nfvo", "info", str(root), "--json"],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    imported = {line.split("|")[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    assert "numpy" in imported and not any(m == "torch" or m.startswith("torch.") for m in imported)


def test_library_parameters_are_shown_as_flags():
    from nfvo.errors import as_flags

    assert as_flags("pass `skip_bad` or `max_width` (not `3`)") == "pass --skip-bad or --max-width (not `3`)"


def test_warnings_and_json_name_flags(tmp_path):
    folder = _folder(tmp_path)
    r = _run(folder, "--fov", "60")
    assert r.exit_code == 0 and "assuming 10 Hz (pass --fps)" in r.stderr and "`" not in r.stderr, r.stderr
    assert _info_json(folder, "--fov", "60")["warnings"] == [f"{folder}: no timestamps; assuming 10 Hz (pass --fps)"]


def _noise_folder(tmp_path, suffix: str, n: int = 4):
    """Noise frames (large files, so a cut lands inside the image data), the third cut to 60 %."""
    folder = tmp_path / f"noise_{suffix[1:]}"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:03d}{suffix}"), rng.integers(0, 256, (240, 320), dtype=np.uint8))
    cut = folder / f"002{suffix}"
    data = cut.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    return folder


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_truncated_image_gives_nfvo_s_line_only(tmp_path, suffix):
    """No decoder line (libpng's 'Read Error', libjpeg's 'Premature end') beside nfvo's own, in a real process."""
    folder = _noise_folder(tmp_path, suffix)
    for extra, rc, kind in (([], 2, "error"), (["--skip-bad"], 0, "warning")):
        args = ["info", str(folder), "--fov", "60", "--fps", "10", "--check", *extra]
        p = subprocess.run([sys.executable, "-m", "nfvo", *args], capture_output=True, text=True, timeout=120)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == rc and len(lines) == 1, p.stderr
        assert lines[0].startswith(f"nfvo: {kind}: ") and f"002{suffix}" in lines[0] and "truncated" in lines[0]
