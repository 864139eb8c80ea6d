"""A sweep of bad inputs (docs/BAD_INPUTS.md lists them): each gives one line on stderr, exit 2 (130 for Ctrl-C),
no traceback, leaves every input file as it was (checksums before and after) and writes no output, whole or
half. The inputs are tiny (a 6-frame 64x48 synthetic sequence, trajectories of a few lines)."""

from __future__ import annotations

import hashlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from nfvo.cli import cli

FAST = ["--set", "flow=dis-fast", "--scale", "gt", "--set", "max_pixels=300"]
CAM = ["--fov", "90"]


def _write(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)


def _png(shape=(48, 64), seed=0) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, shape, np.uint8)
    return cv2.imencode(".png", cv2.GaussianBlur(img, (5, 5), 2))[1].tobytes()


def _tum(rows) -> str:
    return "".join(" ".join(str(v) for v in row) + "\n" for row in rows)


GOOD_TUM = _tum([(i * 0.1, i, 0, 0, 0, 0, 0, 1) for i in range(6)])
KITTI_ROW = "1 0 0 {x} 0 1 0 0 0 0 1 0\n"


def _frames(lab: Path, name: str, files: dict) -> None:
    for fname, data in files.items():
        _write(lab / name / fname, data)


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    """Every bad input of the sweep, in one folder whose checksums each case compares."""
    lab = tmp_path_factory.mktemp("lab")
    r = CliRunner().invoke(cli, ["synth", str(lab / "seq"), "--frames", "6", "--size", "64x48", "--json"])
    assert r.exit_code == 0, r.output
    good = {f"{i}.png": _png(seed=i) for i in range(4)}
    _frames(lab, "garbage", {f"{i}.png": b"\x89PNG\r\n\x1a\n" + os.urandom(300) for i in range(4)})
    _frames(lab, "truncated", {**good, "0.png": good["0.png"][:100]})
    _frames(lab, "mixed", {**good, "2.png": _png((40, 64))})
    _frames(lab, "empty_frame", {**good, "1.png": b""})
    _frames(lab, "jpg_is_png", {f"{i}.jpg": v for i, v in enumerate(good.values())})
    _frames(lab, "gif_in_png", {**good, "3.png": b"GIF89a" + bytes(100)})
    (lab / "empty_dir").mkdir()
    _write(lab / "notes.txt", "".join(f"line {i} of prose\n" for i in range(100)))
    _write(lab / "blob.bin", os.urandom(4000))
    _write(lab / "text.mp4", "not a video at all\n" * 50)
    _write(lab / "one.png", good["0.png"])
    _write(lab / "good.txt", GOOD_TUM)
    _write(lab / "empty.txt", "")
    _write(lab / "nan.txt", GOOD_TUM.replace("3 0 0 0", "nan 0 0 0"))
    _write(lab / "inf.txt", GOOD_TUM.replace("3 0 0 0", "inf 0 0 0"))
    _write(lab / "seven.txt", _tum([(i * 0.1, i, 0, 0, 0, 0.5, 0.5) for i in range(6)]))
    _write(lab / "five.txt", _tum([(i * 0.1, i, 0, 0, 1) for i in range(6)]))
    _write(lab / "unsorted.txt", _tum([(t, 0, 0, 0, 0, 0, 0, 1) for t in (0.0, 0.2, 0.1, 0.3)]))
    _write(lab / "duplicates.txt", _tum([(t, x, 0, 0, 0, 0, 0, 1) for x, t in enumerate((0.0, 0.1, 0.1, 0.1))]))
    _write(lab / "zero_quat.txt", _tum([(i * 0.1, i, 0, 0, 0, 0, 0, 0) for i in range(6)]))
    _write(lab / "not_rotation.kitti", "2 0 0 0 0 1 0 0 0 0 1 0\n" * 4)
    _write(lab / "k10.kitti", "".join(KITTI_ROW.format(x=i) for i in range(10)))
    _write(lab / "k6.kitti", "".join(KITTI_ROW.format(x=i) for i in range(6)))
    _write(lab / "far.txt", _tum([(1305031102 + i * 0.1, i, 0, 0, 0, 0, 0, 1) for i in range(6)]))
    _write(lab / "short_times.txt", "0.0\n0.1\n")
    _write(lab / "sensor.yaml", "just: text\n")
    return lab


