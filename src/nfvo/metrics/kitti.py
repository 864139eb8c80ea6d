"""The KITTI odometry metric, exactly as the devkit's ``evaluate_odometry`` computes it.

Segments of 100, 200, ..., 800 m of ground-truth path; one starts at every 10th frame; a segment ends at
the first frame whose travelled distance exceeds its start's by the length (segments running past the
end are skipped); E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j); per segment |t(E)| / length and
acos(clip((tr R(E) - 1) / 2)) / length; t_rel and r_rel are means over ALL segments pooled. Reported as
t_rel in % and r_rel in deg/100 m, as papers report them.

Alignment variants (those of kitti-odom-eval, whose figures ``REFERENCE.md`` records): both trajectories
are first expressed relative to their first matched pose; then ``none`` (the devkit), ``se3``/``sim3``
(Umeyama on positions, without/with scale), ``scale`` (s = sum(p.q) / sum(p.p) on positions, no centring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.errors import TrajectoryError
from nfvo.metrics.align import ALIGN_MODES, umeyama

KITTI_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)


class NoSegment(TrajectoryError):
    """The ground-truth path is too short for any KITTI segment: there is no KITTI figure to give."""


@dataclass
class KittiResult:
    """t_rel (%), r_rel (deg/100 m), the number of segments, and (t_rel, r_rel) per segment length."""

    t_rel: float
    r_rel: float
    n_segments: int
    per_length: dict[int, tuple[float, float]]
    align: str
    scale: float


def _relative_to_first(T: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) camera-to-world, metres, expressed in the first pose's frame (the first is identity)."""
    T0inv = np.linalg.inv(T[0])
    return T0inv @ T


def kitti_align(
    est_poses: np.ndarray, gt_poses: np.ndarray, mode: str = "none"
) -> tuple[np.ndarray, np.ndarray, float]:
    """Both trajectories relative to their first pose, then the estimate aligned as kitti-odom-eval does.

    Args:
        est_poses, gt_poses: (N, 4, 4) matched camera-to-world poses, metres.
        mode: one of ``none``, ``se3``, ``sim3``, ``scale``.
    Returns:
        (aligned estimate, ground truth relative to its first pose, scale factor).
    """
    if mode not in ALIGN_MODES:
        raise TrajectoryError(f"unknown alignment {mode!r}; choose one of {', '.join(ALIGN_MODES)}")
    est = _relative_to_first(np.asarray(est_poses, dtype=np.float64))
    gt = _relative_to_first(np.asarray(gt_poses, dtype=np.float64))
    s = 1.0
    if mode == "scale":
        p, q = est[:, :3, 3], gt[:, :3, 3]
        pp = float(np.sum(p * p))
        if pp <= 0.0:
            raise TrajectoryError("the estimate does not move; scale alignment needs motion")
        s = float(np.sum(p * q)) / pp
        est[:, :3, 3] *= s
    elif mode in ("se3", "sim3"):
        R, t, s = umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=mode == "sim3")
        est[:, :3, 3] *= s
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = R, t
        est = A @ est
    return est, gt, s


def kitti_metric(
    est_poses: np.ndarray,
    gt_poses: np.ndarray,
    frames: np.ndarray | None = None,
    align: str = "none",
    step: int = 10,
    lengths=KITTI_LENGTHS,
) -> KittiResult:
    """The devkit's t_rel / r_rel of matched poses.

    Args:
        est_poses, gt_poses: (N, 4, 4) matched camera-to-world poses, metres.
        frames: (N,) frame indices of the matches (segments start where ``frames % step == 0``, as the
            devkit starts them on the sequence's own frame numbers); None: 0..N-1.
        align: see :func:`kitti_align`.
    Raises:
        NoSegment: when the ground-truth path is shorter than the shortest segment.
    """
    est, gt, s = kitti_align(est_poses, gt_poses, align)
    n = len(gt)
    frames = np.arange(n) if frames is None else np.asarray(frames)
    pos = gt[:, :3, 3]
    dist = np.concatenate(([0.0], np.cumsum(np.sqrt(np.sum((pos[1:] - pos[:-1]) ** 2, axis=1)))))
    starts = np.nonzero(frames % step == 0)[0]
    first_l, last_l, len_l = [], [], []
    for length in lengths:
        last = np.searchsorted(dist, dist[starts] + length, side="right")
        ok = last < n
        first_l.append(starts[ok])
        last_l.append(last[ok])
        len_l.append(np.full(int(ok.sum()), float(length)))
    i, j, seg_len = np.concatenate(first_l), np.concatenate(last_l), np.concatenate(len_l)
    if len(i) == 0:
        raise NoSegment(
            f"the ground-truth path ({dist[-1]:.1f} m over the matched poses) is shorter than the "
            f"shortest KITTI segment ({lengths[0]} m)"
        )
    d_gt = np.linalg.inv(gt[i]) @ gt[j]
    d_est = np.linalg.inv(est[i]) @ est[j]
    E = np.linalg.inv(d_est) @ d_gt
    r_err = np.arccos(np.clip(0.5 * (E[:, 0, 0] + E[:, 1, 1] + E[:, 2, 2] - 1.0), -1.0, 1.0)) / seg_len
    t_err = np.sqrt(np.sum(E[:, :3, 3] ** 2, axis=1)) / seg_len
    per_length = {
        int(L): (
            float(np.mean(t_err[seg_len == L]) * 100),
            float(np.mean(r_err[seg_len == L]) / np.pi * 180 * 100),
        )
        for L in lengths
        if np.any(seg_len == L)
    }
    return KittiResult(
        t_rel=float(np.mean(t_err)) * 100.0,
        r_rel=float(np.mean(r_err)) / np.pi * 180.0 * 100.0,
        n_segments=len(i),
        per_length=per_length,
        align=align,
        scale=s,
    )
