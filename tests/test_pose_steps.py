"""Step lengths from shared patch depths: exact recovery on an exact scene, the Jacobian against central
differences, scale covariance, the step scan, and robustness to wrong rows."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nfvo.geometry.lie import inverse, so3_exp
from nfvo.geometry.motion import discrete_from_velocity
from nfvo.pose.steps import (
    StepOptions,
    StepPrior,
    StepRows,
    _Problem,
    host_inverse_depth,
    pair_rotations,
    scan_step,
    solve_steps,
    transfer_weights,
    translation_evidence,
)


def scene(seed=0, K=6, P=50, M=6, steps=None, noise=0.0, scale=1.0):
    """Exact rows of P patches anchored in frame 0 (points at 5-20 m, times ``scale``), seen by K pairs with
    the given steps (times ``scale``), forward motion with some rotation; pixels share their patch's depth."""
    rng = np.random.default_rng(seed)
    steps = scale * (np.array([1.0, 1.1, 1.25, 1.3, 0.4, 0.1])[:K] if steps is None else np.asarray(steps))
    V = rng.normal(size=(K, 3)) * 0.1 + [0.0, 0.0, 1.0]
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    Om = rng.normal(size=(K, 3)) * 0.02
    R = so3_exp(Om)
    T = [np.eye(4)]
    for k in range(K):
        T.append(T[-1] @ discrete_from_velocity(steps[k] * V[k], Om[k])[0])
    centre = rng.uniform(-0.5, 0.5, (P, 2))
    Z0 = scale * rng.uniform(5, 20, P)
    X0 = np.c_[centre * Z0[:, None], Z0]
    rows = {k: [] for k in ("patch", "pair", "xy", "g", "n", "inv_sigma")}
    for p in range(P):
        for t in range(K):
            Xt = (inverse(T[t]) @ np.r_[X0[p], 1.0])[:3]
            for _ in range(M):
                x = Xt[:2] / Xt[2] + rng.normal(size=2) * 0.005
                Xn = R[t].T @ (np.r_[x, 1.0] * Xt[2] - steps[t] * V[t])
                g = rng.normal(size=2)
                g /= np.linalg.norm(g)
                n = (Xn[:2] / Xn[2] - x) @ g + noise * rng.normal()
                for key, value in (("patch", p), ("pair", t), ("xy", x), ("g", g), ("n", n),
                                   ("inv_sigma", 1.0 / max(noise, 1e-4))):
                    rows[key].append(value)
    r = StepRows(**{k: np.array(v) for k, v in rows.items()}, B=np.c_[centre, np.ones(P)], anchor=np.zeros(P, int))
    return r, R, V, Om, steps, 1.0 / Z0


def test_exact_rows_give_the_steps_and_depths():
    rows, R, V, Om, steps, d = scene()
    free_s = np.ones(len(steps), bool)
    free_s[0] = False  # the gauge
    host = rows.pair == 0
    d0, parallax = host_inverse_depth(rows.n[host], rows.g[host], rows.xy[host], rows.inv_sigma[host],
                                      rows.patch[host], len(d), V[0], Om[0], steps[0])
    assert parallax.min() > 10  # 1 m steps at 5-20 m: tens of expected errors
    assert np.abs(d0 / d - 1).max() < 0.1  # the first-order start is within 10 %
    start = np.log(np.full(len(steps), steps[0]))  # every step starts at the first: up to 13x off
    sol = solve_steps(rows, R, V, start, np.log(d0), free_s, np.ones(len(d), bool), options=StepOptions(max_iterations=40, tol=1e-12))
    np.testing.assert_allclose(np.exp(sol.log_s), steps, rtol=1e-6)
    np.testing.assert_allclose(np.exp(sol.log_d), d, rtol=1e-6)
    assert sol.success and sol.cost < 0.1 * sol.start_cost  # what is left: points the last steps pass


def test_jacobian_matches_central_differences():
    rows, R, V, Om, steps, d = scene(P=12, noise=1e-3)
    free_s = np.array([False, True, True, False, True, True])
    free_d = np.arange(len(d)) % 3 != 0
    prior = [StepPrior((1, 2), (-1.0, 1.0), 0.0, 0.5), StepPrior((3, 4, 5), (1 / 3, 1 / 3, 1 / 3), 0.1, 0.01)]
    prob = _Problem(rows, R, V, np.log(steps) + 0.05, np.log(d) - 0.1, free_s, free_d, prior)
    x = prob.x0()
    assert len(x) == 4 + free_d.sum()
    J = prob.jacobian(x).toarray()
    num = np.zeros_like(J)
    for i in range(len(x)):
        dx = np.zeros(len(x))
        dx[i] = 1e-6
        num[:, i] = (prob.residuals(x + dx) - prob.residuals(x - dx)) / 2e-6
    np.testing.assert_allclose(J, num, rtol=1e-5, atol=1e-6 * np.abs(num).max())


@pytest.mark.parametrize("free_depths", [False, True])  # one unknown (a new pair's step) or a window's 55
def test_dense_and_sparse_normal_equations_agree(monkeypatch, free_depths):
    import nfvo.pose.steps as steps_module

    rows, R, V, Om, steps, d = scene(noise=1e-3)
    free_s = np.zeros(len(steps), bool)
    free_s[-1] = True
    if free_depths:
        free_s[1:] = True
    start = np.log(steps) + 0.3
    solutions = []
    for limit in (0, 10**6):
        monkeypatch.setattr(steps_module, "DENSE_UNKNOWNS", limit)
        solutions.append(solve_steps(rows, R, V, start, np.log(d) + 0.1 * free_depths, free_s,
                                     np.full(len(d), free_depths)))
    sparse, dense = solutions
    assert sparse.evaluations == dense.evaluations > 1
    np.testing.assert_allclose(dense.log_s, sparse.log_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dense.log_d, sparse.log_d, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dense.cost, sparse.cost, rtol=1e-9)


