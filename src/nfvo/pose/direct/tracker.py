"""Direct alignment of one new frame to a keyframe's points (DSO's CoarseTracker): the new frame's pose and
affine brightness by Levenberg-Marquardt, coarse to fine, with the points' inverse depths and the keyframe held.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from nfvo.geometry.lie import rotation_angle
from nfvo.geometry.motion import tangent_basis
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
    same_step,
    with_jacobians,
)

# The pose is observed where its normal equations, scaled to a unit diagonal, have no eigenvalue below this: the
# scaling keeps the trajectory's unit out of the test (TUM's rotating camera, its inverse depths at 1e4-1e6 per
# unit, had translation blocks 1e12 times its rotation blocks; unscaled, 75 of 149 frames failed as unobserved).
# Scaled, the suite's aligned frames have at least 0.006 (TUM), 0.016 (P000), 0.096 (KITTI).
MIN_OBSERVED = 1e-6


def _observed(H: np.ndarray) -> bool:
    """Whether a (6, 6) pose block of the normal equations determines every direction of the pose."""
    d = np.diag(H)
    if not (np.isfinite(H).all() and d.min() > 0):
        return False
    s = 1.0 / np.sqrt(d)
    return bool(np.linalg.eigvalsh(H * np.outer(s, s))[0] > MIN_OBSERVED)


@dataclass(frozen=True)
class AlignOptions(PhotometricOptions):
    """:class:`PhotometricOptions` with the alignment's success bounds: half the residuals inside the new frame,
    an RMS of at most 15 grey levels, and (where ``max_rotation_correction`` is set, degrees) a rotation at most
    that far from the start's; each level coarser than 0 aligns every ``coarse_stride``-th point of the level
    below it (a coarse level only brings the pose into the fine level's basin; DSO's coarse levels hold a quarter
    of the points of the level below, these half). A motion prior (:class:`MotionPrior`) is fused where its
    squared Mahalanobis distance from the images' direction, under both covariances, is at most ``prior_gate``
    (2: about two in three of consistent pairs), the images' covariance inflated by ``photometric_inflation``
    squared (on the suite's renders and P000 the alignment's direction errors are 3.2-6.4 times the standard
    deviation its normal equations claim, its residuals being correlated within a pattern and over neighbours)."""

    min_valid_fraction: float = 0.5
    max_rms: float = 15.0
    max_rotation_correction: float | None = None
    coarse_stride: int = 2
    photometric_inflation: float = 4.0
    prior_gate: float = 2.0


@dataclass(frozen=True, kw_only=True)
class AlignResult(Outcome):
    """The new frame's ``T_wc`` (4, 4, camera-to-world, metres) and ``affine`` (a, b), with how the solve ended
    (:class:`Outcome`; a fused prior's level-0 solve adds one more entry to ``iterations``) and whether a motion
    prior was ``fused``. On failure the start pose comes back."""

    T_wc: np.ndarray
    affine: np.ndarray
    fused: bool = False


@dataclass(frozen=True)
class MotionPrior:
    """A Gaussian prior on the direction of the new frame's translation from the frame before it (the frontend's
    pair), its length left free; it holds the frame to the line along V (the opposite direction costs the same,
    and the alignment starts on the V side).

    Attributes:
        T_wc_prev: (4, 4) camera-to-world pose of the frame before.
        V: (3,) unit translation direction, camera frame of the frame before.
        information: (2, 2) inverse covariance, rad^-2, of the direction's error along :func:`tangent_basis` (V).
    """

    T_wc_prev: np.ndarray
    V: np.ndarray
    information: np.ndarray

    def residual(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(e (2,), de/d(v, w) (2, 6)) at the new frame's pose T_wc (4, 4): the direction to it from the frame
        before along V's tangent basis (rad, to first order), linearised in the right perturbation of
        :func:`retract`; None where the frame has not moved (no direction)."""
        R0 = self.T_wc_prev[:3, :3]
        t = R0.T @ (T_wc[:3, 3] - self.T_wc_prev[:3, 3])
        norm = float(np.linalg.norm(t))
        if not norm > 0:
            return None
        u, E = t / norm, tangent_basis(self.V)
        J = np.zeros((2, 6))
        J[:, :3] = E.T @ (np.eye(3) - np.outer(u, u)) @ (R0.T @ T_wc[:3, :3]) / norm
        return E.T @ u, J

    def terms(self, T_wc: np.ndarray, weight: float) -> tuple[float, np.ndarray, np.ndarray]:
        """(energy weight e^T information e / 2, H (6, 6), g (6,)) at T_wc, zero where the frame has not moved."""
        got = self.residual(T_wc)
        if got is None:
            return 0.0, np.zeros((6, 6)), np.zeros(6)
        e, J = got
        LJ = weight * self.information @ J
        return 0.5 * weight * float(e @ self.information @ e), J.T @ LJ, LJ.T @ e


