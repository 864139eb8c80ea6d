"""The patch-depth refinement against exact normal flow of a piecewise-constant-depth scene, real TartanAir
ground truth, and its invariances."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import rotation_angle, so3_exp
from nfvo.geometry.motion import A_matrix, B_matrix, velocity_from_discrete
from nfvo.pose.patchdepth import grid_patches, patch_depth_pose, patch_information
from nfvo.pose.sampling import to_calibrated

CAM = Camera(300.0, 300.0, 159.5, 119.5, 320, 240)


def blocky_scene(seed=0, pixels=3000, patch=8, noise_px=0.0):
    """Exact normal flow (calibrated) of random pixels of a 320x240 image whose depth is constant on each
    ``patch`` x ``patch`` cell; random gradient directions. Returns (n, g, xy, uv, V unit, Omega, sigma)."""
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.integers(0, 320, pixels), rng.integers(0, 240, pixels)], 1)
    depth_of_cell = rng.uniform(2.0, 10.0, (240 // patch + 1, 320 // patch + 1))
    Z = depth_of_cell[uv[:, 1] // patch, uv[:, 0] // patch]
    xy = CAM.to_calibrated(uv.astype(np.float64))
    V = np.array([0.3, -0.1, 1.0])
    V /= np.linalg.norm(V)
    Om = np.radians([0.4, -0.8, 0.3])
    flow = (V @ A_matrix(xy).transpose(0, 2, 1)) / Z[:, None] * 0.2 + Om @ B_matrix(xy).transpose(0, 2, 1)
    ang = rng.uniform(0, 2 * np.pi, pixels)
    g = np.stack([np.cos(ang), np.sin(ang)], 1)
    n = (flow * g).sum(1) + noise_px / CAM.fx * rng.normal(size=pixels)
    return n, g, xy, uv, V, Om, np.full(pixels, max(noise_px, 0.1) / CAM.fx)


def start_off(V, Om, deg=5.0, seed=1):
    rng = np.random.default_rng(seed)
    axis = np.cross(V, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    return so3_exp(np.radians(deg) * axis[None])[0] @ V, Om + np.radians(0.3) * np.array([1.0, -1.0, 0.5]) / 1.5


def angle(a, b):
    return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def test_grid_patches_labels_cells():
    uv = np.array([[0, 0], [7, 7], [8, 0], [0, 8], [15, 15], [300, 200]])
    lab = grid_patches(uv, 8)
    assert lab[0] == lab[1] and len(set(lab.tolist())) == 5 and lab.min() == 0 and lab.max() == 4
    with pytest.raises(ValueError):
        grid_patches(uv, 0)


def test_exact_blocky_scene_is_recovered_from_a_5_degree_start():
    n, g, xy, uv, V, Om, sigma = blocky_scene()
    V0, O0 = start_off(V, Om)
    r = patch_depth_pose(n, g, xy, grid_patches(uv, 8), V0, O0, sigma=sigma)
    assert angle(r.V, V) < 0.01 and np.degrees(np.linalg.norm(r.Omega - Om)) < 1e-3
    assert r.cost < 1e-6 < r.start_cost and r.converged and abs(np.linalg.norm(r.V) - 1) < 1e-12


def test_noisy_blocky_scene_within_the_noise():
    n, g, xy, uv, V, Om, sigma = blocky_scene(seed=2, noise_px=0.3)
    r = patch_depth_pose(n, g, xy, grid_patches(uv, 8), *start_off(V, Om, 10.0), sigma=sigma)
    assert angle(r.V, V) < 1.0 and np.degrees(np.linalg.norm(r.Omega - Om)) < 0.05


def test_the_wrong_sign_of_the_start_is_recovered():
    n, g, xy, uv, V, Om, sigma = blocky_scene(seed=3)
    V0, O0 = start_off(V, Om)
    r = patch_depth_pose(n, g, xy, grid_patches(uv, 8), -V0, O0, sigma=sigma)
    assert angle(r.V, V) < 0.01


def test_dropped_pixels_leave_the_solution_unchanged():
    """Pixels with an infinite expected error (or non-finite data) do not take part: garbage there changes nothing."""
    n, g, xy, uv, V, Om, sigma = blocky_scene(seed=4, noise_px=0.2)
    V0, O0 = start_off(V, Om)
    ref = patch_depth_pose(n, g, xy, grid_patches(uv, 8), V0, O0, sigma=sigma)
    rng = np.random.default_rng(9)
    extra = 500
    n2 = np.r_[n, rng.normal(size=extra)]
    g2 = np.r_[g, np.tile([1.0, 0.0], (extra, 1))]
    xy2 = np.r_[xy, rng.uniform(-0.5, 0.5, (extra, 2))]
    uv2 = np.r_[uv, np.tile(uv[:1], (extra, 1))]  # in an occupied patch: the labels of the others do not move
    s2 = np.r_[sigma, np.full(extra, np.inf)]
    s2[extra // 2 + len(n):] = 0.0
    got = patch_depth_pose(n2, g2, xy2, grid_patches(uv2, 8), V0, O0, sigma=s2)
    np.testing.assert_allclose(got.V, ref.V, atol=1e-12)
    np.testing.assert_allclose(got.Omega, ref.Omega, atol=1e-12)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 10_000))
def test_pixel_order_and_patch_labels_do_not_matter(seed):
    """The objective is a sum over pixels and patches: any permutation and any renaming of the labels gives the
    same pose (to rounding)."""
    n, g, xy, uv, V, Om, sigma = blocky_scene(seed=seed % 7, pixels=1500, noise_px=0.3)
    V0, O0 = start_off(V, Om, 4.0, seed)
    lab = grid_patches(uv, 8)
    ref = patch_depth_pose(n, g, xy, lab, V0, O0, sigma=sigma)
    rng = np.random.default_rng(seed)
    p = rng.permutation(len(n))
    rename = rng.permutation(lab.max() + 1) * 3 + 11
    got = patch_depth_pose(n[p], g[p], xy[p], rename[lab[p]], V0, O0, sigma=sigma[p])
    assert angle(got.V, ref.V) < 1e-6 and np.linalg.norm(got.Omega - ref.Omega) < 1e-8


def test_degenerate_input_returns_the_start():
    r = patch_depth_pose(np.zeros(3), np.ones((3, 2)), np.zeros((3, 2)), np.zeros(3, int), [0, 0, 2.0], [0, 0.1, 0])
    assert not r.converged and np.allclose(r.V, [0, 0, 1]) and np.allclose(r.Omega, [0, 0.1, 0])
    with pytest.raises(ValueError, match="one entry per pixel"):
        patch_depth_pose(np.zeros(5), np.ones((4, 2)), np.zeros((5, 2)), np.zeros(5, int), [0, 0, 1.0], np.zeros(3))


def test_real_tartanair_ground_truth_pins_the_convention(shared_data):
    """P000's normal flow from depth + pose (real frames, real depth edges): from a 5 deg start the refinement
    lands within 2 deg / 0.05 deg/frame of the true T_rel (camera t+1 in camera t); the inverse motion is far off."""
    from nfvo.flow.groundtruth import TartanAirSequence
    from nfvo.geometry.warp import gradient_direction

    seq = TartanAirSequence(shared_data("tartanair", "P000"))
    for i in (30, 60):
        gt = seq.pair(i)
        g_px, mag = gradient_direction(gt.grad)
        rows, cols = np.nonzero(gt.eval_mask)
        top = np.argsort(-mag[rows, cols], kind="stable")[:20_000]
        rows, cols = rows[top], cols[top]
        n, g = to_calibrated((gt.flow[rows, cols] * g_px[rows, cols]).sum(-1), g_px[rows, cols], seq.camera)
        uv = np.stack([cols, rows], 1)
        xy = seq.camera.to_calibrated(uv.astype(np.float64))
        sigma = to_calibrated(np.full(len(n), 0.1), g_px[rows, cols], seq.camera)[0]
        t, Om = (x[0] for x in velocity_from_discrete(gt.T_rel))
        V0, O0 = start_off(t / np.linalg.norm(t), Om, seed=i)
        r = patch_depth_pose(n, g, xy, grid_patches(uv, 16), V0, O0, sigma=sigma)
        assert angle(r.V, t) < 2.0, i
        assert np.degrees(rotation_angle(so3_exp(r.Omega[None])[0].T @ gt.T_rel[:3, :3])) < 0.05, i
        assert angle(r.V, -t) > 170


def test_jacobian_matches_central_differences():
    """The variable-projection Jacobian (rho's dependence on the motion included) against finite differences of
    the residuals, on a noisy scene away from the solution."""
    from nfvo.pose.patchdepth import PatchProblem

    n, g, xy, uv, V, Om, sigma = blocky_scene(seed=5, pixels=800, noise_px=0.5)
    prob = PatchProblem(n, g, xy, grid_patches(uv, 8), 1.0 / sigma)
    V1, O1 = start_off(V, Om, 7.0)
    x0 = np.r_[V1, O1]
    J = prob.jacobian(V1, O1)
    h = 1e-7
    num = np.stack([(prob.residuals(*np.split(x0 + h * e, 2)) - prob.residuals(*np.split(x0 - h * e, 2))) / (2 * h)
                    for e in np.eye(6)], 1)
    live = (prob.depths(V1, O1)[2] > 1e-6)[prob.label]  # away from the rho = 0 kink
    np.testing.assert_allclose(J[live], num[live], rtol=1e-5, atol=1e-6 * np.abs(num).max())


def test_information_is_the_costs_curvature_at_the_exact_motion():
    """At the exact motion of exact flow every residual is zero, so the cost rises by e^T I e for a small step e
    in (tangent of V, Omega): the information against the cost itself, along random steps."""
    from nfvo.geometry.motion import tangent_basis
    from nfvo.pose.patchdepth import PatchProblem

    n, g, xy, uv, V, Om, sigma = blocky_scene(seed=2, pixels=1500)
    prob = PatchProblem(n, g, xy, grid_patches(uv, 8), 1.0 / sigma)
    info = prob.information(V, Om, 1.0)
    assert info.shape == (5, 5) and np.all(np.linalg.eigvalsh(info) > 0)
    E = tangent_basis(V)
    for e in np.random.default_rng(0).normal(size=(5, 5)) * 1e-6:
        Vp = V + E @ e[:2]
        rise = prob.cost(Vp / np.linalg.norm(Vp), Om + e[2:], 1.0) - prob.cost(V, Om, 1.0)
        assert rise == pytest.approx(e @ info @ e, rel=1e-3)
    labels = grid_patches(uv, 8)
    np.testing.assert_allclose(patch_information(n, g, xy, labels, V, Om, sigma=sigma), info)
    assert patch_information(n[:5], g[:5], xy[:5], labels[:5], V, Om, sigma=sigma[:5]) is None


@pytest.mark.parametrize("wrt", ["n", "sigma", "g"])
def test_layer_gradient_matches_finite_differences_of_the_solve(wrt):
    """patch_depth_layer's implicit gradient against central differences of the whole solve, along a random
    direction of one input (float64, tight solver tolerance)."""
    import torch

    from nfvo.pose.patchdepth import patch_depth_layer

    n, g, xy, uv, V, Om, sigma = blocky_scene(seed=6, pixels=200, noise_px=0.5, patch=16)
    lab = grid_patches(uv, 16)
    V0, O0 = start_off(V, Om, 3.0)
    inputs = {"n": n, "sigma": sigma, "g": g}
    rng = np.random.default_rng(1)
    direction = rng.normal(size=inputs[wrt].shape) * {"n": 1e-3, "sigma": 1e-4, "g": 0.05}[wrt]
    probe = torch.tensor(np.r_[0.3, -0.2, 0.5, 50.0, 100.0, -50.0])

    def loss(**over):
        x = {k: torch.tensor(over.get(k, v), dtype=torch.float64) for k, v in inputs.items()}
        x[wrt].requires_grad_(True)
        Vo, Oo, _ = patch_depth_layer(x["n"], x["g"], torch.tensor(xy), lab, V0, O0, sigma=x["sigma"], tol=1e-15)
        return torch.cat([Vo, Oo]) @ probe.double(), x[wrt]

    L, leaf = loss()
    (grad,) = torch.autograd.grad(L, leaf)
    analytic = float((grad.numpy() * direction).sum())
    eps = 1e-2
    up = loss(**{wrt: inputs[wrt] + eps * direction})[0]
    down = loss(**{wrt: inputs[wrt] - eps * direction})[0]
    numeric = float((up - down).detach()) / (2 * eps)
    assert analytic == pytest.approx(numeric, rel=2e-3), (analytic, numeric)
