"""``nfvo nflow`` and ``nfvo train nflow`` driven through click on small sequences written here."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import sinusoid_texture
from nfvo.cli import cli


def texture(shift, h=48, w=64, seed=0):
    return np.clip(sinusoid_texture(shift, h, w, seed, amp_range=(8, 16)), 0, 255).astype(np.uint8)


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "seq"
    d.mkdir()
    for i in range(4):
        cv2.imwrite(str(d / f"{i:04d}.png"), texture((0.8 * i, -0.4 * i)))
    return d


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def test_classical_writes_one_field_per_pair(folder, tmp_path):
    out = tmp_path / "nf"
    r = run("nflow", folder, "--out", out, "--method", "classical", "--png", "--json")  # no intrinsics needed
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["pairs"] == 3
    for i in range(3):
        n = np.load(out / f"{i:06d}.npy")
        assert n.shape == (48, 64, 2) and n.dtype == np.float32
        img = cv2.imread(str(out / f"{i:06d}.png"))
        assert img.shape == (48, 64, 3) and img.max() > 0
    # the motion is (0.8, -0.4) px per frame: the normal flow is its projection on the gradient
    n = np.load(out / "000001.npy")[8:-8, 8:-8]
    g = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    proj = (g * np.array([0.8, -0.4])).sum(-1)
    strong = np.linalg.norm(n, axis=-1) > 0.05
    err = np.abs(np.linalg.norm(n, axis=-1)[strong] - np.abs(proj[strong]))  # images are 8-bit
    assert err.mean() < 0.02 and np.percentile(err, 99) < 0.05


def test_selection_names_files_from_zero(folder, tmp_path):
    out = tmp_path / "nf"
    r = run("nflow", folder, "--out", out, "--method", "dis-fast", "--start", 1, "--json", "--fov", "60")
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == ["000000.npy", "000001.npy"]


def test_nflownet_with_confidence(folder, tmp_path):
    out = tmp_path / "nf"
    r = run("nflow", folder, "--out", out, "--confidence", "--png", "--stop", 2, "--json", "--fov", "60")
    assert r.exit_code == 0, r.output
    conf = np.load(out / "000000_conf.npy")
    assert conf.shape == (48, 64) and conf.dtype == np.float32 and (conf > 0).all() and (conf <= 1).all()
    assert (out / "000000.png").is_file() and not (out / "000001.npy").exists()


def test_external_flow_confidence_comes_from_the_learned_scorer(folder, tmp_path):
    out = tmp_path / "nf"
    r = run("nflow", folder, "--out", out, "--method", "dis-fast", "--confidence", "--stop", 2, "--fov", "60")
    assert r.exit_code == 0, r.output
    conf = np.load(out / "000000_conf.npy")
    assert conf.shape == (48, 64) and (conf > 0).all() and (conf <= 1).all() and conf.std() > 0


def test_user_errors_are_one_line_exit_2(folder, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_text("junk")
    r = run("nflow", folder, "--out", tmp_path / "b", "--weights", bad, "--fov", "60")
    assert r.exit_code == 2 and "bad.pt" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "b" / "000000.npy").exists()
    r = run("nflow", folder, "--out", tmp_path / "c", "--start", 3, "--fov", "60")
    assert r.exit_code == 2 and "at least 2 frames" in r.output


def test_train_refuses_overlapping_splits(tmp_path):
    r = run("train", "nflow", "--out", tmp_path / "run", "--real", tmp_path, "--train-frames", 0, 90)
    assert r.exit_code == 2 and "overlap" in r.output


@pytest.mark.slow
def test_train_nflow_runs_and_resumes_on_synthetic_pairs(tmp_path):
    from nfvo.flow.nflownet import load_nflownet

    args = ("train", "nflow", "--out", tmp_path / "run", "--crop", 64, 96, "--batch", 2, "--json")
    r = run(*args, "--steps", 3)
    assert r.exit_code == 0, r.output
    r = run(*args, "--steps", 5, "--resume")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["steps"] == 5
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert rows[0].startswith("step,") and len(rows) == 6
    _, meta = load_nflownet(tmp_path / "run" / "nflownet.pt")
    assert meta["steps"] == 5


def test_non_empty_folder_is_refused_unless_forced(folder, tmp_path):
    """A second run into the same folder: refused (exit 2, one line, nothing touched); with --force the folder
    holds exactly the new run's files, none of the earlier run's pictures and confidences."""
    out = tmp_path / "nf"
    first = run("nflow", folder, "--out", out, "--method", "dis-fast", "--png", "--confidence", "--fov", "60",
                "--fps", "10", "--json")
    assert first.exit_code == 0, first.output
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert len(before) == 9
    r = CliRunner().invoke(cli, ["nflow", str(folder), "--out", str(out), "--method", "derivative", "--stop", "2",
                                 "--fov", "60", "--fps", "10"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    err = r.stderr.strip()
    assert err.startswith("nfvo: error:") and "\n" not in err and "not empty" in err and "--force" in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    forced = run("nflow", folder, "--out", out, "--method", "dis-fast", "--stop", "2", "--fov", "60", "--force",
                 "--json")
    assert forced.exit_code == 0, forced.output
    assert sorted(p.name for p in out.iterdir()) == ["000000.npy"]
    assert (out / "000000.npy").read_bytes() == before["000000.npy"]  # same method, same first pair
    assert not list(tmp_path.glob(".nf*"))  # no temporary folder left behind


def test_unwritable_output_folder_is_one_line_exit_2(folder, tmp_path):
    (tmp_path / "blocker").write_text("a file")
    r = CliRunner().invoke(cli, ["nflow", str(folder), "--out", str(tmp_path / "blocker" / "nf"), "--method",
                                 "derivative", "--fov", "60", "--fps", "10"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    err = r.stderr.strip()
    assert err.startswith("nfvo: error:") and "\n" not in err and "cannot write there" in err, err