def _terms(keyframe, target, level, T_wc, affine, jacobians: bool = True):
    """The :class:`PairTerms` of the keyframe's points in the new frame at (T_wc, affine)."""
    xbar, host_I, host_ok, inv_depth, T_wk, affine_k = keyframe[level]
    return pair_terms(target.cameras[level], target.levels[level], xbar, host_I, host_ok, inv_depth, T_wk,
                      T_wc, affine_k, affine, jacobians)


def _evaluate(keyframe, target, level, T_wc, affine, opts: AlignOptions, jacobians: bool, active=None,
              terms=None):
    """(energy, rss, n_valid, n_rows, H (8, 8), g (8,), active rows (n, K)) of the keyframe's points in the
    new frame; only ``active`` rows count (None: decided here, see the window's ``_evaluate``). ``terms`` (from
    :func:`_terms` at (T_wc, affine), with Jacobians where ``jacobians``) saves sampling them again."""
    if terms is None:
        terms = _terms(keyframe, target, level, T_wc, affine, jacobians)
    if active is None:
        active = active_rows([terms], opts.outlier_factor, opts.outlier_floor)[0]
    valid = terms.valid & active
    w, cost = robust_weights(terms.r, terms.grad_sq, valid, opts.huber, opts.grad_scale)
    H = g = None
    if jacobians:
        J = terms.J_target.reshape(FRAME_DOF, -1)
        WJ = J * w.ravel()
        H, g = WJ @ J.T, WJ @ terms.r.ravel()
    return float(cost[active].sum()), float((terms.r[valid] ** 2).sum()), int(valid.sum()), terms.r.size, H, g, active


def align_frame(keyframe: Pyramid, uv: np.ndarray, inv_depth: np.ndarray, T_wc_key: np.ndarray,
                affine_key: np.ndarray, target: Pyramid, T_wc_start: np.ndarray,
                affine_start: np.ndarray | None = None, options: AlignOptions | None = None,
                motion_prior: MotionPrior | None = None) -> AlignResult:
    """Pose and affine brightness of ``target`` from the keyframe's points, started at ``T_wc_start``.

    With a ``motion_prior`` the aligned pose is solved again on level 0 with the prior's energy added, where the
    prior's direction agrees with the images' to ``prior_gate`` (:class:`AlignOptions`): the images' covariance of
    the direction is their residual variance times the inverse normal equations, inflated by
    ``photometric_inflation`` squared. The success tests see the images' residuals alone.

    Args:
        keyframe: the keyframe's pyramid; uv (N, 2) its points' level-0 pixels; inv_depth (N,) their inverse
            depths in the keyframe (1/metres); T_wc_key (4, 4) its camera-to-world pose; affine_key (2,) its
            (a, b).
        target: the new frame's pyramid (same camera).
        T_wc_start: (4, 4) start of the new frame's camera-to-world pose; affine_start (2,) of its (a, b)
            (default: the keyframe's).
    """
    opts = options or AlignOptions()
    T_start = np.asarray(T_wc_start, np.float64)
    a_start = np.array(affine_key if affine_start is None else affine_start, np.float64)
    rho = np.asarray(inv_depth, np.float64)
    if len(rho) == 0:
        return AlignResult(T_wc=T_start, affine=a_start, rms=0.0, valid_fraction=0.0, iterations=(), success=False,
                           reason="no points")
    n_levels = min(opts.levels, len(keyframe), len(target))
    T_key, a_key = np.asarray(T_wc_key, np.float64), np.asarray(affine_key, np.float64)
    key = {}
    for lv in range(n_levels):
        some = slice(None, None, opts.coarse_stride**lv)
        key[lv] = (*host_pattern(keyframe, lv, np.asarray(uv)[some]), rho[some], T_key, a_key)
    T, a, iterations = T_start, a_start, []
    for level in reversed(range(n_levels)):
        T, a, n = _lm(key, target, level, T, a, opts)
        iterations.append(n)
    energy, rss, n_valid, n_rows, H, _, _ = _evaluate(key, target, 0, T, a, opts, True)
    weight = _prior_weight(motion_prior, T, H, rss / max(n_valid, 1), opts)
    fused = weight is not None
    if fused:
        T, a, n = _lm(key, target, 0, T, a, opts, (motion_prior, weight))
        iterations.append(n)
        energy, rss, n_valid, n_rows, H, _, _ = _evaluate(key, target, 0, T, a, opts, True)
    rms, valid_fraction = float(np.sqrt(rss / max(n_valid, 1))), n_valid / max(n_rows, 1)
    reason = ""
    if not (np.isfinite(T).all() and np.isfinite(a).all() and np.isfinite(energy)):
        reason = "non-finite pose"
    elif valid_fraction < opts.min_valid_fraction:
        reason = "too few points inside the new frame"
    elif not _observed(H[:6, :6]):
        reason = "pose not observed (no texture)"
    elif rms > opts.max_rms:
        reason = "residual too large"
    elif opts.max_rotation_correction is not None and np.degrees(
            rotation_angle(T_start[:3, :3].T @ T[:3, :3])) > opts.max_rotation_correction:
        reason = "rotation far from the start's"
    if reason:
        return AlignResult(T_wc=T_start, affine=a_start, rms=rms, valid_fraction=valid_fraction,
                           iterations=tuple(iterations), success=False, reason=reason)
    return AlignResult(T_wc=T, affine=a, rms=rms, valid_fraction=valid_fraction, iterations=tuple(iterations),
                       success=True, fused=fused)


