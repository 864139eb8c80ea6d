"""Nothing lost, nothing silently wrong: outputs never replace inputs, wrong matches are refused, garbage input
says so. Tiny synthetic sequences (64x48) keep every test well under a few seconds."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ROOT
from nfvo.cli import cli

FAST = ["--set", "flow=dis-fast", "--scale", "gt", "--set", "max_pixels=300"]


def _run(args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _one_line_error(r, *needles):
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith(("nfvo: warning:", "track:"))]
    assert len(lines) == 1 and lines[0].startswith("nfvo: error: "), r.stderr
    assert "Traceback" not in r.output
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _digest(folder: Path) -> dict:
    return {p: hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def synth(path: Path, *extra) -> Path:
    r = _run(["synth", path, "--frames", "6", "--size", "64x48", "--json", *extra])
    assert r.exit_code == 0, r.output
    return path


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    return synth(tmp_path_factory.mktemp("seq") / "s")


@pytest.fixture(scope="module")
def kitti(tmp_path_factory) -> Path:
    """A 30-frame KITTI-layout sequence 07 with times.txt and poses/07.txt."""
    root = tmp_path_factory.mktemp("kitti") / "k"
    r = _run(["synth", root, "--layout", "kitti", "--frames", "30", "--size", "96x40", "--kitti-sequence", "07",
              "--json"])
    assert r.exit_code == 0, r.output
    return root


# 1. outputs never replace an input ------------------------------------------------------------------------

@pytest.mark.parametrize("args, needle", [
    (["track", "{s}", "--out", "{s}/pose_left.txt", *FAST], "ground truth"),
    (["track", "{s}", "--out", "{s}/image_left/000009_left.png", *FAST], "image folder"),
    (["track", "{s}", "--out", "{s}/nfvo_synth.json", *FAST], "nfvo_synth.json"),
    (["pose", "{s}", "--out", "{s}/pose_left.txt", *FAST], "ground truth"),
    (["track", "{s}", "--out", "{tmp}/t.txt", "--plot", "{s}/image_left/p.png", *FAST], "--plot"),
    (["eval", "{s}/pose_left.txt", "{s}/pose_left.txt", "--save-aligned", "{s}/pose_left.txt"], "replace EST"),
    (["nflow", "{s}", "--out", "{s}", "--method", "derivative", "--force"], "delete the input"),
    (["nflow", "{s}", "--out", "{s}/depth_left/f", "--method", "derivative"], "depth folder"),
    (["synth", "{s}/image_left/new", "--frames", "2", "--size", "64x48", "--textures", "{s}"], "--textures"),
])
def test_outputs_never_replace_an_input(seq, tmp_path, args, needle):
    before = _digest(seq)
    r = _run([a.format(s=seq, tmp=tmp_path) for a in args])
    _one_line_error(r, needle)
    assert _digest(seq) == before and not (tmp_path / "t.txt").exists()


def test_force_writes_over_an_input_file(tmp_path):
    s = synth(tmp_path / "s")
    r = _run(["track", s, "--out", s / "pose_left.txt", "--force", "--set", "flow=dis-fast"])
    assert r.exit_code == 0, r.output


# 2. association that can be wrong is refused; 7. track --gt and eval print the same figures -------------------

def test_untimed_rows_of_different_lengths_are_refused_and_gt_start_places_them(kitti, tmp_path):
    est = tmp_path / "a.kitti"
    gt = kitti / "poses" / "07.txt"
    est.write_text("".join(gt.read_text().splitlines(keepends=True)[10:20]))
    _one_line_error(_run(["eval", est, gt]), "--gt-start", "10 poses", "30")
    d = json.loads(_run(["eval", est, gt, "--gt-start", "10", "--json"]).stdout)
    assert d["matched"] == 10 and d["ate"]["rmse"] < 1e-6  # rows 10..19 against frames 10..19: exact


def test_kitti_output_records_its_frames_and_eval_scores_what_track_scored(kitti, tmp_path):
    out, gt = tmp_path / "a.kitti", kitti / "poses" / "07.txt"
    r = _run(["track", kitti / "sequences" / "07", "--start", "10", "--stop", "25", "--format", "kitti", "--out", out,
              "--gt", gt, *FAST, "--json"])
    assert r.exit_code == 0, r.output
    tracked = json.loads(r.stdout)["eval"]
    record = json.loads((tmp_path / "a.kitti.json").read_text())
    assert record["first_frame"] == 10 and record["stride"] == 1 and record["frames"] == list(range(10, 25))
    e = json.loads(_run(["eval", out, gt, "--json"]).stdout)
    assert e["matched"] == tracked["matched"] == 15
    assert e["ate"]["rmse"] == pytest.approx(tracked["ate"]["rmse"], rel=1e-12)
    out.write_text(out.read_text() + out.read_text().splitlines(keepends=True)[-1])  # a row the record lacks
    _one_line_error(_run(["eval", out, gt]), "a.kitti.json", "another run")


def test_track_gt_and_eval_use_one_tolerance_on_tum(tmp_path):
    s = synth(tmp_path / "t", "--layout", "tum")
    gt = s / "groundtruth.txt"
    lines = gt.read_text().splitlines(keepends=True)
    for i in (4, 6):  # two ground-truth stamps 15 ms off their frames: inside 20 ms, outside 10 ms
        t, rest = lines[i].split(" ", 1)
        lines[i] = f"{float(t) + 0.015:.6f} {rest}"
    gt.write_text("".join(lines))
    out = tmp_path / "t.txt"
    r = _run(["track", s, "--out", out, "--gt", gt, "--set", "flow=dis-fast", "--json"])
    assert r.exit_code == 0, r.output
    tracked = json.loads(r.stdout)["eval"]
    e = json.loads(_run(["eval", out, gt, "--json"]).stdout)
    assert tracked["matched"] == e["matched"] == 4
    assert tracked["ate"]["rmse"] == pytest.approx(e["ate"]["rmse"], rel=1e-12)


# 3. matplotlib is installed with the package; 9. the plot path is checked before the run ---------------------

def test_matplotlib_is_a_dependency_of_the_package():
    text = (ROOT / "pyproject.toml").read_text()
    if sys.version_info >= (3, 11):
        import tomllib

        deps = tomllib.loads(text)["project"]["dependencies"]
    else:
        deps = text.split("dependencies = [", 1)[1].split("]", 1)[0].split(",")
    assert any(d.strip().strip('"').startswith("matplotlib") for d in deps)


@pytest.mark.parametrize("plot, needle", [("blocker/p.png", "is a file"), ("p.txt", "suffix"), ("t.txt", "both")])
def test_plot_path_is_checked_before_the_run(seq, tmp_path, plot, needle):
    (tmp_path / "blocker").write_text("")
    out = tmp_path / "t.txt"
    r = _run(["track", seq, "--out", out, "--gt", seq / "pose_left.txt", "--plot", tmp_path / plot, *FAST])
    _one_line_error(r, needle)
    assert not out.exists() and not list(tmp_path.glob("t.txt*"))


# 4. garbage frames ------------------------------------------------------------------------------------------

def _frames(folder: Path, images) -> Path:
    folder.mkdir()
    for i, img in enumerate(images):
        cv2.imwrite(str(folder / f"{i:03d}.png"), img)
    return folder


def test_a_repeated_frame_or_noise_measures_nothing(seq, tmp_path):
    frame = cv2.imread(str(seq / "image_left" / "000000_left.png"))
    rng = np.random.default_rng(0)
    for name, images in (("same", [frame] * 5), ("noise", [rng.integers(0, 255, (48, 64), np.uint8)
                                                           for _ in range(5)])):
        out = tmp_path / f"{name}.txt"
        r = _run(["track", _frames(tmp_path / name, images), "--fov", "90", "--set", "flow=dis-fast", "--out", out])
        _one_line_error(r, "nothing could be measured")
        assert not list(tmp_path.glob(f"{name}.txt*"))


def test_a_mostly_static_run_is_warned_and_json_carries_it(seq, tmp_path):
    frames = [cv2.imread(str(p)) for p in sorted((seq / "image_left").glob("*.png"))]
    folder = _frames(tmp_path / "f", [frames[0]] * 4 + frames[1:3])
    r = _run(["track", folder, "--fov", "90", "--set", "flow=dis-fast", "--out", tmp_path / "t.txt", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert "mostly static" in r.stderr and d["static_fraction"] == pytest.approx(3 / 5)
    assert any("mostly static" in w for w in d["warnings"])


# 5. a file is a video only when it is one -------------------------------------------------------------------

def test_a_text_file_is_not_a_video(tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("".join(f"line {i} of some notes\n" for i in range(200)))
    _one_line_error(_run(["info", notes, "--fov", "70"]), "not a video", "--layout video")
    fake = tmp_path / "one.mp4"  # a video extension, but one PNG inside
    ok, png = cv2.imencode(".png", np.zeros((48, 64), np.uint8))
    fake.write_bytes(png.tobytes())
    _one_line_error(_run(["info", fake, "--fov", "70"]), "not a video")


# 6. a decode failure keeps the run; headers are checked without --check ---------------------------------------

def test_a_corrupt_frame_late_in_a_run_keeps_it_for_resume_skip_bad(tmp_path):
    s = tmp_path / "s"
    assert _run(["synth", s, "--frames", "24", "--size", "64x48", "--json"]).exit_code == 0
    bad = s / "image_left" / "000018_left.png"
    bad.write_bytes(bad.read_bytes()[:200])  # a truncated PNG: the header is fine, the data is not
    out = tmp_path / "t.txt"
    args = ["track", s, "--out", out, *FAST]
    _one_line_error(_run(args), "000018_left.png", "--resume", "--skip-bad")
    assert (tmp_path / "t.txt.partial").exists() and (tmp_path / "t.txt.partial.state.json").exists()
    r = _run([*args, "--resume", "--skip-bad"])
    assert r.exit_code == 0, r.output
    assert "resumed after" in r.stdout and len(out.read_text().splitlines()) == 1 + 23


def test_info_checks_every_frame_header_without_check(seq, tmp_path):
    s = tmp_path / "s"
    s.mkdir()
    for p in seq.rglob("*"):
        if p.is_file():
            (s / p.relative_to(seq)).parent.mkdir(parents=True, exist_ok=True)
            (s / p.relative_to(seq)).write_bytes(p.read_bytes())
    (s / "image_left" / "000003_left.png").write_bytes(b"GIF89a" + bytes(200))
    _one_line_error(_run(["info", s]), "000003_left.png", "not a PNG")


# 8. tables outside a terminal --------------------------------------------------------------------------------

def test_tables_outside_a_terminal_keep_whole_rows(seq, tmp_path):
    est = tmp_path / "a_long_name_for_an_estimated_trajectory_file.txt"
    assert _run(["track", seq, "--out", est, *FAST]).exit_code == 0
    r = _run(["eval", est, seq / "pose_left.txt"])
    assert r.exit_code == 0, r.output
    row = next(ln for ln in r.stdout.splitlines() if "RPE trans (m)" in ln)
    assert row.count("│") == 8  # the metric and its six figures on one line
    title = r.stdout.splitlines()[0]
    assert "matched" in title and "RPE Δ" in title


# 10. the smaller ones ---------------------------------------------------------------------------------------

def test_resuming_a_finished_run_says_so(seq, tmp_path):
    out = tmp_path / "t.txt"
    assert _run(["track", seq, "--out", out, *FAST]).exit_code == 0
    r = _run(["track", seq, "--out", out, *FAST, "--resume"])
    assert r.exit_code == 0 and "already complete" in r.stdout and "nan" not in r.stdout, r.output


def test_seven_columns_say_a_tum_line_has_eight(tmp_path):
    bad = tmp_path / "t.txt"
    bad.write_text("".join(f"{i * 0.1:.1f} {i} 0 0 0 0 0\n" for i in range(5)))
    _one_line_error(_run(["eval", bad, bad]), "TUM file needs 8")


def test_kitti_top_view_is_the_ground_plane():
    from nfvo.io.trajectory import Trajectory
    from nfvo.metrics.plots import top_view_axes

    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, 1, 3] = np.linspace(0, 3, 5)  # climbing (y is down in camera axes) more than it turns
    T[:, 2, 3] = np.linspace(0, 10, 5)
    T[:, 0, 3] = np.linspace(0, 1, 5)
    assert top_view_axes(Trajectory(np.arange(5.0), T, "kitti", None, np.arange(5))) == (0, 2)
    assert top_view_axes(Trajectory(np.arange(5.0), T, "tum")) == (1, 2)  # z-up worlds: the widest plane


def test_eval_plot_time_axis_is_real_time_with_a_times_file(kitti, tmp_path):
    from nfvo.io.trajectory import read_trajectory
    from nfvo.metrics.evaluate import evaluate
    from nfvo.metrics.plots import time_axis

    gt_path, times = kitti / "poses" / "07.txt", kitti / "sequences" / "07" / "times.txt"
    gt = read_trajectory(gt_path, "kitti", times_path=times)
    est = read_trajectory(gt_path, "kitti")
    _, label = time_axis(evaluate(est, gt))
    assert "frame index" not in label
    _, label = time_axis(evaluate(est, read_trajectory(gt_path, "kitti")))
    assert "frame index" in label


def test_tum_folder_without_rgb_txt_says_so(tmp_path):
    s = synth(tmp_path / "t", "--layout", "tum")
    (s / "rgb.txt").unlink()
    _one_line_error(_run(["info", s]), "without rgb.txt")


def test_untimed_against_timed_hint_names_the_times_file_not_an_offset(kitti, tmp_path):
    est = tmp_path / "a.kitti"
    est.write_text("".join((kitti / "poses" / "07.txt").read_text().splitlines(keepends=True)[:12]))
    gt = tmp_path / "gt.txt"
    gt.write_text("".join(f"{1305031102 + i * 0.1:.4f} {i} 0 0 0 0 0 1\n" for i in range(30)))
    line = _one_line_error(_run(["eval", est, gt]), "--est-times", "--fps")
    assert "--offset" not in line


@pytest.mark.parametrize("command", ["track", "pose", "nflow", "eval"])
def test_help_says_missing_folders_are_created(command):
    r = _run([command, "--help"])
    assert r.exit_code == 0 and "folders are created" in " ".join(r.output.split())


@pytest.mark.parametrize("args", [["track", "x", "--oot", "y"], ["trak"], ["eval"], ["info", ".", "--stride", "0"]])
def test_usage_errors_are_one_line(args):
    _one_line_error(_run(args), "--help")
