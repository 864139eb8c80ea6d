"""The direct sliding-window bundle adjustment (DSO's backend): every window frame's pose and affine
brightness and every point's inverse depth, from photometric residuals, by Levenberg-Marquardt with the
depths eliminated by the Schur complement; old frames leave through marginalisation into a Gaussian prior.

Gauge: a fixed frame (pose and affine brightness held) and optionally one step length (the distance between
the fixed frame's camera centre and another's held at a given value), or a prior from marginalisation, which
carries the scale of the frames that left.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, block_diag

from nfvo.geometry.camera import Camera
from nfvo.pose.direct.image import Pyramid
from nfvo.pose.direct.linalg import NormalEquations, marginalize, schur_solve
from nfvo.pose.direct.residuals import (
    FRAME_DOF,
    Outcome,
    PhotometricOptions,
    active_rows,
    box_minus,
    host_pattern,
    pair_terms,
    retract,
    robust_weights,
    same_step,
    with_jacobians,
)

SCALE_STIFFNESS = 1e6  # a held step length enters a prior this much stiffer than the prior's own information


@dataclass(frozen=True)
class Points:
    """Points hosted in window frames.

    Attributes:
        host: (N,) int window index of each point's host frame.
        uv: (N, 2) float64 level-0 pixel of the pattern's centre in the host image.
        inv_depth: (N,) float64 inverse z-depth in the host camera frame, 1/metres.
    """

    host: np.ndarray
    uv: np.ndarray
    inv_depth: np.ndarray


@dataclass(frozen=True)
class DirectWindow:
    """The window's frames and points, with the current estimate of every state.

    Attributes:
        camera: level-0 intrinsics of every frame.
        pyramids: one :class:`Pyramid` per frame, oldest first.
        poses: (F, 4, 4) camera-to-world ``T_wc``, metres.
        affine: (F, 2) affine brightness (a, b) of each frame: its image is exp(a) L + b of a common radiance L.
        points: the hosted points.
    """

    camera: Camera
    pyramids: tuple[Pyramid, ...]
    poses: np.ndarray
    affine: np.ndarray
    points: Points

    def __len__(self) -> int:
        return len(self.pyramids)


@dataclass(frozen=True)
class Gauge:
    """What holds the window's free motion: ``fixed_frame`` (pose and affine held; None: none) and ``step``
    (j, metres): the distance from the fixed frame's camera centre to frame j's held at that length."""

    fixed_frame: int | None = 0
    step: tuple[int, float] | None = None


@dataclass(frozen=True)
class Prior:
    """A Gaussian prior on window frames' states from marginalisation, with first-estimate Jacobians.

    Its energy is g^T d + 1/2 d^T H d, d (8 m,) the frames' difference to the linearisation point: per frame
    (v, w) of ``box_minus(T_wc, poses0)`` and (a, b) - affine0.

    Attributes:
        frames: window indices of the m frames it holds.
        H: (8 m, 8 m); g: (8 m,).
        poses0: (m, 4, 4) T_wc and affine0: (m, 2) at the linearisation point.
    """

    frames: tuple[int, ...]
    H: np.ndarray
    g: np.ndarray
    poses0: np.ndarray
    affine0: np.ndarray

    def delta(self, poses: np.ndarray, affine: np.ndarray) -> np.ndarray:
        """(8 m,) difference of the window's (F, 4, 4) poses and (F, 2) affine to the linearisation point."""
        f = list(self.frames)
        return np.concatenate([box_minus(poses[f], self.poses0), affine[f] - self.affine0], axis=1).ravel()


@dataclass(frozen=True)
class DirectOptions(PhotometricOptions):
    """:class:`PhotometricOptions` and the window's depth test: a solve succeeds with at least
    ``min_observed_fraction`` of the points at a positive inverse depth known to ``max_relative_std``
    (residual noise taken as at least ``noise_floor`` grey levels)."""

    min_observed_fraction: float = 0.3
    max_relative_std: float = 0.3
    noise_floor: float = 2.0


@dataclass(frozen=True, kw_only=True)
class WindowSolution(Outcome):
    """The window's states after a solve, with how the solve ended (:class:`Outcome`).

    Attributes:
        poses: (F, 4, 4) T_wc, metres; affine: (F, 2) (a, b); inv_depth: (N,) 1/metres.
        inv_depth_std: (N,) inverse-depth standard deviation with the poses held, 1/metres (inf: unseen).
    """

    poses: np.ndarray
    affine: np.ndarray
    inv_depth: np.ndarray
    inv_depth_std: np.ndarray

    def applied_to(self, window: DirectWindow) -> DirectWindow:
        """``window`` with this solution's states."""
        return dataclasses.replace(window, poses=self.poses, affine=self.affine,
                                   points=dataclasses.replace(window.points, inv_depth=self.inv_depth))