@settings(max_examples=6, deadline=None)
@given(c=st.floats(0.01, 100.0), seed=st.integers(0, 50))
def test_scaling_the_scene_scales_the_steps(c, seed):
    """Points and steps times c give the same images: the solution is the same up to c (log s + log c)."""
    ref = scene(seed, P=20, noise=1e-3)
    big = scene(seed, P=20, noise=1e-3, scale=c)
    free_s, free_d = np.r_[False, np.ones(5, bool)], np.ones(20, bool)
    a = solve_steps(ref[0], ref[1], ref[2], np.log(ref[4]) + 0.1, np.log(ref[5]), free_s, free_d)
    b = solve_steps(big[0], big[1], big[2], np.log(big[4]) + 0.1, np.log(big[5]), free_s, free_d)
    np.testing.assert_allclose(b.log_s, a.log_s + np.log(c), atol=1e-7)
    np.testing.assert_allclose(b.log_d, a.log_d - np.log(c), atol=1e-7)


def test_scan_finds_a_hundredfold_slower_step():
    """A car braking hard: the scan over steps finds the new step where a local start one step away would not."""
    rows, R, V, Om, steps, d = scene(K=3, steps=[1.0, 1.0, 0.01])
    last = rows.pair == 2
    sub = StepRows(rows.patch[last], rows.pair[last], rows.xy[last], rows.g[last], rows.n[last],
                   rows.inv_sigma[last], rows.B, rows.anchor)
    log_s = np.log(steps).copy()
    log_s[2] = 0.0
    found = scan_step(sub, R, V, log_s, np.log(d), 2, np.log(np.geomspace(1e-3, 10, 31)))
    assert abs(found - np.log(0.01)) < np.log(10 ** (4 / 30)) / 2 + 1e-9  # the grid point nearest the truth


def test_wrong_rows_are_outvoted():
    """A tenth of the rows replaced by junk flow: the Cauchy weights keep the steps within 1 %."""
    rows, R, V, Om, steps, d = scene(noise=1e-3)
    rng = np.random.default_rng(5)
    bad = rng.random(len(rows)) < 0.1
    rows.n[bad] += rng.normal(size=bad.sum()) * 0.05  # ~15 px of error at f = 300
    free_s = np.r_[False, np.ones(5, bool)]
    start = np.log(steps) + np.r_[0.0, np.full(5, 0.2)]  # the gauge (pair 0) holds its true step
    sol = solve_steps(rows, R, V, start, np.log(d), free_s, np.ones(len(d), bool), options=StepOptions(max_iterations=20))
    np.testing.assert_allclose(np.exp(sol.log_s), steps, rtol=0.01)


def test_transfer_weights_follow_the_composed_rotations():
    rng = np.random.default_rng(2)
    R = so3_exp(rng.normal(size=(4, 3)) * 0.1)
    V = rng.normal(size=(4, 3))
    W = transfer_weights(R, V)
    Rjt = pair_rotations(R)
    for k in range(4):
        for t in range(4):
            expected = (Rjt[k, t].T @ V[k])[2] if k < t else 0.0
            assert W[k, t] == pytest.approx(expected, abs=1e-12)
    np.testing.assert_allclose(Rjt[0, 3], R[0] @ R[1] @ R[2], atol=1e-12)


def _pair_rows(V, Om, step, seed=0, P=40, M=6, noise=1e-3):
    """One pair's exact normal flow (plus noise) at P patches of M pixels, points at 2-6 m, unit sigma = noise."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-0.5, 0.5, (P, 2))
    Z = rng.uniform(2.0, 6.0, P)
    R = so3_exp(np.asarray(Om)[None])[0]
    xy = np.repeat(centre, M, 0) + rng.normal(size=(P * M, 2)) * 0.01
    Zr = np.repeat(Z, M)
    X1 = (np.column_stack([xy * Zr[:, None], Zr]) - step * np.asarray(V)) @ R
    g = rng.normal(size=(P * M, 2))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    n = (g * (X1[:, :2] / X1[:, 2:] - xy)).sum(1) + noise * rng.normal(size=P * M)
    return n, g, xy, np.full(P * M, 1.0 / noise), np.repeat(np.arange(P), M)


@pytest.mark.parametrize("turn", [0.0, 0.08, 0.14])  # up to 8 deg/frame
def test_translation_evidence_tells_a_turn_from_a_slow_step(turn):
    """A pure rotation leaves below 1 per patch (each depth fits noise) at any rate; a 2 cm step at 2-6 m
    (a few expected errors of parallax per pixel) stands well clear of it. Omega is given 0.1 deg off, as a
    solved rotation is: the evidence's own rotation correction takes it."""
    Om = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5]) * turn
    off = Om + np.radians(0.1) * np.array([1.0, 0.0, 0.0])
    V = np.array([0.6, 0.0, 0.8])
    still = translation_evidence(*_pair_rows(V, Om, 0.0), 40, V, off)
    moving = translation_evidence(*_pair_rows(V, Om, 0.02), 40, V, off)
    assert still < 1.5 and moving > 5.0, (still, moving)
