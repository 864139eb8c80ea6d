"""Absolute trajectory error and relative pose error, computed as evo computes them.

Poses are matched, camera-to-world ``T_wc`` (N, 4, 4), metres; the estimate already aligned (see
:mod:`nfvo.metrics.align`). Statistics are evo's: rmse, mean, median, population std, min, max.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from nfvo.choices import DELTA_UNITS
from nfvo.errors import TrajectoryError
from nfvo.geometry.lie import rotation_angle


@dataclass
class Stats:
    """Summary of an error array (units of the errors)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    @classmethod
    def of(cls, errors: np.ndarray) -> Stats:
        e = np.asarray(errors, dtype=np.float64)
        return cls(
            rmse=float(np.sqrt(np.mean(e * e))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            n=int(e.size),
        )

    def as_dict(self) -> dict[str, float]:
        """``{"rmse", "mean", "median", "std", "min", "max"}`` as floats."""
        d = asdict(self)
        d.pop("n")
        return d


def ate_errors(est_poses: np.ndarray, gt_poses: np.ndarray) -> np.ndarray:
    """Per-pose translation error |p_est - p_gt| (N,) in metres (evo_ape's ``translation_part``).

    Args:
        est_poses: (N, 4, 4) aligned estimated camera-to-world poses, metres.
        gt_poses: (N, 4, 4) matched ground-truth camera-to-world poses, metres.

    Examples:
        >>> T = np.tile(np.eye(4), (2, 1, 1)); U = T.copy(); U[:, 0, 3] = [3.0, 4.0]
        >>> ate_errors(U, T).tolist(), Stats.of(ate_errors(U, T)).rmse
        ([3.0, 4.0], 3.5355339059327378)
    """
    return np.linalg.norm(est_poses[:, :3, 3] - gt_poses[:, :3, 3], axis=1)


def _accumulated(positions: np.ndarray) -> np.ndarray:
    return np.concatenate(([0.0], np.cumsum(np.linalg.norm(positions[:-1] - positions[1:], axis=1))))


def rpe_pairs(
    poses: np.ndarray, delta: float, unit: str = "frames", all_pairs: bool = False, rel_tol: float = 0.1
) -> np.ndarray:
    """Index pairs (M, 2) for the RPE, chosen as evo's ``id_pairs_from_delta`` chooses them.

    frames: (0, d), (d, 2d), ... or, with all_pairs, (i, i + d) for every i. meters: consecutive pairs
    whose accumulated path (restarting at each pair's end) first reaches delta; with all_pairs, for each i
    the j > i whose path distance from i is closest to delta, kept if within ``rel_tol * delta``.

    Args:
        poses: (N, 4, 4) camera-to-world poses the pairs are chosen on (evo: the estimate), metres.
        delta: frames (integer) or metres.
    """
    n = len(poses)
    if unit == "frames":
        d = int(delta)
        if d != delta or d < 1:
            raise TrajectoryError(f"`delta` {delta:g} frames: must be a positive integer")
        i = np.arange(0, n - d) if all_pairs else np.arange(0, n, d)[:-1]
        i = i[i + d < n]
        return np.stack([i, i + d], axis=1)
    if unit != "meters":
        raise TrajectoryError(f"unknown delta unit {unit!r}; choose one of {', '.join(DELTA_UNITS)}")
    if delta <= 0:
        raise TrajectoryError(f"`delta` {delta:g} m: must be positive")
    pos = poses[:, :3, 3]
    if all_pairs:
        dist = _accumulated(pos)
        tol = delta * rel_tol
        out = []
        for i in range(n - 1):
            ahead = dist[i + 1 :] - dist[i]
            k = int(np.argmin(np.abs(ahead - delta)))
            if abs(ahead[k] - delta) <= tol:
                out.append((i, i + 1 + k))
        return np.array(out, dtype=np.int64).reshape(-1, 2)
    steps = np.linalg.norm(pos[1:] - pos[:-1], axis=1).tolist()
    ids = [0]
    path = 0.0
    for i, step in enumerate(steps, start=1):
        path += step
        if path >= delta:
            ids.append(i)
            path = 0.0
    ids_a = np.array(ids, dtype=np.int64)
    return np.stack([ids_a[:-1], ids_a[1:]], axis=1)


@dataclass
class RPE:
    """Relative pose errors of the pairs ``pairs`` (M, 2): translation (m) and rotation angle (deg)."""

    pairs: np.ndarray
    trans_errors: np.ndarray
    rot_errors_deg: np.ndarray
    delta: float
    unit: str
    all_pairs: bool

    @property
    def trans(self) -> Stats:
        return Stats.of(self.trans_errors)

    @property
    def rot(self) -> Stats:
        return Stats.of(self.rot_errors_deg)


def rpe(
    est_poses: np.ndarray,
    gt_poses: np.ndarray,
    delta: float = 1,
    unit: str = "frames",
    all_pairs: bool = False,
    rel_tol: float = 0.1,
) -> RPE:
    """Relative pose error E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), Q ground truth, P estimate (evo_rpe).

    Pairs are chosen on the estimate (evo's default, without ``--pairs_from_reference``).

    Args:
        est_poses: (N, 4, 4) estimated camera-to-world poses (aligned), metres.
        gt_poses: (N, 4, 4) matched ground-truth camera-to-world poses, metres.
        delta: pair distance in ``unit`` (frames or meters).
        all_pairs: evo's ``--all_pairs``.
    Returns:
        :class:`RPE` with |t(E)| in metres and the rotation angle of R(E) in degrees per pair.
    Raises:
        TrajectoryError: when delta selects no pair.
    """
    pairs = rpe_pairs(est_poses, delta, unit, all_pairs, rel_tol)
    if len(pairs) == 0:
        raise TrajectoryError(
            f"`delta` {delta:g} {unit} selects no pose pair on {len(est_poses)} matched poses "
            f"(estimate path {float(_accumulated(est_poses[:, :3, 3])[-1]):.3f} m); use a smaller `delta`"
        )
    i, j = pairs[:, 0], pairs[:, 1]

    def rel(T):
        Ri, Rj = T[i, :3, :3], T[j, :3, :3]
        R = np.swapaxes(Ri, 1, 2) @ Rj
        t = np.einsum("nki,nk->ni", Ri, T[j, :3, 3] - T[i, :3, 3])
        return R, t

    Rq, tq = rel(gt_poses)
    Rp, tp = rel(est_poses)
    RqT = np.swapaxes(Rq, 1, 2)
    R_err = RqT @ Rp
    t_err = np.einsum("nij,nj->ni", RqT, tp - tq)
    return RPE(
        pairs=pairs,
        trans_errors=np.linalg.norm(t_err, axis=1),
        rot_errors_deg=np.rad2deg(rotation_angle(R_err)),
        delta=float(delta),
        unit=unit,
        all_pairs=all_pairs,
    )
