"""Direct (photometric) window and frame alignment: Jacobians against finite differences, recovery of steps and
depths on rendered frames with exact depth and poses, exposure changes, marginalisation against the batch
solve, degenerate inputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import LinAlgError

from nfvo.geometry import Camera, rotation_angle, so3_exp
from nfvo.pose.direct import (
    AlignOptions,
    DirectOptions,
    DirectWindow,
    Gauge,
    MotionPrior,
    Points,
    align_frame,
    build_pyramid,
    marginalize_frame,
    select_points,
    solve_window,
)
from nfvo.pose.direct.image import BORDER, sample
from nfvo.pose.direct.linalg import NormalEquations, marginalize, schur_solve
from nfvo.pose.direct.residuals import host_pattern, pair_terms, retract, with_jacobians
from nfvo.synth.camera_paths import make_path
from nfvo.synth.render import render
from nfvo.synth.scenes import make_scene
from nfvo.synth.textures import make_bank

CAM = Camera(150.0, 150.0, 99.5, 74.5, 200, 150)
FRAMES = 5


@pytest.fixture(autouse=True)
def one_blas_thread():
    """As the pipeline's stream does: OpenBLAS's spinning pool costs the small solves 6x on 2 busy cores."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


def _steps(poses):
    return np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)


@pytest.fixture(scope="module")
def desk():
    """Five hand-held frames over a desk (~1-3 m away, 0.1 m steps), their exact poses, and points hosted in
    every frame on its strongest-gradient pixels with the rendered inverse depth."""
    bank = make_bank(3, n=8, data_dir=None)
    path = make_path("handheld", 40, 4, speed=0.1, stretches=False)
    scene = make_scene("desk", path.poses[:, :3, 3], np.random.default_rng(4), len(bank), path.focus)
    poses = path.poses[10 : 10 + FRAMES]
    views = [render(scene, bank, CAM, T, psf=1.0) for T in poses]
    host, uv, rho = [], [], []
    for k, view in enumerate(views):
        px = select_points(view.image, block=8)
        depth = view.depth[px[:, 1].astype(int), px[:, 0].astype(int)]
        seen = np.isfinite(depth)
        host.append(np.full(seen.sum(), k))
        uv.append(px[seen])
        rho.append(1.0 / depth[seen])
    return dict(images=[v.image for v in views], poses=poses, host=np.concatenate(host), uv=np.concatenate(uv),
                rho=np.concatenate(rho))


def _perturbed_start(desk, seed=0):
    """Every step 5 % too long or short, every frame turned by 1 degree, inverse depths with 10 % noise."""
    rng = np.random.default_rng(seed)
    poses = desk["poses"].copy()
    for k in range(1, FRAMES):
        step = desk["poses"][k, :3, 3] - desk["poses"][k - 1, :3, 3]
        poses[k, :3, 3] = poses[k - 1, :3, 3] + step * (1 + rng.choice([-0.05, 0.05]))
        axis = rng.normal(size=3)
        poses[k, :3, :3] = desk["poses"][k, :3, :3] @ so3_exp(np.radians(1.0) * axis / np.linalg.norm(axis))[0]
    return poses, desk["rho"] * (1 + 0.1 * rng.normal(size=len(desk["rho"])))


def _window(desk, images, poses, rho):
    return DirectWindow(CAM, tuple(build_pyramid(im, CAM, 3) for im in images), poses, np.zeros((len(poses), 2)),
                        Points(desk["host"], desk["uv"], rho))


def _check_recovered(sol, desk):
    step_error = np.abs(_steps(sol.poses) / _steps(desk["poses"]) - 1)
    depth_error = np.median(np.abs(sol.inv_depth / desk["rho"] - 1))
    turn = rotation_angle(np.swapaxes(sol.poses[:, :3, :3], 1, 2) @ desk["poses"][:, :3, :3])
    assert sol.success, sol.reason
    assert step_error.max() < 0.005, step_error
    assert depth_error < 0.01
    assert np.degrees(turn).max() < 0.1
    return step_error, depth_error


# ------------------------------------------------------------------------------------------ Jacobians


