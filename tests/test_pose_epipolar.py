"""The epipolar layer on synthetic optical flow that is exact by construction."""

from __future__ import annotations

import torch

from nfvo.pose import epipolar_pose
from nfvo.pose.cheirality import LayerOptions
from nfvo.pose.penalties import L2, Cauchy
from nfvo.synth.points import random_motion_problem


def flow_scene(B, N, start_deg=5.0, noise=0.0, seed=0, dtype=torch.float32, speed=0.5):
    """Exact optical flow of random pixels (nfvo.synth.points) plus uniform noise of ``noise`` x |u| along the
    pixel's random unit direction g."""
    p = random_motion_problem(B, N, start_deg=start_deg, noise=noise, noise_on="flow", speed=speed, seed=seed)
    return [t.to(dtype) for t in (p.flow, p.xy, p.V0, p.Omega0)], p.V, p.Omega


def errors(res, V, Om):
    te = torch.rad2deg(torch.arccos((res.V.detach().double() * V).sum(1).clamp(-1, 1)))
    return te, torch.rad2deg((res.Omega.detach().double() - Om).norm(dim=1))


def test_exact_flow_gives_the_exact_pose():
    (u, xy, V0, Om0), V, Om = flow_scene(8, 3000, dtype=torch.float64)
    res = epipolar_pose(u, xy, V0, Om0)
    te, re = errors(res, V, Om)
    assert te.max() < 1e-4 and re.max() < 1e-5
    assert res.reliable.all() and (res.violation_rate < 1e-12).all()


def test_noisy_flow_and_the_sign_from_cheirality():
    (u, xy, V0, Om0), V, Om = flow_scene(8, 5000, noise=0.1, seed=1)
    res = epipolar_pose(u, xy, -V0, Om0)  # the epipolar residual is even in V: cheirality picks the sign
    te, re = errors(res, V, Om)
    assert te.median() < 1.0 and re.median() < 0.05
    assert (res.sign == -1).all()


def test_robust_penalty_and_paper_solver_run():
    (u, xy, V0, Om0), V, Om = flow_scene(2, 2000, noise=0.05, seed=2)
    for options in (LayerOptions(Cauchy()), LayerOptions(L2(), method="paper")):
        te, _ = errors(epipolar_pose(u, xy, V0, Om0, options=options), V, Om)
        assert te.max() < 3.0


def test_gradcheck_flow_and_weights():
    (u, xy, V0, Om0), _, _ = flow_scene(1, 200, start_deg=3.0, noise=0.1, seed=3, dtype=torch.float64)
    w = 0.5 + torch.rand(1, 200, generator=torch.Generator().manual_seed(4), dtype=torch.float64)

    def layer(u_, w_):
        res = epipolar_pose(u_, xy, V0, Om0, weights=w_,
                            options=LayerOptions(L2(), damping=0.0, tol=1e-14, max_iter=100))
        return res.V, res.Omega

    inputs = (u.clone().requires_grad_(True), w.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(layer, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_degenerate_flow():
    (u, xy, V0, Om0), _, _ = flow_scene(3, 500, seed=5)
    u = u.clone()
    u[0] = 0.0
    u[1, 5:] = float("nan")
    (u_rot, xy_rot, V0_rot, Om0_rot), _, Om = flow_scene(1, 500, seed=6, speed=0.0)
    res = epipolar_pose(torch.cat([u, u_rot]), torch.cat([xy, xy_rot]), torch.cat([V0, V0_rot]),
                        torch.cat([Om0, Om0_rot]))
    assert torch.isfinite(res.V).all() and torch.isfinite(res.Omega).all()
    assert res.no_motion.tolist() == [True, False, False, False]
    assert res.too_few_pixels.tolist() == [False, True, False, False]
    assert res.pure_rotation.tolist() == [False, False, False, True]
    assert (res.Omega[3].double() - Om[0]).norm() < 1e-5
