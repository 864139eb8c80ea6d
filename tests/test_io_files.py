"""Atomic outputs: the permissions a plain open()/mkdir() gives, one-line errors for unwritable targets."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import shared_path
from nfvo.cli import cli
from nfvo.errors import InputError
from nfvo.io.files import atomic_folder, atomic_path, atomic_write


@pytest.fixture
def umask():
    """Set the process umask for one test, and restore it."""
    old = os.umask(0o022)
    yield os.umask
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_outputs_honour_the_umask(tmp_path, umask, mask):
    umask(mask)
    with atomic_write(tmp_path / "a.txt") as fh:
        fh.write("x")
    with atomic_path(tmp_path / "b.npy") as tmp:
        np.save(tmp, np.zeros(2))
    with atomic_folder(tmp_path / "folder") as tmp:
        (tmp / "c.txt").write_text("y")
    open(tmp_path / "plain.txt", "w").close()
    (tmp_path / "plain").mkdir()
    assert _mode(tmp_path / "a.txt") == _mode(tmp_path / "b.npy") == _mode(tmp_path / "plain.txt") == 0o666 & ~mask
    assert _mode(tmp_path / "folder") == _mode(tmp_path / "plain") == 0o777 & ~mask
    assert (tmp_path / "folder" / "c.txt").read_text() == "y"


def test_a_replaced_file_keeps_its_mode(tmp_path, umask):
    target = tmp_path / "a.txt"
    target.write_text("old")
    os.chmod(target, 0o640)
    with atomic_write(target) as fh:
        fh.write("new")
    assert target.read_text() == "new" and _mode(target) == 0o640


def _blocked(tmp_path):
    """A path whose parent is a regular file: no one can create it, root included."""
    (tmp_path / "blocker").write_text("not a folder")
    return tmp_path / "blocker" / "sub"


def test_unwritable_targets_raise_input_error(tmp_path):
    where = _blocked(tmp_path)
    for ctx in (atomic_write(where / "a.txt"), atomic_path(where / "b.png"), atomic_folder(where / "d")):
        with pytest.raises(InputError, match=r"blocker/sub.*: cannot write there") as info:
            with ctx:
                pytest.fail("the body must not run")
        assert "\n" not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocker"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        with pytest.raises(InputError, match="cannot write there"):
            with atomic_write(ro / "a.txt") as fh:
                fh.write("x")
    finally:
        os.chmod(ro, 0o755)


def _one_line_exit_2(result, needle: str) -> None:
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert err.startswith("nfvo: error: ") and "\n" not in err and "Traceback" not in result.output, err
    assert needle in err and "cannot write there" in err, err


@pytest.mark.parametrize("flag", ["--plot", "--save-aligned"])
def test_eval_outputs_into_an_unwritable_folder(tmp_path, flag):
    est = shared_path("trajectories", "freiburg1_xyz-rgbdslam.txt")
    gt = shared_path("trajectories", "freiburg1_xyz-groundtruth.txt")
    target = _blocked(tmp_path) / "out.png"
    _one_line_exit_2(CliRunner().invoke(cli, ["eval", str(est), str(gt), flag, str(target)]), str(target))


def test_synth_into_an_unwritable_folder(tmp_path):
    target = _blocked(tmp_path) / "seq"
    r = CliRunner().invoke(cli, ["synth", str(target), "--frames", "2", "--size", "32x24"])
    _one_line_exit_2(r, str(target))


def test_image_file_checks_find_truncation_and_corruption(tmp_path):
    import cv2

    from nfvo.io.imagefile import header_size, problem, read_image

    img = np.random.default_rng(1).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    png, jpg = tmp_path / "a.png", tmp_path / "a.jpg"
    cv2.imwrite(str(png), img)
    cv2.imwrite(str(jpg), img)
    data = png.read_bytes()
    assert problem(data) is None and problem(jpg.read_bytes()) is None
    assert header_size(str(png)) == header_size(str(jpg)) == (80, 60)
    assert problem(data[:-12]) == "truncated PNG file"  # IEND cut off
    flipped = bytearray(data)
    flipped[60] ^= 0xFF  # inside IDAT
    assert "CRC error in its 'IDAT' chunk" in problem(bytes(flipped))
    assert "no IHDR" in problem(data[:8] + b" garbage")
    assert "truncated JPEG" in problem(jpg.read_bytes()[:-100])
    decoded, why = read_image(str(png))
    assert why == "" and np.array_equal(decoded, cv2.imread(str(png), cv2.IMREAD_UNCHANGED))
    assert read_image(str(tmp_path / "none.png")) == (None, "file is missing")