@pytest.mark.parametrize("slope", [(2.0, 0.7), (-0.6, 1.8)])
def test_jacobians_match_finite_differences(slope):
    """On a linear ramp, bilinear sampling and central-difference gradients are exact, so the analytic
    Jacobians of every state must equal central finite differences of the residuals (sampled from float64 planes:
    the pyramid's float32 would round them to ~1e-5 grey levels, above a difference of 1e-6)."""
    cam = Camera(80.0, 80.0, 47.5, 35.5, 96, 72)
    v, u = np.mgrid[0:72, 0:96].astype(np.float64)
    host = build_pyramid(128 + 40 * np.sin(0.21 * u + 0.13 * v), cam, 1)
    target = build_pyramid(60 + slope[0] * u + slope[1] * v, cam, 1)
    target = dataclasses.replace(target, levels=tuple(level.astype(np.float64) for level in target.levels))
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(20, 76, 12), rng.uniform(20, 52, 12)], 1)
    xbar, I, ok = host_pattern(host, 0, uv)
    rho = rng.uniform(0.2, 0.5, 12)
    T_h, T_t = np.eye(4), np.eye(4)
    T_h[:3, :3], T_h[:3, 3] = so3_exp([0.01, 0.02, -0.01])[0], [0.1, -0.05, 0.2]
    T_t[:3, :3], T_t[:3, 3] = so3_exp([-0.02, 0.01, 0.03])[0], [0.3, 0.05, 0.5]
    a_h, a_t = np.array([0.1, 3.0]), np.array([-0.05, -2.0])

    def residuals(T_h, T_t, a_h, a_t, rho):
        return pair_terms(cam, target.levels[0], xbar, I, ok, rho, T_h, T_t, a_h, a_t, False).r

    terms = pair_terms(cam, target.levels[0], xbar, I, ok, rho, T_h, T_t, a_h, a_t)
    assert terms.valid.all()
    eps = 1e-6
    for i in range(8):
        d = np.zeros(8)
        d[i] = eps
        num_h = (residuals(retract(T_h, d[:6])[0], T_t, a_h + d[6:], a_t, rho)
                 - residuals(retract(T_h, -d[:6])[0], T_t, a_h - d[6:], a_t, rho)) / (2 * eps)
        num_t = (residuals(T_h, retract(T_t, d[:6])[0], a_h, a_t + d[6:], rho)
                 - residuals(T_h, retract(T_t, -d[:6])[0], a_h, a_t - d[6:], rho)) / (2 * eps)
        np.testing.assert_allclose(terms.J_host[i], num_h, atol=1e-4 * np.abs(num_h).max())
        np.testing.assert_allclose(terms.J_target[i], num_t, atol=1e-4 * np.abs(num_t).max())
    num_rho = (residuals(T_h, T_t, a_h, a_t, rho + eps) - residuals(T_h, T_t, a_h, a_t, rho - eps)) / (2 * eps)
    np.testing.assert_allclose(terms.J_rho, num_rho, atol=1e-4 * np.abs(num_rho).max())
    # a trial sampled without Jacobians and linearised once accepted: the same numbers, bit for bit
    later = with_jacobians(pair_terms(cam, target.levels[0], xbar, I, ok, rho, T_h, T_t, a_h, a_t, False))
    for a, b in ((terms.r, later.r), (terms.J_target, later.J_target), (terms.host_map, later.host_map),
                 (terms.J_rho, later.J_rho)):
        assert np.array_equal(a, b)


# ------------------------------------------------------------------------------------------ rendered window


def test_window_recovers_steps_and_depths(desk):
    poses, rho = _perturbed_start(desk)
    start_error = np.abs(_steps(poses) / _steps(desk["poses"]) - 1)
    assert start_error.min() > 0.04
    step0 = float(_steps(desk["poses"])[0])
    sol = solve_window(_window(desk, desk["images"], poses, rho), Gauge(0, (1, step0)))
    _check_recovered(sol, desk)
    np.testing.assert_allclose(sol.poses[0], desk["poses"][0], atol=1e-12)  # the gauge's frame stays put
    assert np.isfinite(sol.inv_depth_std).all() and sol.rms < 4.0


