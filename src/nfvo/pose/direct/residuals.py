"""Photometric residuals of points hosted in one frame and seen in another, their analytic Jacobians, and the
robust weights.

A point hosted in frame h at pixel (u, v) with inverse depth rho (1/metres, along the host's z) is, for each
pattern pixel with calibrated homogeneous coordinates xbar = (x, y, 1) (the same rho for the whole pattern,
as DSO), at X_h = xbar / rho in host coordinates. In a target frame t, with ``T_th = T_wc(t)^{-1} T_wc(h)``,
the scaled point P = rho X_t = R_th xbar + rho t_th projects to (fx P0/P2 + cx, fy P1/P2 + cy).

Affine brightness (DSO's form): frame k's image is I_k = exp(a_k) L + b_k of a common radiance L, so the
residual in grey levels is r = I_t(warped) - exp(a_t - a_h) (I_h - b_h) - b_t.

Pose updates are right perturbations in the camera frame, on SO(3) x R^3: a frame's ``T_wc = (R, t)`` moves by
xi = (v, w) (metres, radians) to (R exp([w]x), t + R v). Each frame's state block is (v, w, a, b), 8 numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import inverse, se3_adjoint, so3_exp, so3_log
from nfvo.pose.direct.image import PATTERN, Pyramid, sample

FRAME_DOF = 8  # v (3), w (3), a, b
MIN_SCALED_DEPTH = 1e-6  # P2 = rho Z_t: a warped point this close to (or behind) the target's plane is invalid

# |a_t - a_h| beyond this is a diverged solve, not an exposure change (a gain of e^10): clipped so it stays finite
MAX_LOG_GAIN = 10.0


# A rejected Levenberg-Marquardt step is retried at 4x the damping. While the damping is far below the curvature it
# hardly changes the step (KITTI's alignments: 7-8 retries from 1e-5 to 1e-1 of the diagonal, the same step each
# time), and a step within this fraction of the one just rejected is rejected again without sampling it.
SAME_STEP = 0.1


def same_step(step: np.ndarray, rejected: np.ndarray | None) -> bool:
    """Whether a damped step (any shape) lies within :data:`SAME_STEP` of its length from the step just rejected
    (None: none was)."""
    return rejected is not None and bool(np.linalg.norm(step - rejected) <= SAME_STEP * np.linalg.norm(rejected))


def retract(T_wc: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Poses (F, 4, 4) moved by right perturbations xi (F, 6) = (v, w): (R exp([w]x), t + R v)."""
    T = np.array(T_wc, np.float64, copy=True).reshape(-1, 4, 4)
    xi = np.asarray(xi, np.float64).reshape(-1, 6)
    T[:, :3, 3] += np.einsum("fij,fj->fi", T[:, :3, :3], xi[:, :3])
    T[:, :3, :3] = T[:, :3, :3] @ so3_exp(xi[:, 3:])
    return T


def box_minus(T_wc: np.ndarray, T0_wc: np.ndarray) -> np.ndarray:
    """The perturbations (F, 6) that :func:`retract` applies to T0 (F, 4, 4) to reach T (F, 4, 4)."""
    T = np.asarray(T_wc, np.float64).reshape(-1, 4, 4)
    T0 = np.asarray(T0_wc, np.float64).reshape(-1, 4, 4)
    R0t = np.swapaxes(T0[:, :3, :3], 1, 2)
    v = np.einsum("fij,fj->fi", R0t, T[:, :3, 3] - T0[:, :3, 3])
    return np.concatenate([v, so3_log(R0t @ T[:, :3, :3])], axis=1)


