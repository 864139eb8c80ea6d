"""Trajectory alignment: Umeyama's least-squares similarity (SE(3), Sim(3), scale only) and origin alignment.

Poses are camera-to-world ``T_wc`` (N, 4, 4), metres. An alignment maps the estimate's world frame onto the
ground truth's: orientation ``R @ R_i``, position ``s * R @ p_i + t`` (scale applied first, as evo does).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nfvo.choices import ALIGN_MODES
from nfvo.errors import TrajectoryError


@dataclass
class Alignment:
    """A similarity ``x -> s R x + t`` applied to estimated poses.

    Attributes:
        mode: one of :data:`ALIGN_MODES`.
        rotation: (3, 3); translation: (3,) metres; scale: dimensionless.
        n_aligned: how many leading poses the fit used.
        origin: whether the first estimated pose was then moved onto the first ground-truth pose.
    """

    mode: str = "none"
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    n_aligned: int = 0
    origin: bool = False

    def apply(self, poses: np.ndarray) -> np.ndarray:
        """Aligned copies of camera-to-world poses (N, 4, 4)."""
        out = np.array(poses, dtype=np.float64, copy=True)
        out[:, :3, :3] = self.rotation @ out[:, :3, :3]
        out[:, :3, 3] = self.scale * out[:, :3, 3] @ self.rotation.T + self.translation
        return out

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 Sim(3) matrix ``[[s R, t], [0, 1]]``."""
        S = np.eye(4)
        S[:3, :3] = self.scale * self.rotation
        S[:3, 3] = self.translation
        return S


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares R, t, s minimising sum |y_i - (s R x_i + t)|^2 (Umeyama 1991).

    Args:
        x: (N, 3) source points (estimate positions), metres.
        y: (N, 3) target points (ground-truth positions), metres.
        with_scale: fit s too (else s = 1).
    Returns:
        rotation (3, 3), translation (3,), scale.
    Raises:
        TrajectoryError: when the points are degenerate (static, or all on one line).

    Examples:
        >>> x = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
        >>> R, t, s = umeyama(x, 2 * x + 1, with_scale=True)
        >>> round(s, 12), t.round(12).tolist()
        (2.0, [1.0, 1.0, 1.0])
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = len(x)
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    var_x = float(np.sum(xc * xc)) / n
    if with_scale and var_x <= 1e-18 * max(1.0, float(np.sum(mx * mx))):
        raise TrajectoryError(
            "the estimate does not move (all matched positions equal); sim3/scale alignment needs motion, "
            "use `align` se3 or none"
        )
    cov = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise TrajectoryError(
            "degenerate alignment: the matched positions lie on a line or a point; "
            "use `align` none (or `align_origin`), or more poses (`align_first`)"
        )
    S = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        S[2, 2] = -1.0
    R = u @ S @ vt
    s = float(np.sum(d * np.diag(S)) / var_x) if with_scale else 1.0
    t = my - s * R @ mx
    return R, t, s


def align(
    est_poses: np.ndarray,
    gt_poses: np.ndarray,
    mode: str = "sim3",
    n: int | None = None,
    origin: bool = False,
) -> Alignment:
    """Fit the alignment of matched estimated poses onto ground-truth poses (what ``evo_ape`` does).

    Args:
        est_poses, gt_poses: (N, 4, 4) matched camera-to-world poses, metres.
        mode: ``none``; ``se3`` (Umeyama without scale, evo ``-a``); ``sim3`` (with scale, evo ``-as``);
            ``scale`` (Umeyama's scale only, no rotation/translation, evo ``-s``).
        n: fit on the first n poses only (evo ``--n_to_align``); None: all.
        origin: then move the first estimated pose onto the first ground-truth pose (evo
            ``--align_origin``); only with ``none`` or ``scale``.
    Returns:
        The :class:`Alignment`; apply it with ``Alignment.apply``.

    Examples:
        >>> gt = np.tile(np.eye(4), (3, 1, 1)); gt[:, :3, 3] = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
        >>> est = gt.copy(); est[:, :3, 3] = 2 * gt[:, :3, 3] + 5
        >>> a = align(est, gt, "sim3"); round(a.scale, 12), bool(np.allclose(a.apply(est), gt))
        (0.5, True)
    """
    if mode not in ALIGN_MODES:
        raise TrajectoryError(f"unknown alignment {mode!r}; choose one of {', '.join(ALIGN_MODES)}")
    if origin and mode in ("se3", "sim3"):
        raise TrajectoryError("`align_origin` cannot be combined with `align` se3/sim3 (as in evo)")
    count = len(est_poses) if n is None else int(n)
    if count < 1 or count > len(est_poses):
        raise TrajectoryError(
            f"`align_first` {count}: must be between 1 and the {len(est_poses)} matched poses"
        )
    result = Alignment(mode=mode, n_aligned=count if mode != "none" else 0)
    if mode != "none":
        R, t, s = umeyama(est_poses[:count, :3, 3], gt_poses[:count, :3, 3], with_scale=mode != "se3")
        result.scale = s
        if mode != "scale":
            result.rotation, result.translation = R, t
    if origin:
        first = result.apply(est_poses[:1])[0]
        R0 = gt_poses[0, :3, :3] @ first[:3, :3].T
        result.rotation = R0 @ result.rotation
        result.translation = R0 @ result.translation + gt_poses[0, :3, 3] - R0 @ first[:3, 3]
        result.origin = True
    return result