def test_exposure_change_is_absorbed_by_affine_brightness(desk):
    gains = np.array([1.0, 1.2, 0.85, 1.1, 0.9])
    offsets = np.array([0.0, -10.0, 6.0, 12.0, -4.0])
    images = [im.astype(np.float64) * g + o for im, g, o in zip(desk["images"], gains, offsets, strict=True)]
    poses, rho = _perturbed_start(desk)
    sol = solve_window(_window(desk, images, poses, rho), Gauge(0, (1, float(_steps(desk["poses"])[0]))))
    _check_recovered(sol, desk)
    # the renderer's own contrast drifts by ~1 %/frame (texture level of detail), hence the loose bound
    np.testing.assert_allclose(sol.affine[:, 0], np.log(gains), atol=0.05)


def test_marginalised_prior_holds_the_scale(desk):
    """After frame 0 leaves through the prior, a start whose every step is 5 % long comes back to the true
    steps with no step length held: the scale is the prior's."""
    step0 = float(_steps(desk["poses"])[0])
    rest, prior = marginalize_frame(_window(desk, desk["images"], desk["poses"], desk["rho"]), 0,
                                    Gauge(0, (1, step0)))
    assert prior.frames == (0, 1, 2, 3) and prior.H.shape == (32, 32)
    long_poses = rest.poses.copy()
    long_poses[:, :3, 3] = rest.poses[0, :3, 3] + 1.05 * (rest.poses[:, :3, 3] - rest.poses[0, :3, 3])
    start = dataclasses.replace(rest, poses=long_poses)
    sol = solve_window(start, Gauge(0, None), prior, options=DirectOptions(levels=2))
    ratio = _steps(sol.poses) / _steps(desk["poses"][1:])
    assert sol.success and np.abs(ratio - 1).max() < 0.01, ratio


# ------------------------------------------------------------------------------------------ marginalisation


def _linear_problem(rng, n_frames=5, points_per_frame=6, dof=8):
    """A linear least-squares problem in the window's layout: camera-side blocks of ``dof`` per frame, points
    hosted in a frame and seen by the later frames (rows touch host, target and the point), and a few rows on
    each frame alone. Returns the row Jacobians (dense), right-hand sides, and each point's host."""
    C, N = n_frames * dof, n_frames * points_per_frame
    rows, host = [], np.repeat(np.arange(n_frames), points_per_frame)
    for p in range(N):
        for t in range(host[p] + 1, min(host[p] + 3, n_frames)):
            for _ in range(3):
                J = np.zeros(C + N)
                J[host[p] * dof:(host[p] + 1) * dof] = rng.normal(size=dof)
                J[t * dof:(t + 1) * dof] = rng.normal(size=dof)
                J[C + p] = rng.normal() + 2.0
                rows.append(J)
    for f in range(n_frames):
        for _ in range(dof):
            J = np.zeros(C + N)
            J[f * dof:(f + 1) * dof] = rng.normal(size=dof)
            rows.append(J)
    for p in np.flatnonzero(host == n_frames - 1):  # the newest frame's points: a depth prior of their own
        J = np.zeros(C + N)
        J[C + p] = 1.0
        rows.append(J)
    rows = np.array(rows)
    return rows, rng.normal(size=len(rows)), host, C


def _equations(J, y, x0, C, keep_rows=None):
    """Normal equations of 1/2 |J x - y|^2 at x0, in the window's blocks."""
    if keep_rows is not None:
        J, y = J[keep_rows], y[keep_rows]
    H, g = J.T @ J, J.T @ (J @ x0 - y)
    return NormalEquations(H[:C, :C], g[:C], H[:C, C:], np.diag(H)[C:].copy(), g[C:])


