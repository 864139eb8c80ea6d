"""The epipolar search of new points' inverse depths: rendered frames with exact depth, real TartanAir frames with
their depth maps and poses (the T_wc convention), no parallax, and a repeated texture that must not match."""

from __future__ import annotations

import numpy as np
import pytest

from nfvo.geometry import Camera
from nfvo.pose.direct import build_pyramid, select_points
from nfvo.pose.direct.depth_search import search_inverse_depths
from nfvo.synth.camera_paths import make_path
from nfvo.synth.render import render
from nfvo.synth.scenes import make_scene
from nfvo.synth.textures import make_bank

CAM = Camera(150.0, 150.0, 99.5, 74.5, 200, 150)
ZERO = np.zeros(2)


@pytest.fixture(scope="module")
def desk():
    """Four hand-held frames over a desk (~1-3 m, 0.1 m steps), exact poses, the last one's points and depths."""
    bank = make_bank(3, n=8, data_dir=None)
    path = make_path("handheld", 40, 4, speed=0.1, stretches=False)
    scene = make_scene("desk", path.poses[:, :3, 3], np.random.default_rng(4), len(bank), path.focus)
    poses = path.poses[10:14]
    views = [render(scene, bank, CAM, T, psf=1.0) for T in poses]
    uv = select_points(views[-1].image, block=8)
    depth = views[-1].depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    seen = np.isfinite(depth)
    return dict(pyramids=[build_pyramid(v.image, CAM) for v in views], poses=poses, uv=uv[seen],
                rho=1.0 / depth[seen])


def test_rendered_depths_are_measured_to_a_percent(desk):
    """The newest frame's points searched in the oldest (0.3 m back, lines of ~80 px over 0 .. 2x the deepest):
    two thirds found (0.67 measured), their median error under 1 % (0.6 %), and the wrong matches that pass
    the quality test (a tenth, measured) are what the window's outlier rejection is for."""
    s = search_inverse_depths(desk["pyramids"][3], desk["uv"], desk["poses"][3], ZERO, desk["pyramids"][0],
                              desk["poses"][0], ZERO, 2.0 * desk["rho"].max())
    found = np.isfinite(s.inv_depth)
    assert found.mean() > 0.6
    error = np.abs(s.inv_depth[found] / desk["rho"][found] - 1)
    assert np.median(error) < 0.01 and np.mean(error < 0.05) > 0.8
    assert np.isinf(s.std[~found]).all() and (s.length_px > 0).all()


def test_no_parallax_measures_nothing(desk):
    s = search_inverse_depths(desk["pyramids"][3], desk["uv"], desk["poses"][3], ZERO, desk["pyramids"][3],
                              desk["poses"][3], ZERO, 2.0 * desk["rho"].max())
    assert np.isnan(s.inv_depth).all() and np.isinf(s.std).all()
    assert np.allclose(s.length_px, 0.0)


def test_a_repeated_texture_is_not_matched():
    """Vertical stripes 6 px apart and a sideways step: every candidate 6 px away matches as well, so nothing is
    measured; the same step over a texture without repeats measures the plane's depth."""
    u = np.arange(CAM.width, dtype=np.float64)
    stripes = np.tile(128 + 60 * np.sin(2 * np.pi * u / 6.0), (CAM.height, 1))
    T_wh, T_wt = np.eye(4), np.eye(4)
    T_wt[0, 3] = 0.1  # the target 0.1 m to the right: a plane 2 m away moves 7.5 px left
    # points whose whole line (30 px to the left) lies inside the image: every repeat is a candidate
    uv = np.array([[x, y] for x in range(46, 190, 13) for y in range(20, 130, 17)], np.float64)
    host = build_pyramid(stripes, CAM)
    target = build_pyramid(np.roll(stripes, -8, axis=1), CAM)  # 7.5 px, rounded: only the repeats matter here
    s = search_inverse_depths(host, uv, T_wh, ZERO, target, T_wt, ZERO, 2.0)
    assert np.isnan(s.inv_depth).all()
    rng = np.random.default_rng(0)
    import cv2

    noise = cv2.GaussianBlur(rng.uniform(0, 255, (CAM.height, CAM.width + 40)), (0, 0), 1.5)
    shift = 0.1 * CAM.fx / 2.0  # px: 7.5, to the left (dst(u) = src(u + shift))
    M = np.float64([[1, 0, -shift], [0, 1, 0]])
    moved = cv2.warpAffine(noise, M, (CAM.width + 40, CAM.height), flags=cv2.INTER_CUBIC)
    s = search_inverse_depths(build_pyramid(noise[:, :CAM.width], CAM), uv, T_wh, ZERO,
                              build_pyramid(moved[:, :CAM.width], CAM), T_wt, ZERO, 2.0)
    found = np.isfinite(s.inv_depth)
    assert found.mean() > 0.8
    assert np.median(s.inv_depth[found]) == pytest.approx(0.5, rel=0.01)


def test_real_frames_measure_their_depth_maps(shared_data):
    """TartanAir P000: frame 20's points searched in frame 17 (0.24 m back) with the ground-truth poses agree
    with frame 20's depth map (metres) to a few percent (half found, median error 1.6 %, measured): the
    camera-to-world convention of the poses meets the search's."""
    from nfvo.io.sequences import open_sequence

    seq = open_sequence(shared_data("tartanair", "P000"), start=17, stop=21)
    frames = list(seq.frames())
    host, target = frames[-1], frames[0]
    cam = seq.camera
    uv = select_points(host.gray, block=16)
    z = host.depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    ok = np.isfinite(z) & (z < 100)
    uv, rho = uv[ok], 1.0 / z[ok]
    s = search_inverse_depths(build_pyramid(host.gray, cam), uv, host.gt_pose, ZERO, build_pyramid(target.gray, cam),
                              target.gt_pose, ZERO, 2.0 * rho.max())
    found = np.isfinite(s.inv_depth)
    assert found.mean() > 0.4
    error = np.abs(s.inv_depth[found] / rho[found] - 1)
    assert np.median(error) < 0.03 and np.mean(error < 0.05) > 0.75