_SEQ = "{lab}/seq"
_OUT = "{out}/t.txt"
CASES = {
    # paths
    "missing sequence": ["track", "{lab}/nope", "--out", _OUT, *CAM],
    "missing sequence (info)": ["info", "{lab}/nope"],
    "missing estimate": ["eval", "{lab}/nope.txt", "{lab}/good.txt"],
    "missing ground truth": ["eval", "{lab}/good.txt", "{lab}/nope.txt"],
    "estimate is a folder": ["eval", "{lab}/empty_dir", "{lab}/good.txt"],
    "empty folder": ["track", "{lab}/empty_dir", "--out", _OUT, *CAM],
    "single image": ["track", "{lab}/one.png", "--out", _OUT, *CAM],
    "out is a folder": ["track", _SEQ, "--out", "{lab}/empty_dir", *FAST],
    "out under a file": ["track", _SEQ, "--out", "{lab}/good.txt/t.txt", *FAST],
    "missing --gt file": ["track", _SEQ, "--out", _OUT, "--gt", "{lab}/nope.txt", *FAST],
    "out replaces the ground truth": ["track", _SEQ, "--out", "{lab}/seq/pose_left.txt", *FAST],
    "nflow into the image folder": ["nflow", _SEQ, "--out", "{lab}/seq/image_left/f", "--method", "derivative"],
    "missing --gt-sensor": ["eval", "{lab}/good.txt", "{lab}/good.txt", "--gt-sensor", "{lab}/nope.yaml"],
    "--gt-sensor without T_BS": ["eval", "{lab}/good.txt", "{lab}/good.txt", "--gt-sensor", "{lab}/sensor.yaml"],
    # frames
    "every frame garbage": ["track", "{lab}/garbage", "--out", _OUT, *CAM],
    "truncated first frame": ["track", "{lab}/truncated", "--out", _OUT, *CAM, *FAST[:2]],
    "mixed frame sizes": ["track", "{lab}/mixed", "--out", _OUT, *CAM, *FAST[:2]],
    "zero-byte frame": ["track", "{lab}/empty_frame", "--out", _OUT, *CAM, *FAST[:2]],
    "PNG bytes named .jpg": ["info", "{lab}/jpg_is_png", *CAM],
    "GIF bytes named .png": ["info", "{lab}/gif_in_png", *CAM],
    "text file as sequence": ["track", "{lab}/notes.txt", "--out", _OUT, *CAM],
    "binary file as sequence": ["info", "{lab}/blob.bin", *CAM],
    "text named .mp4": ["info", "{lab}/text.mp4", *CAM],
    # trajectories
    **{what: ["eval", f"{{lab}}/{name}", "{lab}/good.txt"] for what, name in (
        ("prose as trajectory", "notes.txt"), ("binary as trajectory", "blob.bin"), ("empty trajectory", "empty.txt"),
        ("NaN in a pose", "nan.txt"), ("7 columns", "seven.txt"), ("5 columns", "five.txt"),
        ("unsorted stamps", "unsorted.txt"), ("duplicate stamps", "duplicates.txt"),
        ("zero quaternion", "zero_quat.txt"))},
    "inf in a pose": ["eval", "{lab}/good.txt", "{lab}/inf.txt"],
    "KITTI block not a rotation": ["eval", "{lab}/not_rotation.kitti", "{lab}/k6.kitti"],
    "untimed, different lengths": ["eval", "{lab}/k6.kitti", "{lab}/k10.kitti"],
    "no common timestamps": ["eval", "{lab}/far.txt", "{lab}/good.txt"],
    "times file too short": ["eval", "{lab}/k6.kitti", "{lab}/good.txt", "--est-times", "{lab}/short_times.txt"],
    "--gt-start on a timed file": ["eval", "{lab}/good.txt", "{lab}/k10.kitti", "--gt-start", "2"],
    "bad ground truth for track": ["track", _SEQ, "--out", _OUT, "--gt", "{lab}/nan.txt", *FAST],
    # options
    "--stride 0": ["track", _SEQ, "--out", _OUT, "--stride", "0"],
    "--fps -1": ["track", _SEQ, "--out", _OUT, "--fps", "-1", *FAST],
    "--fov 0": ["track", _SEQ, "--out", _OUT, "--fov", "0", *FAST],
    "--fov 200": ["info", _SEQ, "--fov", "200"],
    "--intrinsics 0": ["info", _SEQ, "--intrinsics", "0"],
    "--intrinsics 1,2,3": ["info", _SEQ, "--intrinsics", "1,2,3"],
    "--start past the end": ["track", _SEQ, "--out", _OUT, "--start", "100", *FAST],
    "--resize 0": ["info", _SEQ, "--resize", "0"],
    **{f"eval {flag} {value}": ["eval", "{lab}/good.txt", "{lab}/good.txt", flag, value] for flag, value in (
        ("--max-diff", "-1"), ("--fps", "0"), ("--align-first", "0"), ("--delta", "0"), ("--max-ate", "-1"))},
    "--set window=1": ["track", _SEQ, "--out", _OUT, "--set", "window=1"],
    "--set keep=0": ["track", _SEQ, "--out", _OUT, "--set", "keep=0"],
    "--set an unknown key": ["track", _SEQ, "--out", _OUT, "--set", "kep=0.5"],
    "--config a missing file": ["track", _SEQ, "--out", _OUT, "--config", "{out}/none.yaml"],
    "synth --frames 1": ["synth", "{out}/s", "--frames", "1"],
    "synth --size 8x8": ["synth", "{out}/s", "--size", "8x8", "--frames", "2"],
    "nflow --max-flow 0": ["nflow", _SEQ, "--out", "{out}/f", "--max-flow", "0"],
    "unknown option": ["track", _SEQ, "--out", _OUT, "--no-such-option"],
    "unknown command": ["trak", _SEQ],
}