@dataclass
class _State:
    poses: np.ndarray
    affine: np.ndarray
    inv_depth: np.ndarray


@dataclass
class _Eval:
    energy: float
    rss: float
    n_valid: int
    n_rows: int
    active: dict
    eq: NormalEquations | None = None


def _hosts(window: DirectWindow, level: int, only: int | None = None) -> list:
    """Per host frame with points: (frame, point indices (a slice where they are a run), rays, intensities, ok)
    at ``level``."""
    out = []
    for h in range(len(window)):
        if only is not None and h != only:
            continue
        idx = np.flatnonzero(window.points.host == h)
        if len(idx):
            if idx[-1] - idx[0] == len(idx) - 1:  # the usual case, a run: a slice makes views, not copies
                idx = slice(int(idx[0]), int(idx[-1]) + 1)
            out.append((h, idx, *host_pattern(window.pyramids[h], level, window.points.uv[idx])))
    return out


def _prior_terms(prior: Prior | None, state: _State, F: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Energy, gradient (8F,) and Hessian (8F, 8F) of the prior at ``state``."""
    g, H = np.zeros(F * FRAME_DOF), np.zeros((F * FRAME_DOF, F * FRAME_DOF))
    if prior is None:
        return 0.0, g, H
    d = prior.delta(state.poses, state.affine)
    cols = (np.asarray(prior.frames)[:, None] * FRAME_DOF + np.arange(FRAME_DOF)).ravel()
    g[cols] = prior.g + prior.H @ d
    H[np.ix_(cols, cols)] = prior.H
    return float(prior.g @ d + 0.5 * d @ prior.H @ d), g, H


def _pairs(window: DirectWindow, hosts: list, state: _State, level: int, jacobians: bool) -> list:
    """(host, target, point indices, :class:`PairTerms`) of every host-target pair at ``state``."""
    camera = window.pyramids[0].cameras[level]
    return [(h, t, idx, pair_terms(camera, window.pyramids[t].levels[level], xbar, host_I, host_ok,
                                   state.inv_depth[idx], state.poses[h], state.poses[t], state.affine[h],
                                   state.affine[t], jacobians))
            for h, idx, xbar, host_I, host_ok in hosts for t in range(len(window)) if t != h]


def _evaluate(window: DirectWindow, hosts: list, state: _State, level: int, opts: DirectOptions,
              prior: Prior | None, jacobians: bool, active: dict | None = None, pairs: list | None = None) -> _Eval:
    """Robust energy of every host-target pair (and the prior), with the normal equations if ``jacobians``.

    Only the rows of ``active`` count (from the linearisation a trial is compared with; None decides them
    here, :func:`active_rows`): an active row that leaves its target costs a constant, and a row that was not
    active costs nothing, so that no step gains by moving points into or out of view. ``pairs`` (from
    :func:`_pairs` at ``state``, with Jacobians where ``jacobians``) saves sampling them again.
    """
    F, N = len(window), len(window.points.host)
    if pairs is None:
        pairs = _pairs(window, hosts, state, level, jacobians)
    if active is None:
        active = active_rows([terms for *_, terms in pairs], opts.outlier_factor, opts.outlier_floor)
        active = {(h, t): m for (h, t, _, _), m in zip(pairs, active, strict=True)}
    energy, g_c, H_cc = _prior_terms(prior, state, F)
    H_cp, H_pp, g_p = np.zeros((F * FRAME_DOF, N)), np.zeros(N), np.zeros(N)
    rss, n_valid, n_rows = 0.0, 0, 0
    for h, t, idx, terms in pairs:
        K = terms.r.shape[1]
        valid = terms.valid & active[h, t]
        w, cost = robust_weights(terms.r, terms.grad_sq, valid, opts.huber, opts.grad_scale)
        energy += float(cost[active[h, t]].sum())
        rss += float((terms.r[valid] ** 2).sum())
        n_valid += int(valid.sum())
        n_rows += terms.r.size
        if not jacobians:
            continue
        # the pair's Jacobian is (host_map; I) J_target: its normal equations are the target block's, mapped (a
        # quarter of the products of the 16-row Jacobian's)
        blocks = (slice(h * FRAME_DOF, (h + 1) * FRAME_DOF), slice(t * FRAME_DOF, (t + 1) * FRAME_DOF))
        maps = (terms.host_map, np.eye(FRAME_DOF))
        WJ = terms.J_target * w
        H_t = WJ.reshape(FRAME_DOF, -1) @ terms.J_target.reshape(FRAME_DOF, -1).T
        g_t = WJ.reshape(FRAME_DOF, -1) @ terms.r.ravel()
        coupling_t = ((WJ * terms.J_rho).reshape(-1, K) @ np.ones(K)).reshape(FRAME_DOF, -1)  # sum over K
        for rows, A in zip(blocks, maps, strict=True):
            g_c[rows] += A @ g_t
            H_cp[rows, idx] += A @ coupling_t
            for cols, B in zip(blocks, maps, strict=True):
                H_cc[rows, cols] += A @ H_t @ B.T
        H_pp[idx] += (w * terms.J_rho**2).sum(1)
        g_p[idx] += (w * terms.J_rho * terms.r).sum(1)
    eq = NormalEquations(H_cc, g_c, H_cp, H_pp, g_p) if jacobians else None
    return _Eval(energy, rss, n_valid, n_rows, active, eq)


def _gauge_basis(state: _State, gauge: Gauge) -> np.ndarray:
    """(8F, n) basis of the free camera-side directions: the fixed frame's block removed, and the held step's
    frame's translation restricted to the plane normal to its baseline."""
    F = len(state.poses)
    blocks = [np.eye(FRAME_DOF) for _ in range(F)]
    if gauge.fixed_frame is not None:
        blocks[gauge.fixed_frame] = np.zeros((FRAME_DOF, 0))
    if gauge.step is not None:
        j = gauge.step[0]
        baseline = state.poses[j, :3, 3] - state.poses[gauge.fixed_frame, :3, 3]
        d = state.poses[j, :3, :3].T @ baseline / max(np.linalg.norm(baseline), 1e-300)
        tangent = np.linalg.svd(d[None])[2][1:].T  # (3, 2) orthonormal, normal to d
        blocks[j] = np.zeros((FRAME_DOF, FRAME_DOF - 1))
        blocks[j][:3, :2] = tangent
        blocks[j][3:, 2:] = np.eye(FRAME_DOF - 3)
    return block_diag(*blocks)


def _apply(state: _State, dc: np.ndarray, dp: np.ndarray, gauge: Gauge) -> _State:
    step = dc.reshape(-1, FRAME_DOF)
    poses = retract(state.poses, step[:, :6])
    if gauge.step is not None:  # back onto the sphere of the held step length
        j, length = gauge.step
        c0 = poses[gauge.fixed_frame, :3, 3]
        baseline = poses[j, :3, 3] - c0
        poses[j, :3, 3] = c0 + baseline * (length / np.linalg.norm(baseline))
    return _State(poses, state.affine + step[:, 6:], state.inv_depth + dp)


def _lm_level(window: DirectWindow, state: _State, level: int, gauge: Gauge, prior: Prior | None,
              opts: DirectOptions) -> tuple[_State, int, _Eval]:
    """Levenberg-Marquardt on one pyramid level; the state, the accepted steps, and its evaluation (normal
    equations and fresh active rows). A trial is sampled once: an accepted one is linearised from the same
    samples."""
    hosts = _hosts(window, level)
    current = _evaluate(window, hosts, state, level, opts, prior, True)
    damping, accepted, rejected = opts.damping, 0, None
    for _ in range(opts.max_iterations):
        B = _gauge_basis(state, gauge)
        eq = current.eq
        reduced = NormalEquations(B.T @ eq.H_cc @ B, B.T @ eq.g_c, B.T @ eq.H_cp, eq.H_pp, eq.g_p)
        try:
            dc, dp = schur_solve(reduced, damping)
        except LinAlgError:
            damping *= 10.0
            continue
        step = np.concatenate([dc, dp])
        if same_step(step, rejected):  # the step just sampled and rejected: rejected again, unsampled
            accept = False
        else:
            trial_state = _apply(state, B @ dc, dp, gauge)
            pairs = _pairs(window, hosts, trial_state, level, False)
            trial = _evaluate(window, hosts, trial_state, level, opts, prior, False, current.active, pairs)
            accept = bool(np.isfinite(trial.energy) and trial.energy < current.energy)
            rejected = None if accept else step
        if not accept:
            damping *= 4.0
            if damping > 1e8:
                break
            continue
        decrease = (current.energy - trial.energy) / max(current.energy, 1e-300)
        state, accepted, damping = trial_state, accepted + 1, max(damping / 3.0, 1e-10)
        pairs = [(h, t, idx, with_jacobians(terms)) for h, t, idx, terms in pairs]
        current = _evaluate(window, hosts, state, level, opts, prior, True, None, pairs)
        if decrease < opts.tolerance:
            break
    return state, accepted, current


def solve_window(window: DirectWindow, gauge: Gauge, prior: Prior | None = None,
                 options: DirectOptions | None = None) -> WindowSolution:
    """Photometric bundle adjustment of the window, started from its current states.

    Args:
        window: frames, points and the start (poses T_wc, affine, inverse depths).
        gauge: what is held (see :class:`Gauge`); a step's length is imposed on the start.
        prior: a marginalisation prior on some of the window's frames.
        options: solver settings.
    Returns:
        the solved states with ``success`` and its reason; never NaN: where the states turn non-finite the start
        comes back.
    """
    opts = options or DirectOptions()
    start = _State(np.array(window.poses, np.float64), np.array(window.affine, np.float64),
                   np.array(window.points.inv_depth, np.float64))
    state = _apply(start, np.zeros(len(window) * FRAME_DOF), np.zeros(len(window.points.host)), gauge)
    if len(window.points.host) == 0:
        return _solution(start, np.full(0, np.inf), 0.0, 0.0, (), "no points")
    iterations = []
    for level in reversed(range(min(opts.levels, len(window.pyramids[0])))):
        state, n, final = _lm_level(window, state, level, gauge, prior, opts)
        iterations.append(n)
    eq = final.eq  # the last level is level 0: its evaluation at the final state
    rms = float(np.sqrt(final.rss / max(final.n_valid, 1)))
    valid_fraction = final.n_valid / max(final.n_rows, 1)
    finite = all(np.isfinite(a).all() for a in (state.poses, state.affine, state.inv_depth))
    if not finite:
        return _solution(start, np.full(len(window.points.host), np.inf), rms, valid_fraction, tuple(iterations),
                         "non-finite states")
    std = max(rms, opts.noise_floor) / np.sqrt(np.maximum(eq.H_pp, 1e-300))
    observed = (state.inv_depth > 0) & (std < opts.max_relative_std * state.inv_depth)
    reason = ""
    if valid_fraction < opts.min_valid_fraction:
        reason = "too few residuals inside their targets"
    elif observed.mean() < opts.min_observed_fraction:
        reason = "inverse depths not observed (no parallax)"
    elif rms > opts.max_rms:
        reason = "residual too large"
    return _solution(state, std, rms, valid_fraction, tuple(iterations), reason)


def _solution(state: _State, std, rms, valid_fraction, iterations, reason: str) -> WindowSolution:
    return WindowSolution(poses=state.poses, affine=state.affine, inv_depth=state.inv_depth, inv_depth_std=std,
                          rms=rms, valid_fraction=valid_fraction, iterations=iterations, success=reason == "",
                          reason=reason)


def marginalize_frame(window: DirectWindow, frame: int, gauge: Gauge, prior: Prior | None = None,
                      options: DirectOptions | None = None) -> tuple[DirectWindow, Prior]:
    """Remove ``frame`` from the window, folding its states and its points into a prior on the rest.

    The residuals of the points ``frame`` hosts (into every other frame) and the old prior are linearised at the
    current states (level 0); the frame's states and those points are then marginalised
    (:func:`nfvo.pose.direct.linalg.marginalize`). As in DSO, residuals of other frames' points into ``frame``
    are dropped. The gauge's fixed frame is conditioned on, not marginalised: the prior holds the absolute
    pose it fixed. When ``frame`` is the fixed frame and a step length is held, the scale it set goes into the
    prior as a stiff term (:data:`SCALE_STIFFNESS` times the prior's largest diagonal) on the step frame's
    translation along the baseline, so that the next solves need no step of their own.

    Returns:
        the window without ``frame`` (its points removed, hosts renumbered) and the prior, on the remaining
        frames other than the fixed one in the new numbering, linearised at their current states.
    """
    opts = options or DirectOptions()
    F = len(window)
    state = _State(window.poses, window.affine, window.points.inv_depth)
    lin = _evaluate(window, _hosts(window, 0, only=frame), state, 0, opts, prior, True)
    block = np.arange(F * FRAME_DOF) // FRAME_DOF
    fixed = block == (gauge.fixed_frame if gauge.fixed_frame is not None else -1)
    hosted = window.points.host == frame
    H, g = marginalize(lin.eq, (block == frame) & ~fixed, hosted, fixed)
    kept = [k for k in range(F) if k != frame and k != gauge.fixed_frame]
    if gauge.step is not None and frame == gauge.fixed_frame:
        j = gauge.step[0]
        baseline = window.poses[j, :3, 3] - window.poses[frame, :3, 3]
        along = window.poses[j, :3, :3].T @ baseline / np.linalg.norm(baseline)
        v = kept.index(j) * FRAME_DOF + np.arange(3)
        H[np.ix_(v, v)] += SCALE_STIFFNESS * max(float(np.diag(H).max()), 1.0) * np.outer(along, along)
    renumber = np.cumsum(np.arange(F) != frame) - 1
    keep = [k for k in range(F) if k != frame]
    new_prior = Prior(tuple(int(renumber[k]) for k in kept), H, g, window.poses[kept].copy(),
                      window.affine[kept].copy())
    points = Points(renumber[window.points.host[~hosted]], window.points.uv[~hosted],
                    window.points.inv_depth[~hosted])
    smaller = DirectWindow(window.camera, tuple(window.pyramids[k] for k in keep), window.poses[keep].copy(),
                           window.affine[keep].copy(), points)
    return smaller, new_prior
