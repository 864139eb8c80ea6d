"""The cheirality layer against synthetic normal flow that is exact by construction, finite differences and
the geometry ground floor."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nfvo.choices import PENALTIES
from nfvo.geometry.motion import A_matrix, B_matrix, gradient_rows
from nfvo.pose import cheirality_pose
from nfvo.pose import penalties as P
from nfvo.pose.cheirality import LayerOptions
from nfvo.pose.penalties import Gelu, SmoothHinge2, get_penalty
from nfvo.synth.points import random_motion_problem

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def scene(B, N, start_deg=5.0, noise=0.0, seed=0, dtype=torch.float32, device="cpu", rot_only=False):
    """Exact normal flow of random pixels (nfvo.synth.points) plus uniform noise of ``noise`` x |n|; the start
    is V rotated by ``start_deg`` and Omega off by 0.02 x start_deg (deg -> rad)."""
    p = random_motion_problem(B, N, start_deg=start_deg, noise=noise, speed=0.0 if rot_only else 0.5, seed=seed)
    cast = lambda t: t.to(dtype=dtype, device=device)  # noqa: E731
    return [cast(t) for t in (p.n, p.g, p.xy, p.V0, p.Omega0)], p.V, p.Omega


def errors(res, V, Om):
    """Translation-direction error (deg) and rotation error |Omega - Omega_gt| (deg/frame), per pair."""
    Ve, Oe = res.V.detach().double().cpu(), res.Omega.detach().double().cpu()
    te = torch.rad2deg(torch.arccos((Ve * V).sum(1).clamp(-1, 1)))
    return te, torch.rad2deg((Oe - Om).norm(dim=1))


def test_rows_match_geometry_matrices():
    gen = torch.Generator().manual_seed(3)
    xy = torch.rand(2, 50, 2, generator=gen, dtype=torch.float64) * 2 - 1
    g = torch.nn.functional.normalize(torch.randn(2, 50, 2, generator=gen, dtype=torch.float64), dim=-1)
    a, b = gradient_rows(g, xy, axis=1)
    A, Bm = A_matrix(xy.numpy()), B_matrix(xy.numpy())
    np.testing.assert_allclose(a.transpose(1, 2).numpy(), np.einsum("bni,bnij->bnj", g.numpy(), A), atol=1e-12)
    np.testing.assert_allclose(b.transpose(1, 2).numpy(), np.einsum("bni,bnij->bnj", g.numpy(), Bm), atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
def test_exact_normal_flow_accuracy(device):
    """Acceptance: N = 10k, start 5 degrees off, 50 pairs, float32."""
    (n, g, xy, V0, Om0), V, Om = scene(50, 10_000, device=device)
    res = cheirality_pose(n, g, xy, V0, Om0)
    te, re = errors(res, V, Om)
    assert te.median() <= 0.5, te.median()
    assert re.median() <= 0.03, re.median()
    assert res.reliable.all() and (res.sign == 1).all() and not res.degenerate.any()
    assert (res.V.norm(dim=1) - 1).abs().max() < 1e-5


def test_noisy_normal_flow_accuracy():
    """Acceptance: 10 % uniform noise (of |n| per pixel)."""
    (n, g, xy, V0, Om0), V, Om = scene(50, 10_000, noise=0.10, seed=1)
    te, re = errors(cheirality_pose(n, g, xy, V0, Om0), V, Om)
    assert te.median() <= 3.0, te.median()
    assert re.median() <= 0.2, re.median()


@pytest.mark.slow  # the literal layer runs its 300 L-BFGS iterations (~25 s a pair here)
def test_refines_a_poor_start_and_beats_the_literal_paper_layer():
    (n, g, xy, V0, Om0), V, Om = scene(2, 3000, start_deg=5.0, seed=2)
    ours, _ = errors(cheirality_pose(n, g, xy, V0, Om0), V, Om)
    paper, _ = errors(cheirality_pose(n, g, xy, V0, Om0, options=LayerOptions(Gelu(), method="paper")), V, Om)
    assert ours.max() < 1.5
    assert paper.median() > 2 * ours.median()  # the negative-GELU dip rewards small positive rho: biased


def test_start_with_the_wrong_sign_is_recovered():
    (n, g, xy, V0, Om0), V, Om = scene(4, 5000, start_deg=3.0, seed=4)
    res = cheirality_pose(n, g, xy, -V0, Om0)
    te, _ = errors(res, V, Om)
    assert (res.sign == -1).all()
    assert te.max() < 1.0


def test_batched_equals_one_by_one():
    (n, g, xy, V0, Om0), _, _ = scene(3, 2000, seed=5, dtype=torch.float64)
    full = cheirality_pose(n, g, xy, V0, Om0)
    for i in range(3):
        one = cheirality_pose(n[i : i + 1], g[i : i + 1], xy[i : i + 1], V0[i : i + 1], Om0[i : i + 1])
        torch.testing.assert_close(one.V[0], full.V[i], atol=1e-9, rtol=0)
        torch.testing.assert_close(one.Omega[0], full.Omega[i], atol=1e-9, rtol=0)


def test_zero_weight_and_masked_pixels_leave_the_solution_unchanged():
    (n, g, xy, V0, Om0), _, _ = scene(2, 3000, seed=6, noise=0.05, dtype=torch.float64)
    ref = cheirality_pose(n, g, xy, V0, Om0)
    junk = torch.randn(2, 500, dtype=torch.float64) * 10
    n2 = torch.cat([n, junk], 1)
    g2 = torch.cat([g, torch.nn.functional.normalize(torch.randn(2, 500, 2, dtype=torch.float64), dim=-1)], 1)
    xy2 = torch.cat([xy, torch.rand(2, 500, 2, dtype=torch.float64)], 1)
    w = torch.cat([torch.ones(2, 3000), torch.zeros(2, 500)], 1).double()
    for kw in (dict(weights=w), dict(mask=w > 0)):
        res = cheirality_pose(n2, g2, xy2, V0, Om0, **kw)
        torch.testing.assert_close(res.V, ref.V, atol=1e-8, rtol=0)
        torch.testing.assert_close(res.Omega, ref.Omega, atol=1e-8, rtol=0)


def test_gradcheck_implicit_backward():
    """Implicit gradients w.r.t. n and per-pixel weights against central finite differences (float64,
    smooth penalty, noisy data so that the minimiser is isolated)."""
    (n, g, xy, V0, Om0), _, _ = scene(1, 300, start_deg=3.0, noise=0.1, seed=7, dtype=torch.float64)
    w = 0.5 + torch.rand(1, 300, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    kw = dict(options=LayerOptions(SmoothHinge2(tau=0.05), damping=0.0, tol=1e-14, max_iter=200))

    def layer(n_, w_):
        res = cheirality_pose(n_, g, xy, V0, Om0, weights=w_, **kw)
        return res.V, res.Omega

    inputs = (n.clone().requires_grad_(True), w.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(layer, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)

    def layer_geo(g_, xy_):
        res = cheirality_pose(n, g_, xy_, V0, Om0, weights=w, **kw)
        return res.V, res.Omega

    inputs = (g.clone().requires_grad_(True), xy.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(layer_geo, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_gradient_matches_finite_differences_per_pixel():
    (n, g, xy, V0, Om0), _, _ = scene(1, 400, start_deg=3.0, noise=0.1, seed=9, dtype=torch.float64)
    kw = dict(options=LayerOptions(SmoothHinge2(tau=0.05), damping=0.0, tol=1e-14, max_iter=200))
    nn = n.clone().requires_grad_(True)
    res = cheirality_pose(nn, g, xy, V0, Om0, **kw)
    loss = res.V[0, 0] + 2 * res.Omega[0, 1]
    (grad,) = torch.autograd.grad(loss, nn)
    idx = grad[0].abs().argsort(descending=True)[:5]
    for i in idx.tolist():
        e = torch.zeros_like(n)
        e[0, i] = 1e-5  # the solver is converged to ~1e-11: a smaller step would measure its tolerance
        hi, lo = cheirality_pose(n + e, g, xy, V0, Om0, **kw), cheirality_pose(n - e, g, xy, V0, Om0, **kw)
        fd = ((hi.V[0, 0] - lo.V[0, 0]) + 2 * (hi.Omega[0, 1] - lo.Omega[0, 1])) / 2e-5
        assert abs(fd - grad[0, i]) <= 1e-4 * abs(fd) + 1e-8


def test_start_gets_no_gradient_and_hinge2_backward_is_finite():
    (n, g, xy, V0, Om0), _, _ = scene(2, 2000, noise=0.1, seed=10)
    nn, V0g = n.clone().requires_grad_(True), V0.clone().requires_grad_(True)
    res = cheirality_pose(nn, g, xy, V0g, Om0)
    (res.V.sum() + res.Omega.sum()).backward()
    assert V0g.grad is None
    assert torch.isfinite(nn.grad).all() and nn.grad.abs().sum() > 0


@pytest.mark.parametrize("penalty", PENALTIES)
def test_every_penalty_runs_and_reports(penalty):
    (n, g, xy, V0, Om0), V, Om = scene(2, 2000, start_deg=2.0, noise=0.05, seed=11)
    res = cheirality_pose(n, g, xy, V0, Om0, options=LayerOptions(get_penalty(penalty)))
    assert torch.isfinite(res.V).all() and torch.isfinite(res.Omega).all()
    assert res.loss.shape == (2,) and res.iterations.min() >= 1
    if penalty != "gelu":
        te, _ = errors(res, V, Om)
        assert te.max() < 3.0


def test_degenerate_inputs_are_flagged_not_raised():
    (n, g, xy, V0, Om0), _, _ = scene(5, 1000, seed=12)
    n, V0 = n.clone(), V0.clone()
    n[0] = 0.0  # no motion
    mask = torch.ones_like(n, dtype=torch.bool)
    mask[1, 10:] = False  # too few pixels
    n[2, ::2] = float("nan")  # NaNs: those pixels are dropped, the pair is still solved
    V0[3] = float("nan")  # bad start
    res = cheirality_pose(n, g, xy, V0, Om0, mask=mask)
    assert torch.isfinite(res.V).all() and torch.isfinite(res.Omega).all() and torch.isfinite(res.loss).all()
    assert res.no_motion.tolist() == [True, False, False, False, False]
    assert res.too_few_pixels.tolist() == [False, True, False, False, False]
    assert res.bad_start.tolist() == [False, False, False, True, False]
    assert res.valid_pixels[2] == 500
    assert res.reliable.tolist() == [False, False, True, False, True]
    torch.testing.assert_close(res.Omega[0], torch.zeros(3))
    all_nan = cheirality_pose(torch.full_like(n, float("nan")), g, xy, V0, Om0)
    assert all_nan.too_few_pixels.all() and torch.isfinite(all_nan.V).all()


def test_pure_rotation_gives_omega_and_flags_v():
    (n, g, xy, V0, Om0), _, Om = scene(3, 5000, rot_only=True, seed=13)
    res = cheirality_pose(n, g, xy, V0, Om0)
    assert res.pure_rotation.all() and not res.reliable.any()
    _, re = errors(res, torch.zeros(3, 3, dtype=torch.float64), Om)
    assert re.max() < 1e-3
    torch.testing.assert_close(res.V, torch.nn.functional.normalize(V0, dim=1))


def test_bad_shapes_raise():
    (n, g, xy, V0, Om0), _, _ = scene(1, 100)
    with pytest.raises(ValueError):
        cheirality_pose(n, g[..., :1], xy, V0, Om0)
    with pytest.raises(ValueError, match="the cheirality layer takes a penalty of"):
        cheirality_pose(n, g, xy, V0, Om0, options=LayerOptions(get_penalty("l2", registry=P.EPIPOLAR)))


@settings(max_examples=8, deadline=None)
@given(c=st.floats(0.05, 20.0), seed=st.integers(0, 1000))
def test_scaling_the_flow_scales_omega_only(c, seed):
    """n -> c n with c > 0 (e.g. a time rescale) maps the solution (V, Omega) to (V, c Omega): rho and the
    scale s both scale by c, so the objective is invariant. The smooth hinge has one minimiser; the plain hinge
    is flat (loss ~1e-24) over a region where the solver may stop anywhere (seed 20, c = 4: 4e-5 rad apart)."""
    (n, g, xy, V0, Om0), _, _ = scene(1, 1500, start_deg=3.0, noise=0.05, seed=seed, dtype=torch.float64)
    options = LayerOptions(SmoothHinge2(), tol=1e-13, max_iter=100)
    ref = cheirality_pose(n, g, xy, V0, Om0, options=options)
    res = cheirality_pose(c * n, g, xy, V0, c * Om0, options=options)
    torch.testing.assert_close(res.V, ref.V, atol=1e-6, rtol=0)
    torch.testing.assert_close(res.Omega, c * ref.Omega, atol=1e-6 * c, rtol=0)
