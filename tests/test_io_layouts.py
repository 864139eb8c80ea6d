"""The layout readers' table and the EuRoC sensor.yaml parser."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_path
from nfvo.choices import LAYOUTS
from nfvo.errors import CalibrationError
from nfvo.io.layouts import READERS
from nfvo.io.layouts.euroc import read_sensor

# the first and last rows of T_BS in the real cam0/sensor.yaml of EuRoC V1_01
T_BS_ROW0 = [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]


def test_every_layout_has_a_reader():
    assert tuple(READERS) == LAYOUTS


def test_real_sensor_yaml():
    s = read_sensor(shared_path("euroc", "micro", "mav0", "cam0", "sensor.yaml"))
    assert s.K == (458.654, 457.296, 367.215, 248.375) and s.rate_hz == 20.0 and s.has_T_BS
    assert s.distortion[0] == "radtan"
    np.testing.assert_array_equal(s.distortion[1], [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    np.testing.assert_array_equal(s.T_BS[0], T_BS_ROW0)
    np.testing.assert_array_equal(s.T_BS[3], [0, 0, 0, 1])


def test_opencv_matrix_and_equidistant(tmp_path):
    """OpenCV's own YAML (``%YAML:1.0``, ``!!opencv-matrix``) and a fisheye model, written by hand."""
    p = tmp_path / "sensor.yaml"
    p.write_text("%YAML:1.0\n---\nT_BS: !!opencv-matrix\n  rows: 4\n  cols: 4\n  dt: d\n"
                 "  data: [0, -1, 0, 0.1,  1, 0, 0, 0.2,  0, 0, 1, 0.3,  0, 0, 0, 1]\n"
                 "camera_model: pinhole\nintrinsics: [300, 301, 160, 120]\n"
                 "distortion_model: equidistant\ndistortion_coefficients: [0.1, 0.01, 0.0, 0.0]\n")
    s = read_sensor(p)
    assert s.K == (300.0, 301.0, 160.0, 120.0) and s.distortion[0] == "equidistant" and s.rate_hz is None
    np.testing.assert_array_equal(s.T_BS[:3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(s.T_BS[:2, :2], [[0, -1], [1, 0]])


@pytest.mark.parametrize("text, match", [
    ("T_BS:\n  data: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]\n", "16 finite numbers"),
    ("T_BS:\n  data: [2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n", "not a rigid transform"),
    ("intrinsics: [1, 2, x]\n", "not a list of numbers"),
    ("intrinsics: [1, 2\n", "cannot parse"),
    ("distortion_model: omni\ndistortion_coefficients: [0.1]\n", "unsupported distortion_model"),
])
def test_bad_sensor_yaml_is_one_line(tmp_path, text, match):
    p = tmp_path / "sensor.yaml"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match) as info:
        read_sensor(p)
    assert "\n" not in str(info.value) and str(p) in str(info.value)