def _prior_weight(prior: MotionPrior | None, T, H, variance: float, opts: AlignOptions) -> float | None:
    """The weight (grey levels^2 per unit of the prior's information) of ``prior`` in the alignment at pose T with
    normal equations H (8, 8) and residual variance ``variance`` (grey levels^2), or None where there is no prior,
    the frame has not moved, H is singular or the two directions disagree beyond ``opts.prior_gate``."""
    if prior is None or not (np.isfinite(H).all() and variance > 0):
        return None
    got = prior.residual(T)
    if got is None:
        return None
    e, J = got
    weight = variance * opts.photometric_inflation**2
    try:
        images = weight * J @ np.linalg.inv(H)[:6, :6] @ J.T
        m2 = float(e @ np.linalg.solve(images + np.linalg.inv(prior.information), e))
    except np.linalg.LinAlgError:
        return None
    return weight if m2 <= opts.prior_gate else None


def _with_prior(evaluated, prior, T):
    """:func:`_evaluate`'s (energy, ..., H, g, active) with the terms at pose T of ``prior`` = (MotionPrior,
    weight) added."""
    if prior is None:
        return evaluated
    energy, rss, n_valid, n_rows, H, g, active = evaluated
    e, Hp, gp = prior[0].terms(T, prior[1])
    if H is not None:
        H, g = H.copy(), g.copy()
        H[:6, :6] += Hp
        g[:6] += gp
    return energy + e, rss, n_valid, n_rows, H, g, active


def _lm(key, target, level, T, a, opts: AlignOptions, prior: tuple[MotionPrior, float] | None = None):
    """Levenberg-Marquardt on one level: (T_wc, affine, accepted steps). A trial is sampled once: an accepted
    one is linearised from the same samples."""
    energy, _, _, _, H, g, active = _with_prior(_evaluate(key, target, level, T, a, opts, True), prior, T)
    damping, accepted, rejected = opts.damping, 0, None
    for _ in range(opts.max_iterations):
        A = H + np.diag(damping * (np.diag(H) + 1e-6))
        if not (np.isfinite(A).all() and np.isfinite(g).all()):
            break
        try:
            step = -cho_solve(cho_factor(A), g)
        except LinAlgError:
            damping *= 10.0
            continue
        if same_step(step, rejected):  # the step just sampled and rejected: rejected again, unsampled
            accept = False
        else:
            T_new, a_new = retract(T, step[:6])[0], a + step[6:]
            terms = _terms(key, target, level, T_new, a_new, jacobians=False)
            trial = _with_prior(_evaluate(key, target, level, T_new, a_new, opts, False, active, terms), prior,
                                T_new)[0]
            accept = bool(np.isfinite(trial) and trial < energy)
            rejected = None if accept else step
        if not accept:
            damping *= 4.0
            if damping > 1e8:
                break
            continue
        decrease = (energy - trial) / max(energy, 1e-300)
        T, a, accepted, damping = T_new, a_new, accepted + 1, max(damping / 3.0, 1e-10)
        energy, _, _, _, H, g, active = _with_prior(
            _evaluate(key, target, level, T, a, opts, True, None, with_jacobians(terms)), prior, T)
        if decrease < opts.tolerance:
            break
    return T, a, accepted