def test_marginalisation_equals_the_batch_solve_on_a_linear_problem():
    rng = np.random.default_rng(3)
    dof = 8
    J, y, host, C = _linear_problem(rng, dof=dof)
    x_batch = np.linalg.lstsq(J, y, rcond=None)[0]
    eq = _equations(J, y, np.zeros(len(x_batch)), C)
    dc, dp = schur_solve(eq)
    np.testing.assert_allclose(np.r_[dc, dp], x_batch, atol=1e-10)

    x0 = rng.normal(size=len(x_batch))  # any linearisation point: the problem is linear
    frame_of = np.r_[np.arange(C) // dof, C + host]
    prior_H, prior_g, kept_cams, gone = None, None, np.arange(C), np.zeros(J.shape[1], bool)
    for m in (0, 1):  # marginalise frame 0, then frame 1 with the prior folded in
        touches = (J[:, np.r_[np.flatnonzero(frame_of[:C] == m), C + np.flatnonzero(host == m)]] != 0).any(1)
        eq = _equations(J, y, x0, C, touches)
        if prior_H is not None:
            eq.H_cc[np.ix_(kept_cams, kept_cams)] += prior_H
            eq.g_c[kept_cams] += prior_g
        prior_H, prior_g = marginalize(eq, (frame_of[:C] == m) & ~gone[:C], host == m, gone[:C])
        gone[:C] |= frame_of[:C] == m
        gone[C:] |= host == m
        kept_cams = np.flatnonzero(~gone[:C])
        J, y = J[~touches], y[~touches]
    eq = _equations(J, y, x0, C)
    eq.H_cc[np.ix_(kept_cams, kept_cams)] += prior_H
    eq.g_c[kept_cams] += prior_g
    keep_points = ~gone[C:]
    reduced = NormalEquations(eq.H_cc[np.ix_(kept_cams, kept_cams)], eq.g_c[kept_cams],
                              eq.H_cp[np.ix_(kept_cams, keep_points)], eq.H_pp[keep_points], eq.g_p[keep_points])
    dc, dp = schur_solve(reduced)
    np.testing.assert_allclose(x0[kept_cams] + dc, x_batch[kept_cams], atol=1e-8)
    np.testing.assert_allclose(x0[C:][keep_points] + dp, x_batch[C:][keep_points], atol=1e-8)


def test_marginalize_refuses_a_kept_point_coupled_with_a_removed_frame():
    eq = NormalEquations(np.eye(4), np.zeros(4), np.ones((4, 2)), np.ones(2), np.zeros(2))
    with pytest.raises(ValueError, match="coupled"):
        marginalize(eq, np.array([1, 1, 0, 0], bool), np.array([True, False]))


# ------------------------------------------------------------------------------------------ frame alignment


def _perturbed_alignment(desk, unit: float = 1.0, options: AlignOptions | None = None, motion_prior=None):
    """The alignment of frame 3 to keyframe 2's points from a start 1.2 cm and 1 deg off, with every length in
    ``unit`` (translations times it, inverse depths over it) and a ``motion_prior`` from frame 2."""
    key, new = 2, 3
    hosted = desk["host"] == key
    poses = desk["poses"].copy()
    poses[:, :3, 3] *= unit
    start = poses[new].copy()
    start[:3, 3] += np.array([0.01, -0.008, 0.012]) * unit
    start[:3, :3] = start[:3, :3] @ so3_exp(np.radians([0.8, -0.5, 0.4]))[0]
    result = align_frame(build_pyramid(desk["images"][key], CAM), desk["uv"][hosted], desk["rho"][hosted] / unit,
                         poses[key], np.zeros(2), build_pyramid(desk["images"][new] * 1.1 + 5, CAM), start,
                         options=options, motion_prior=motion_prior)
    return result, start


def test_align_frame_recovers_a_perturbed_pose(desk):
    result, _ = _perturbed_alignment(desk)
    assert result.success, result.reason
    T = desk["poses"][3]
    assert np.linalg.norm(result.T_wc[:3, 3] - T[:3, 3]) < 1e-3  # metres, of a 0.1 m step
    assert np.degrees(rotation_angle(result.T_wc[:3, :3].T @ T[:3, :3])) < 0.05
    # 1.1 I + 5, which the renderer's own contrast drift (~1 %/frame) splits between a and b
    level = float(np.mean(desk["images"][2]))
    assert np.exp(result.affine[0]) * level + result.affine[1] == pytest.approx(1.1 * level + 5, abs=1.0)
    assert result.affine[0] == pytest.approx(np.log(1.1), abs=0.05) and result.rms < 4.0


def test_align_frame_does_not_depend_on_the_trajectorys_unit(desk):
    """The same images with lengths in units 1e7 times smaller (inverse depths of 1e6-1e7, as a rotating camera's
    window reaches): the same alignment, its translation in the new unit. An observability test on the unscaled
    normal equations, whose translation block is then 1e14 times the rotation block, failed it."""
    metres, _ = _perturbed_alignment(desk)
    tiny, _ = _perturbed_alignment(desk, unit=1e-7)
    assert metres.success and tiny.success, tiny.reason
    np.testing.assert_allclose(tiny.T_wc[:3, 3] * 1e7, metres.T_wc[:3, 3], atol=1e-5)
    assert np.degrees(rotation_angle(tiny.T_wc[:3, :3].T @ metres.T_wc[:3, :3])) < 1e-3


def test_an_alignment_turning_the_start_more_than_its_bound_fails_back_to_the_start(desk):
    """The start is 1 deg off the truth: bounded at 0.5 deg of change, the alignment that corrects it fails and
    returns the start."""
    free, _ = _perturbed_alignment(desk)
    bounded, start = _perturbed_alignment(desk, options=AlignOptions(max_rotation_correction=0.5))
    assert free.success
    assert not bounded.success and bounded.reason == "rotation far from the start's"
    np.testing.assert_array_equal(bounded.T_wc, start)


def _direction_prior(desk, off_deg: float, information: float) -> MotionPrior:
    """A prior from frame 2 on the direction to frame 3: the true one turned by ``off_deg`` about an axis across
    it, with ``information`` (rad^-2) on each tangent axis."""
    T2, T3 = desk["poses"][2], desk["poses"][3]
    t = T2[:3, :3].T @ (T3[:3, 3] - T2[:3, 3])
    axis = np.cross(t, [0.0, 1.0, 0.0])
    V = so3_exp(np.radians(off_deg) * axis[None] / np.linalg.norm(axis))[0] @ t / np.linalg.norm(t)
    return MotionPrior(T2, V, information * np.eye(2))


def test_motion_prior_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    T0, T = np.eye(4), np.eye(4)
    T0[:3, :3], T0[:3, 3] = so3_exp(rng.normal(size=3)[None] * 0.3)[0], rng.normal(size=3)
    T[:3, :3], T[:3, 3] = T0[:3, :3] @ so3_exp(np.radians([3.0, -2.0, 4.0])[None])[0], T0[:3, 3] + [0.2, -0.1, 0.5]
    V = np.array([0.1, 0.3, 1.0]) / np.linalg.norm([0.1, 0.3, 1.0])  # about 0.25 rad off: a non-zero residual
    prior = MotionPrior(T0, V, np.array([[4.0, 1.0], [1.0, 2.0]]))
    energy, H, g = prior.terms(T, 3.0)
    h = 1e-6
    num = [(prior.terms(retract(T, h * e)[0], 3.0)[0] - prior.terms(retract(T, -h * e)[0], 3.0)[0]) / (2 * h)
           for e in np.eye(6)]
    np.testing.assert_allclose(g, num, rtol=1e-6, atol=1e-9)
    assert energy > 0 and np.allclose(H, H.T) and np.all(np.linalg.eigvalsh(H) > -1e-9)
    assert np.allclose(g[3:], 0) and prior.terms(T0, 3.0)[0] == 0.0  # a rotation moves no direction; no step, none


@pytest.mark.parametrize("off_deg, length_tol", [(0.0, 1e-3), (1.0, 0.02)])
def test_a_strong_motion_prior_sets_the_direction_and_leaves_the_step_to_the_images(desk, off_deg, length_tol):
    """A prior on or 1 deg off the true direction, far stronger than the images and let through whatever it
    disagrees by: the aligned frame lies on the prior's line, at the images' distance from a start 12 % off it
    (along a wrong line the images' best distance moves by 1.4 %)."""
    prior = _direction_prior(desk, off_deg, 1e12)
    result, _ = _perturbed_alignment(desk, options=AlignOptions(prior_gate=np.inf), motion_prior=prior)
    assert result.success and result.fused
    T2, T3 = desk["poses"][2], desk["poses"][3]
    t = T2[:3, :3].T @ (result.T_wc[:3, 3] - T2[:3, 3])
    assert np.degrees(np.arccos(min(1.0, t @ prior.V / np.linalg.norm(t)))) < 0.01
    assert np.linalg.norm(t) == pytest.approx(np.linalg.norm(T3[:3, 3] - T2[:3, 3]), rel=length_tol)


def test_a_motion_prior_the_images_contradict_is_left_out(desk):
    """The desk's images fix frame 3's direction to far better than 5 deg: a prior that far off is not fused and
    the alignment is the one without it, while the true direction's prior is fused and changes it little."""
    alone, _ = _perturbed_alignment(desk)
    wrong, _ = _perturbed_alignment(desk, motion_prior=_direction_prior(desk, 5.0, 1e4))
    right, _ = _perturbed_alignment(desk, motion_prior=_direction_prior(desk, 0.0, 1e4))
    assert alone.success and wrong.success and right.success
    assert not wrong.fused and right.fused
    np.testing.assert_array_equal(wrong.T_wc, alone.T_wc)
    assert np.linalg.norm(right.T_wc[:3, 3] - desk["poses"][3][:3, 3]) < 1e-3


@pytest.mark.parametrize("shift", [0.5, 1.5])
def test_a_sub_pixel_shift_of_real_texture_is_aligned_without_the_interpolations_bias(shift):
    """Keyframe and frame made alike from a real frame at twice the size (2x2 averages), the frame's taken
    ``shift`` pixels over, points on a fronto-parallel plane so that the true warp is that shift everywhere:
    aligned from 0.2 px off, the shift comes back to 0.025 px. Unsmoothed, the bilinear samples of the frame lose
    contrast against the keyframe's pixel-centred ones and the fit leaves +0.043 px (+0.012 with the pyramids'
    smoothing), its gain exp(-0.020)."""
    import cv2

    from conftest import shared_path

    big = cv2.imread(str(shared_path("tartanair", "P000", "image_left", "000050_left.png")), cv2.IMREAD_GRAYSCALE)
    big = big.astype(np.float32)
    H, W = big.shape[0] // 2 - 2, big.shape[1] // 2 - 2
    dx = int(2 * shift)

    def halved(offset):
        return cv2.resize(big[:2 * H, offset:offset + 2 * W], (W, H), interpolation=cv2.INTER_AREA)

    cam = Camera(0.6 * W, 0.6 * W, (W - 1) / 2, (H - 1) / 2, W, H)
    key = halved(0)
    uv = select_points(key, block=8)
    truth = np.eye(4)
    truth[0, 3] = shift / cam.fx  # inverse depth 1: the scene moves shift px to the left
    start = truth.copy()
    start[0, 3] += 0.2 / cam.fx
    result = align_frame(build_pyramid(key, cam), uv, np.ones(len(uv)), np.eye(4), np.zeros(2),
                         build_pyramid(halved(dx), cam), start, np.zeros(2), AlignOptions(levels=1))
    assert result.success, result.reason
    assert abs(result.T_wc[0, 3] - truth[0, 3]) * cam.fx < 0.025


def test_no_point_is_hosted_next_to_a_clipped_pixel():
    """A clipped region (a sky at 255) removes the points within SATURATION_RADIUS of it and no others."""
    from nfvo.pose.direct.image import SATURATED, SATURATION_RADIUS

    img = np.random.default_rng(5).uniform(20.0, 230.0, (120, 160))
    clipped = img.copy()
    clipped[:40, 60:110] = 255.0
    before = select_points(img, block=8, relative=0.0)  # threshold min_gradient alone: the same on both images
    after = select_points(clipped, block=8, relative=0.0)
    reach = SATURATION_RADIUS
    near = (before[:, 1] < 40 + reach + 8) & (before[:, 0] > 60 - reach - 8) & (before[:, 0] < 110 + reach + 8)
    far = {tuple(p) for p in before[~near]}
    assert far <= {tuple(p) for p in after}  # untouched away from the region
    u, v = after[:, 0], after[:, 1]
    gap = np.maximum(np.maximum(60 - u, u - 109), v - 39)  # Chebyshev distance to the clipped block
    assert (gap > reach).all() and len(after) < len(before)
    assert ((clipped >= SATURATED)[v.astype(int), u.astype(int)] == 0).all()
    # the same region just below the clipping level keeps every point the texture gives it
    dim = img.copy()
    dim[:40, 60:110] = SATURATED - 1.0
    assert len(select_points(dim, block=8, relative=0.0)) > len(after)


# ------------------------------------------------------------------------------------------ degenerate inputs


def test_textureless_images_fail_cleanly(desk):
    flat = np.full((CAM.height, CAM.width), 120.0)
    assert len(select_points(flat)) == 0
    empty = DirectWindow(CAM, (build_pyramid(flat, CAM),) * 3, desk["poses"][:3], np.zeros((3, 2)),
                         Points(np.zeros(0, int), np.zeros((0, 2)), np.zeros(0)))
    sol = solve_window(empty, Gauge(0, (1, 0.1)))
    assert not sol.success and np.isfinite(sol.poses).all()
    hosted = desk["host"] == 2
    result = align_frame(build_pyramid(desk["images"][2], CAM), desk["uv"][hosted], desk["rho"][hosted],
                         desk["poses"][2], np.zeros(2), build_pyramid(flat, CAM), desk["poses"][3])
    assert not result.success and np.isfinite(result.T_wc).all() and np.isfinite(result.rms)
    np.testing.assert_array_equal(result.T_wc, desk["poses"][3])


def test_non_finite_images_fail_cleanly(desk):
    """A target with NaN intensities: the window solve and the alignment end as failures, not exceptions."""
    poses, rho = _perturbed_start(desk)
    images = [im.astype(np.float64) for im in desk["images"]]
    images[3][40:80, 50:120] = np.nan
    sol = solve_window(_window(desk, images, poses, rho), Gauge(0, (1, float(_steps(desk["poses"])[0]))))
    assert not sol.success and np.isfinite(sol.poses).all()
    hosted = desk["host"] == 2
    result = align_frame(build_pyramid(desk["images"][2], CAM), desk["uv"][hosted], desk["rho"][hosted],
                         desk["poses"][2], np.zeros(2), build_pyramid(images[3], CAM), desk["poses"][3])
    assert not result.success and np.isfinite(result.T_wc).all()


def test_schur_solve_refuses_non_finite_equations():
    eq = NormalEquations(np.eye(2), np.array([np.nan, 0.0]), np.zeros((2, 1)), np.ones(1), np.zeros(1))
    with pytest.raises(LinAlgError):
        schur_solve(eq)


def test_zero_baseline_fails_cleanly(desk):
    """Four copies of one frame: the held step cannot be seen, no depth is observed."""
    hosted = desk["host"] == 0
    still = np.repeat(desk["poses"][:1], 4, axis=0)
    start = still.copy()
    start[1:, :3, 3] += 0.1 * np.arange(1, 4)[:, None] * np.array([1.0, 0.0, 0.0])
    window = DirectWindow(CAM, (build_pyramid(desk["images"][0], CAM),) * 4, start, np.zeros((4, 2)),
                          Points(np.zeros(hosted.sum(), int), desk["uv"][hosted], desk["rho"][hosted]))
    sol = solve_window(window, Gauge(0, (1, 0.1)), options=DirectOptions(levels=2, max_iterations=15))
    assert not sol.success and sol.reason
    for value in (sol.poses, sol.affine, sol.inv_depth, sol.rms):
        assert np.isfinite(value).all()


def test_sampling_float32_planes_matches_a_float64_bilinear_gather():
    """``sample`` on the pyramid's float32 planes against bilinear interpolation written out in float64, to the
    float32 rounding of values and positions; positions within BORDER of the edge are invalid and zero."""
    rng = np.random.default_rng(3)
    planes = (rng.random((3, 40, 60)) * 255).astype(np.float32)
    u, v = rng.uniform(-2, 62, (50, 8)), rng.uniform(-2, 42, (50, 8))
    values, valid = sample(planes, u, v)
    inside = (u >= BORDER) & (u <= 59 - BORDER) & (v >= BORDER) & (v <= 39 - BORDER)
    assert np.array_equal(valid, inside) and values.dtype == np.float64
    assert np.all(values[:, ~valid] == 0)
    u0, v0 = np.floor(u[valid]).astype(int), np.floor(v[valid]).astype(int)
    fu, fv = u[valid] - u0, v[valid] - v0
    p = planes.astype(np.float64)
    exact = (p[:, v0, u0] * (1 - fu) * (1 - fv) + p[:, v0, u0 + 1] * fu * (1 - fv)
             + p[:, v0 + 1, u0] * (1 - fu) * fv + p[:, v0 + 1, u0 + 1] * fu * fv)
    # float32 positions are good to ~2e-6 px here, and a plane changes at most 255 per px
    np.testing.assert_allclose(values[:, valid], exact, atol=2e-3)
    assert np.abs(values[:, valid] - exact).max() > 0  # rounded, not exact: the test sees the float32 path
