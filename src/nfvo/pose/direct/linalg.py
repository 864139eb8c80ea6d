"""The normal equations of the window with a diagonal point block: the Schur-complement solve, and the
marginalisation of frames and points into a Gaussian prior.

The quadratic model of the energy around the current state is E(x + dx) ~ E + g^T dx + 1/2 dx^T H dx with
``dx = (dc, dp)``: camera-side states c (poses, affine brightness; dense) and point inverse depths p (one each,
so H_pp is diagonal). The Schur complement on p gives the reduced camera system
``S = H_cc - H_cp H_pp^-1 H_pc``, solved by Cholesky (scipy.linalg.cho_factor / cho_solve).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

ABS_DAMPING = 1e-6  # times the damping, added to every diagonal: a state no residual sees stays solvable


@dataclass
class NormalEquations:
    """Gauss-Newton normal equations of the window.

    Attributes:
        H_cc: (C, C) camera-side block; g_c: (C,) its gradient.
        H_cp: (C, N) camera-point coupling.
        H_pp: (N,) the diagonal point block; g_p: (N,) its gradient.
    """

    H_cc: np.ndarray
    g_c: np.ndarray
    H_cp: np.ndarray
    H_pp: np.ndarray
    g_p: np.ndarray


def schur_solve(eq: NormalEquations, damping: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The (Levenberg-Marquardt) step dx = -(H + damping diag H)^-1 g, points eliminated by Schur complement.

    Returns:
        (dc (C,), dp (N,)).
    Raises:
        scipy.linalg.LinAlgError: the damped reduced camera system is not positive definite, or not finite.
    """
    D = eq.H_pp * (1.0 + damping) + damping * ABS_DAMPING
    H = eq.H_cc + np.diag(damping * (np.diag(eq.H_cc) + ABS_DAMPING))
    HcpDinv = eq.H_cp / D
    S = H - HcpDinv @ eq.H_cp.T
    rhs = -(eq.g_c - HcpDinv @ eq.g_p)
    if not (np.isfinite(S).all() and np.isfinite(rhs).all()):
        raise LinAlgError("non-finite normal equations")
    dc = cho_solve(cho_factor(0.5 * (S + S.T)), rhs)
    dp = -(eq.g_p + eq.H_cp.T @ dc) / D
    return dc, dp


def _inverse_spd(A: np.ndarray) -> np.ndarray:
    """A^-1 of a symmetric positive semi-definite matrix: Cholesky, or the pseudo-inverse where singular."""
    try:
        return cho_solve(cho_factor(A), np.eye(len(A)))
    except LinAlgError:
        return np.linalg.pinv(A, hermitian=True)


def marginalize(eq: NormalEquations, cams_out: np.ndarray, points_out: np.ndarray,
                cams_fixed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fold camera-side states ``cams_out`` and points ``points_out`` into a Gaussian prior on the rest.

    The prior is the Schur complement of the removed states: H_prior = H_kk - H_km H_mm^-1 H_mk and
    g_prior = g_k - H_km H_mm^-1 g_m, with the points eliminated first (their block is diagonal). States in
    ``cams_fixed`` are held at their values (conditioned on, not marginalised): their rows and columns go.
    Kept points must not couple with removed cameras (drop those residuals before building ``eq``).

    Args:
        eq: normal equations at the linearisation point x0.
        cams_out, points_out, cams_fixed: boolean masks (C,), (N,), (C,).
    Returns:
        (H_prior (k, k), g_prior (k,)) over the kept camera-side states in their order: the prior energy is
        g_prior^T d + 1/2 d^T H_prior d for d the kept states' difference to x0.
    Raises:
        ValueError: a kept point couples with a removed camera-side state.
    """
    cams_out = np.asarray(cams_out, bool)
    points_out = np.asarray(points_out, bool)
    fixed = np.zeros_like(cams_out) if cams_fixed is None else np.asarray(cams_fixed, bool)
    if np.any(eq.H_cp[np.ix_(cams_out, ~points_out)]):
        raise ValueError("a kept point is coupled with a marginalised state; drop its residuals first")
    live = ~fixed
    Hcp = eq.H_cp[np.ix_(live, points_out)]
    D = eq.H_pp[points_out]
    D = np.where(D > 0, D, np.inf)  # a point no residual sees carries no information
    H = eq.H_cc[np.ix_(live, live)] - (Hcp / D) @ Hcp.T
    g = eq.g_c[live] - (Hcp / D) @ eq.g_p[points_out]
    out = cams_out[live]
    if not out.any():
        return 0.5 * (H + H.T), g
    H_km = H[np.ix_(~out, out)]
    H_mm_inv = _inverse_spd(H[np.ix_(out, out)])
    H_prior = H[np.ix_(~out, ~out)] - H_km @ H_mm_inv @ H_km.T
    g_prior = g[~out] - H_km @ H_mm_inv @ g[out]
    return 0.5 * (H_prior + H_prior.T), g_prior