def _digest(folder: Path) -> dict:
    return {p: hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def _assert_one_line_exit_2(r) -> str:
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith(("nfvo: warning:", "track:"))]
    assert len(lines) == 1 and lines[0].startswith("nfvo: error: "), r.stderr
    assert "Traceback" not in r.output
    return lines[0]


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input(lab, tmp_path, case):
    out = tmp_path / "out"
    out.mkdir()
    before = _digest(lab)
    r = CliRunner().invoke(cli, [a.format(lab=lab, out=out) for a in CASES[case]])
    _assert_one_line_exit_2(r)
    assert _digest(lab) == before, "an input file changed"
    assert not list(out.iterdir()), f"an output was written: {list(out.iterdir())}"
    assert not [p for p in lab.rglob("*") if p.name.startswith(".") or p.suffix in (".partial", ".lock")]


def test_sweep_is_at_least_forty_cases():
    assert len(CASES) >= 40


def test_a_finished_run_resumed_changes_nothing(lab, tmp_path):
    out = tmp_path / "t.txt"
    args = ["track", str(lab / "seq"), "--out", str(out), *FAST]
    assert CliRunner().invoke(cli, args).exit_code == 0
    before = out.read_bytes()
    r = CliRunner().invoke(cli, [*args, "--resume"])
    assert r.exit_code == 0 and "already complete" in r.stdout and out.read_bytes() == before, r.output
    _assert_one_line_exit_2(CliRunner().invoke(cli, [*args[:-2], "--set", "max_pixels=200", "--stop", "4",
                                                      "--resume"]))
    assert out.read_bytes() == before


def test_a_second_run_on_the_same_output_is_refused(lab, tmp_path):
    out = tmp_path / "t.txt"
    (tmp_path / "t.txt.lock").write_text(f"{os.getpid()} {socket.gethostname()}")  # a live owner: this test
    line = _assert_one_line_exit_2(CliRunner().invoke(cli, ["track", str(lab / "seq"), "--out", str(out), *FAST]))
    assert "is writing this output" in line and not out.exists()


@pytest.fixture(scope="module")
def long_run(tmp_path_factory) -> tuple[Path, bytes]:
    """A 60-frame sequence (long enough to be interrupted mid-run) and the bytes of its uninterrupted track."""
    tmp = tmp_path_factory.mktemp("long")
    seq, full = tmp / "long", tmp / "full.txt"
    r = CliRunner().invoke(cli, ["synth", str(seq), "--frames", "60", "--size", "64x48", "--json"])
    assert r.exit_code == 0, r.output
    assert CliRunner().invoke(cli, ["track", str(seq), "--out", str(full), *FAST]).exit_code == 0
    return seq, full.read_bytes()


def _start_and_signal(seq: Path, out: Path, sig: int) -> subprocess.CompletedProcess:
    """Start ``nfvo track`` in a process of its own, send ``sig`` once a few poses and a checkpoint are on disk,
    wait for it."""
    cmd = [sys.executable, "-m", "nfvo", "track", str(seq), "--out", str(out), *FAST, "--set", "prefetch=false"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    # SIGINT at its default in the child: a test run from a background job inherits it ignored, and then Python
    # installs no KeyboardInterrupt handler and the run ignores the Ctrl-C
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    state, partial = (out.with_name(out.name + suffix) for suffix in (".partial.state.json", ".partial"))
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        if state.exists() and partial.exists() and partial.read_text().count("\n") > 8:  # well into the run
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"the run ended before it could be interrupted: {proc.communicate()}"
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGKILL, -signal.SIGKILL)])
def test_interrupted_or_killed_then_resumed_gives_the_same_bytes(long_run, tmp_path, sig, code):
    seq, full = long_run
    out = tmp_path / "t.txt"
    p = _start_and_signal(seq, out, sig)
    assert p.returncode == code, p.stderr
    if sig == signal.SIGINT:
        lines = [ln for ln in p.stderr.splitlines() if ln.startswith("nfvo:")]
        assert len(lines) == 1 and "--resume" in lines[0] and "Traceback" not in p.stderr, p.stderr
    assert not out.exists() and out.with_name("t.txt.partial").exists()
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(out), *FAST, "--resume"])
    assert r.exit_code == 0 and "resumed after" in r.stdout, r.output
    assert out.read_bytes() == full
