"""Direct alignment of one new frame to window points (DSO's CoarseTracker): the new frame's pose and affine
brightness by Levenberg-Marquardt, coarse to fine, with the points' inverse depths and their hosts held.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from nfvo.pose.direct.image import Pyramid
from nfvo.pose.direct.residuals import (
    FRAME_DOF,
    Outcome,
    PhotometricOptions,
    active_rows,
    host_pattern,
    pair_terms,
    retract,
    robust_weights,
)


@dataclass(frozen=True)
class AlignOptions(PhotometricOptions):
    """:class:`PhotometricOptions` with the alignment's success bounds: half the residuals inside the new frame,
    an RMS of at most 15 grey levels."""

    min_valid_fraction: float = 0.5
    max_rms: float = 15.0


@dataclass(frozen=True, kw_only=True)
class AlignResult(Outcome):
    """The new frame's ``T_wc`` (4, 4, camera-to-world, metres) and ``affine`` (a, b), with how the solve ended
    (:class:`Outcome`). On failure the start pose comes back."""

    T_wc: np.ndarray
    affine: np.ndarray


@dataclass(frozen=True)
class AlignHost:
    """Points a new frame is aligned to, hosted in one frame.

    Attributes:
        pyramid: the host's pyramid.
        uv: (N, 2) the points' level-0 pixels in the host; inv_depth: (N,) their inverse depths there, 1/metres.
        T_wc: (4, 4) the host's camera-to-world pose, metres; affine: (2,) its (a, b).
    """

    pyramid: Pyramid
    uv: np.ndarray
    inv_depth: np.ndarray
    T_wc: np.ndarray
    affine: np.ndarray


def _terms(hosts, target, level, T_wc, affine, jacobians: bool = True):
    """The :class:`PairTerms` of every host's points in the new frame at (T_wc, affine)."""
    return [pair_terms(target.cameras[level], target.levels[level], xbar, host_I, host_ok, inv_depth, T_wh, T_wc,
                       affine_h, affine, jacobians) for xbar, host_I, host_ok, inv_depth, T_wh, affine_h in hosts[level]]


def _evaluate(hosts, target, level, T_wc, affine, opts: AlignOptions, jacobians: bool, active=None, terms=None):
    """(energy, rss, n_valid, n_rows, H (8, 8), g (8,), active rows (per host, (n, K))) of the hosts' points in the
    new frame; only ``active`` rows count (None: decided here, see the window's ``_evaluate``). ``terms`` (from
    :func:`_terms` at (T_wc, affine), with Jacobians where ``jacobians``) saves sampling them again."""
    if terms is None:
        terms = _terms(hosts, target, level, T_wc, affine, jacobians)
    if active is None:
        active = active_rows(terms, opts.outlier_factor, opts.outlier_floor)
    energy, rss, n_valid, n_rows = 0.0, 0.0, 0, 0
    H = np.zeros((FRAME_DOF, FRAME_DOF)) if jacobians else None
    g = np.zeros(FRAME_DOF) if jacobians else None
    for t, act in zip(terms, active, strict=True):
        valid = t.valid & act
        w, cost = robust_weights(t.r, t.grad_sq, valid, opts.huber, opts.grad_scale)
        energy += float(cost[act].sum())
        rss += float((t.r[valid] ** 2).sum())
        n_valid, n_rows = n_valid + int(valid.sum()), n_rows + t.r.size
        if jacobians:
            J = t.J_target.reshape(FRAME_DOF, -1)
            WJ = J * w.ravel()
            H += WJ @ J.T
            g += WJ @ t.r.ravel()
    return energy, rss, n_valid, n_rows, H, g, active