def host_rays(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Calibrated homogeneous coordinates (..., 3) of pixels (..., 2) of ``camera``."""
    xy = camera.to_calibrated(uv)
    return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)


def warp(xbar: np.ndarray, inv_depth: np.ndarray, T_th: np.ndarray) -> np.ndarray:
    """Scaled target-frame points P = R_th xbar + rho t_th (n, K, 3) of host rays xbar (n, K, 3), rho (n,)."""
    rotated = (xbar.reshape(-1, 3) @ T_th[:3, :3].T).reshape(xbar.shape)
    return rotated + inv_depth[:, None, None] * T_th[:3, 3]


def project(camera: Camera, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (u, v) of scaled points P (..., 3) and ok (...,): P2 above :data:`MIN_SCALED_DEPTH`."""
    ok = P[..., 2] > MIN_SCALED_DEPTH
    z = np.where(ok, P[..., 2], 1.0)
    return camera.fx * P[..., 0] / z + camera.cx, camera.fy * P[..., 1] / z + camera.cy, ok


@dataclass(frozen=True, kw_only=True)
class Outcome:
    """How a photometric solve ended: ``rms`` of the valid level-0 residuals (grey levels), their
    ``valid_fraction``, the accepted LM steps per level (coarse to fine), ``success`` and the ``reason`` when not
    ("" when it is)."""

    rms: float
    valid_fraction: float
    iterations: tuple[int, ...]
    success: bool
    reason: str = ""


@dataclass(frozen=True)
class PhotometricOptions:
    """Settings shared by the window and the frame alignment: ``levels`` pyramid levels coarse to fine, at most
    ``max_iterations`` Levenberg-Marquardt iterations each, ``huber`` (grey levels) and ``grad_scale`` (grey
    levels/px) of :func:`robust_weights`, the initial LM ``damping``, ``tolerance`` on the relative energy
    decrease, outlier blocks as :func:`active_rows` (``outlier_factor``, ``outlier_floor``). A solve succeeds
    with at least ``min_valid_fraction`` of the residuals inside their target and a final RMS of at most
    ``max_rms`` grey levels."""

    levels: int = 3
    max_iterations: int = 30
    huber: float = 9.0
    grad_scale: float = 50.0
    damping: float = 1e-4
    tolerance: float = 1e-7
    outlier_factor: float = 3.0
    outlier_floor: float = 6.0
    min_valid_fraction: float = 0.3
    max_rms: float = 8.0


@dataclass
class PairTerms:
    """Residuals of the points hosted in frame h as seen in frame t, pattern of K pixels each.

    Attributes:
        r: (n, K) residuals, grey levels (zero where invalid).
        valid: (n, K) the warped pixel lies inside the target (and the host sample was valid).
        grad_sq: (n, K) |grad I_t|^2 at the warped pixel, (grey levels/px)^2.
        J_target: (8, n, K) dr/d of the target's state block (v, w, a, b) (None without Jacobians); zero
            where invalid.
        host_map: (8, 8) the host's Jacobian as a map of the target's, J_host = host_map J_target, row by row:
            a host perturbation moves the warped point as the target's opposite, seen through the pair's adjoint,
            and the host's (a, b) enter as the target's do, negated and scaled by the gain.
        J_rho: (n, K) dr/d rho, grey levels x metres.
        linearisation: without Jacobians, what :func:`with_jacobians` builds them from (the warp and the
            target's samples), so that a trial step is sampled once whether or not it is accepted.
    """

    r: np.ndarray
    valid: np.ndarray
    grad_sq: np.ndarray
    J_target: np.ndarray | None = None
    host_map: np.ndarray | None = None
    J_rho: np.ndarray | None = None
    linearisation: tuple | None = None

    @property
    def J_host(self) -> np.ndarray:
        """(8, n, K) dr/d(v, w, a, b) of the host."""
        return (self.host_map @ self.J_target.reshape(FRAME_DOF, -1)).reshape(self.J_target.shape)


def pair_terms(camera: Camera, target: np.ndarray, xbar: np.ndarray, host_I: np.ndarray, host_ok: np.ndarray,
               inv_depth: np.ndarray, T_wh: np.ndarray, T_wt: np.ndarray, aff_h: np.ndarray, aff_t: np.ndarray,
               jacobians: bool = True) -> PairTerms:
    """Residuals (and Jacobians) of one host-target pair at one pyramid level.

    Args:
        camera: intrinsics of the level.
        target: (3, H, W) the target's level planes (intensity, d/du, d/dv), see :class:`Pyramid`.
        xbar: (n, K, 3) host pattern rays (calibrated homogeneous, level intrinsics).
        host_I: (n, K) host intensities at the pattern, grey levels; host_ok (n, K) where they are valid.
        inv_depth: (n,) inverse depths in the host frame, 1/metres.
        T_wh, T_wt: (4, 4) camera-to-world poses of host and target.
        aff_h, aff_t: (2,) affine brightness (a, b) of host and target.
    """
    T_th = inverse(T_wt) @ T_wh
    P = warp(xbar, inv_depth, T_th)
    r, valid, grad_sq, It, ok, scale, centred = warped_residuals(camera, target, P, host_I, host_ok, aff_h, aff_t)
    terms = PairTerms(r, valid, grad_sq, linearisation=(camera, T_th, P, It, ok, scale, centred, inv_depth))
    return with_jacobians(terms) if jacobians else terms


def with_jacobians(terms: PairTerms) -> PairTerms:
    """``terms`` (from :func:`pair_terms` without Jacobians) with their Jacobians, from the same samples."""
    camera, T_th, P, It, ok, scale, centred, inv_depth = terms.linearisation
    r, valid = terms.r, terms.valid
    P0, P1 = P[..., 0], P[..., 1]
    z = np.where(ok, P[..., 2], 1.0)
    # dr/dP = (j0, j1, j2) = (g_u fx/P2, g_v fy/P2, -(g_u fx P0 + g_v fy P1)/P2^2), zero where invalid
    j0 = np.where(valid, It[1] * camera.fx / z, 0.0)
    j1 = np.where(valid, It[2] * camera.fy / z, 0.0)
    j2 = -(j0 * P0 + j1 * P1) / z
    rho = inv_depth[:, None]
    J = np.empty((FRAME_DOF,) + r.shape)
    # the target's right perturbation moves P by -rho v + P x w, so dr/dw = dr/dP x P
    J[0], J[1], J[2] = -rho * j0, -rho * j1, -rho * j2
    J[3] = j1 * z - j2 * P1
    J[4] = j2 * P0 - j0 * z
    J[5] = j0 * P1 - j1 * P0
    J[6] = np.where(valid, -scale * centred, 0.0)
    J[7] = np.where(valid, -1.0, 0.0)
    # the host's perturbation xi_h moves P as the target's -Ad(T_th) xi_h would; its (a, b): -dr/da_t, -scale dr/db_t
    host_map = np.zeros((FRAME_DOF, FRAME_DOF))
    host_map[:6, :6] = -se3_adjoint(T_th).T
    host_map[6, 6], host_map[7, 7] = -1.0, -scale
    t = T_th[:3, 3]
    return PairTerms(r, valid, terms.grad_sq, J, host_map, j0 * t[0] + j1 * t[1] + j2 * t[2])


def warped_residuals(camera: Camera, target: np.ndarray, P: np.ndarray, host_I: np.ndarray, host_ok: np.ndarray,
                     aff_h: np.ndarray, aff_t: np.ndarray):
    """The residuals of host intensities host_I (grey levels; valid where host_ok) against the target's planes
    (3, H, W) at scaled target-frame points P (..., 3) (:func:`warp`), shapes broadcasting to P's leading ones.

    Returns:
        r (zero where invalid), valid, |grad I_t|^2 at the warped pixel, the target's samples (3, ...), the
        projection's ok, the gain exp(a_t - a_h) and the host's centred intensities host_I - b_h.
    """
    u, v, ok = project(camera, P)
    It, inside = sample(target, u, v)
    valid = ok & inside & host_ok
    scale = np.exp(np.clip(aff_t[0] - aff_h[0], -MAX_LOG_GAIN, MAX_LOG_GAIN))
    centred = host_I - aff_h[1]
    r = np.where(valid, It[0] - scale * centred - aff_t[1], 0.0)
    return r, valid, It[1] ** 2 + It[2] ** 2, It, ok, scale, centred


def robust_weights(r: np.ndarray, grad_sq: np.ndarray, valid: np.ndarray, huber: float,
                   grad_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """IRLS weights and robust costs of residuals (any shape), with invalid residuals weighted 0.

    The cost of a residual is w_g rho_H(r): Huber with threshold ``huber`` (grey levels) times DSO's gradient
    weight w_g = c^2 / (c^2 + |grad I|^2), c = ``grad_scale`` (grey levels/px), which lowers strong edges
    where a sub-pixel warp error makes a large residual. An invalid residual costs the Huber cost at
    3 ``huber`` so that leaving the image never lowers the energy.

    Returns:
        weights (w_g min(1, huber/|r|)) and costs, both of r's shape.
    """
    w_g = grad_sq + grad_scale**2
    np.divide(grad_scale**2, w_g, out=w_g)
    a = np.abs(r)
    m = np.minimum(a, huber)
    cost = a - 0.5 * m  # times m: r^2 / 2 inside the threshold, huber (|r| - huber / 2) beyond
    cost *= m
    cost *= w_g
    weight = huber / np.maximum(a, huber)
    weight *= w_g
    weight *= valid
    return weight, np.where(valid, cost, 2.5 * huber * huber)


def active_rows(terms: list[PairTerms], factor: float, floor: float) -> list[np.ndarray]:
    """The rows (n, K) of each pair that a linearisation counts: the valid ones, less the (point, target)
    blocks whose pattern RMS exceeds ``factor`` times the median over all blocks and at least ``floor`` grey
    levels (occluded, or not the same surface: DSO drops them)."""
    rms = [np.sqrt((t.r**2).sum(1) / np.maximum(t.valid.sum(1), 1)) for t in terms]
    seen = np.concatenate([r[t.valid.any(1)] for r, t in zip(rms, terms, strict=True)]) if terms else []
    limit = max(floor, factor * float(np.median(seen))) if len(seen) else np.inf
    return [t.valid & (r <= limit)[:, None] for r, t in zip(rms, terms, strict=True)]


def host_pattern(pyramid: Pyramid, level: int, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pattern of points at level-0 pixels ``uv`` (n, 2) on level ``level`` of their host's pyramid.

    Returns:
        xbar (n, K, 3) calibrated homogeneous rays, intensities (n, K) grey levels, ok (n, K) bool.
    """
    at = np.asarray(uv, np.float64)[:, None, :] * 0.5**level + PATTERN[None]
    values, ok = sample(pyramid.levels[level], at[..., 0], at[..., 1])
    return host_rays(pyramid.cameras[level], at), values[0], ok