def align_frame(hosts: list[AlignHost], target: Pyramid, T_wc_start: np.ndarray,
                affine_start: np.ndarray | None = None, options: AlignOptions | None = None) -> AlignResult:
    """Pose and affine brightness of ``target`` from the hosts' points, started at ``T_wc_start``: the window's
    photometric energy of the new frame as every host's target, with the hosts' states held.

    Args:
        hosts: the frames whose points the new frame sees (same camera as ``target``).
        target: the new frame's pyramid.
        T_wc_start: (4, 4) start of the new frame's camera-to-world pose; affine_start (2,) of its (a, b)
            (default: the last host's).
    """
    opts = options or AlignOptions()
    T_start = np.asarray(T_wc_start, np.float64)
    hosts = [h for h in hosts if len(h.inv_depth)]
    a_start = np.array(affine_start if affine_start is not None else hosts[-1].affine if hosts else np.zeros(2),
                       np.float64)
    if not hosts:
        return AlignResult(T_wc=T_start, affine=a_start, rms=0.0, valid_fraction=0.0, iterations=(), success=False,
                           reason="no points")
    n_levels = min([opts.levels, len(target)] + [len(h.pyramid) for h in hosts])
    key = {lv: [(*host_pattern(h.pyramid, lv, h.uv), np.asarray(h.inv_depth, np.float64),
                 np.asarray(h.T_wc, np.float64), np.asarray(h.affine, np.float64)) for h in hosts]
           for lv in range(n_levels)}
    T, a, iterations = T_start, a_start, []
    for level in reversed(range(n_levels)):
        T, a, n = _lm(key, target, level, T, a, opts)
        iterations.append(n)
    energy, rss, n_valid, n_rows, H, _, _ = _evaluate(key, target, 0, T, a, opts, True)
    rms, valid_fraction = float(np.sqrt(rss / max(n_valid, 1))), n_valid / max(n_rows, 1)
    reason = ""
    if not (np.isfinite(T).all() and np.isfinite(a).all() and np.isfinite(energy)):
        reason = "non-finite pose"
    elif valid_fraction < opts.min_valid_fraction:
        reason = "too few points inside the new frame"
    elif np.linalg.eigvalsh(H[:6, :6])[0] <= 1e-12 * max(np.trace(H[:6, :6]), 1e-300):
        reason = "pose not observed (no texture)"
    elif rms > opts.max_rms:
        reason = "residual too large"
    if reason:
        return AlignResult(T_wc=T_start, affine=a_start, rms=rms, valid_fraction=valid_fraction,
                           iterations=tuple(iterations), success=False, reason=reason)
    return AlignResult(T_wc=T, affine=a, rms=rms, valid_fraction=valid_fraction, iterations=tuple(iterations),
                       success=True)


def _lm(hosts, target, level, T, a, opts: AlignOptions):
    """Levenberg-Marquardt on one level: (T_wc, affine, accepted steps). A trial is sampled with its Jacobians,
    so that an accepted one is linearised without sampling again."""
    energy, _, _, _, H, g, active = _evaluate(hosts, target, level, T, a, opts, True)
    damping, accepted = opts.damping, 0
    for _ in range(opts.max_iterations):
        A = H + np.diag(damping * (np.diag(H) + 1e-6))
        try:
            step = -cho_solve(cho_factor(A), g)
        except LinAlgError:
            damping *= 10.0
            continue
        T_new, a_new = retract(T, step[:6])[0], a + step[6:]
        terms = _terms(hosts, target, level, T_new, a_new)
        trial = _evaluate(hosts, target, level, T_new, a_new, opts, False, active, terms)[0]
        if not np.isfinite(trial) or trial >= energy:
            damping *= 4.0
            if damping > 1e8:
                break
            continue
        decrease = (energy - trial) / max(energy, 1e-300)
        T, a, accepted, damping = T_new, a_new, accepted + 1, max(damping / 3.0, 1e-10)
        energy, _, _, _, H, g, active = _evaluate(hosts, target, level, T, a, opts, True, None, terms)
        if decrease < opts.tolerance:
            break
    return T, a, accepted
