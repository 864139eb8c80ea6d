"""The whole evaluation of an estimated trajectory against ground truth, as one library call.

``nfvo eval`` and ``nfvo track --gt`` both call :func:`evaluate`. It touches no files: it takes two
:class:`~nfvo.io.trajectory.Trajectory` objects and returns an :class:`EvalResult`.

Each figure is what evo reports with the equivalent flags (``-a`` se3, ``-as`` sim3, ``-s`` scale):

- ATE: ``evo_ape <fmt> GT EST -r trans_part [-a|-as|-s] [--n_to_align N] [--align_origin]
  --t_max_diff D --t_offset O``.
- RPE: the same alignment applied first, then ``evo_rpe <fmt> GT EST -r trans_part|angle_deg
  [-a|-as|-s] --delta d --delta_unit f|m [--all_pairs]`` (pairs chosen on the aligned estimate, evo's
  default). Only the alignment's scale changes relative errors, so with ``sim3``/``scale`` RPE is that
  of the scale-corrected estimate (what a monocular estimate needs), with ``none``/``se3`` the raw one.
- KITTI: the devkit protocol (:mod:`nfvo.metrics.kitti`) after kitti-odom-eval's version of the same
  alignment mode.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from nfvo.choices import MAX_DIFF_S
from nfvo.errors import TrajectoryError
from nfvo.io.association import Association, associate, matchable
from nfvo.io.trajectory import Trajectory
from nfvo.metrics.align import Alignment, align
from nfvo.metrics.ate_rpe import RPE, Stats, ate_errors, rpe
from nfvo.metrics.kitti import KittiResult, NoSegment, kitti_metric

MIN_MATCHED = 3
# A time association pairing fewer than this share of the poses that could pair (those inside the other's
# time span) means the clocks do not agree (e.g. a times.txt run against 10 Hz frame stamps): refused, as the
# figures would score a different, arbitrary subset of poses.
MIN_MATCHED_SHARE = 0.5


@dataclass
class EvalOptions:
    """Settings of :func:`evaluate` (defaults: Sim(3) on all poses, 1-frame RPE; docs/EVALUATION.md)."""

    align: str = "sim3"
    align_first: int | None = None
    align_origin: bool = False
    delta: float = 1.0
    delta_unit: str = "frames"
    all_pairs: bool = False
    kitti: bool = False
    max_diff: float = MAX_DIFF_S
    offset: float = 0.0


@dataclass
class EvalResult:
    """Everything ``nfvo eval`` reports; errors in metres and degrees.

    ``est_aligned`` and ``gt_matched`` are the matched poses (estimate after alignment), with the
    estimate's timestamps (and frame indices when it has them); ``ate_errors`` (N,) the per-pose translation
    errors in metres.
    """

    options: EvalOptions
    association: Association
    alignment: Alignment
    ate: Stats
    ate_errors: np.ndarray
    rpe: RPE
    kitti: KittiResult | None
    est_aligned: Trajectory
    gt_matched: Trajectory
    est_poses_total: int
    gt_poses_total: int
    kitti_absent: str = ""  # why ``kitti`` is None although it was asked for

    @property
    def matched(self) -> int:
        return len(self.association)

    def to_dict(self) -> dict:
        """The ``--json`` object: matched, align, ate, rpe_trans, rpe_rot, kitti (and a few extras)."""
        o = self.options
        return {
            "matched": self.matched,
            "associated_by": self.association.by,
            "association_note": self.association.note or None,
            "est_poses": self.est_poses_total,
            "gt_poses": self.gt_poses_total,
            "align": {
                "mode": self.alignment.mode,
                "scale": self.alignment.scale,
                "n_aligned": self.alignment.n_aligned,
                "origin": self.alignment.origin,
                "sim3": self.alignment.matrix.tolist(),
            },
            "ate": self.ate.as_dict(),
            "rpe": {
                "delta": o.delta,
                "delta_unit": o.delta_unit,
                "all_pairs": o.all_pairs,
                "pairs": len(self.rpe.pairs),
            },
            "rpe_trans": self.rpe.trans.as_dict(),
            "rpe_rot": self.rpe.rot.as_dict(),
            "kitti_absent": self.kitti_absent or None,
            "kitti": None
            if self.kitti is None
            else {
                "t_rel": self.kitti.t_rel,
                "r_rel": self.kitti.r_rel,
                "segments": self.kitti.n_segments,
                "align": self.kitti.align,
                "scale": self.kitti.scale,
                "per_length": {
                    str(k): {"t_rel": v[0], "r_rel": v[1]} for k, v in self.kitti.per_length.items()
                },
            },
            "gt_length_m": self.gt_matched.length_m,
        }


def _check_share(est: Trajectory, gt: Trajectory, a: Association, o: EvalOptions) -> None:
    """Refuse a time association that leaves out most of the poses that could have been paired."""
    if a.by != "time":
        return
    possible = matchable(est, gt, o.max_diff, o.offset)
    if len(a) >= MIN_MATCHED_SHARE * possible:
        return
    untimed = [(t, name) for t, name in ((gt, "gt"), (est, "est")) if not t.timed]
    if untimed:
        t, name = untimed[0]
        hint = (f"{t.path or 'one side'} has no timestamps and its frame index / fps does not meet the other's "
                f"clock: pass its times file (`{name}_times`)"
                + (", or a trajectory with as many poses to match row by row" if t.format == "kitti" else ""))
    else:
        hint = "if the clocks differ pass `offset`, if the rates differ raise `max_diff`"
    raise TrajectoryError(
        f"only {len(a)} of {possible} poses matched by timestamp within `max_diff` {o.max_diff:g} s, so the "
        f"figures would score an arbitrary subset; {hint}"
    )


def evaluate(est: Trajectory, gt: Trajectory, options: EvalOptions | None = None) -> EvalResult:
    """Associate, align and score an estimate against ground truth.

    Args:
        est: estimated trajectory, camera-to-world poses in metres (any scale when aligning with sim3).
        gt: ground-truth trajectory, camera-to-world poses in metres.
        options: :class:`EvalOptions`.
    Returns:
        :class:`EvalResult`.
    Raises:
        TrajectoryError: no common timestamps/frames, fewer than 3 matches, a time association pairing fewer
            than half the poses that could pair, degenerate alignment, or a delta selecting no pair. (A path
            too short for the KITTI metric is no error: ``kitti`` is None and ``kitti_absent`` says why.)
            Messages name ``est_times``/``gt_times``: the times files the
            trajectories were read with (``read_trajectory(times_path=...)``).

    Examples:
        >>> from nfvo.io.trajectory import from_poses
        >>> T = np.tile(np.eye(4), (5, 1, 1)); T[:, 0, 3] = np.arange(5.0); T[:, 1, 3] = np.arange(5.0) ** 2
        >>> E = T.copy(); E[:, :3, 3] *= 0.5   # half scale: Sim(3) alignment recovers it exactly
        >>> r = evaluate(from_poses(np.arange(5.0), E), from_poses(np.arange(5.0), T))
        >>> r.matched, round(r.alignment.scale, 9), round(r.ate.rmse, 9)
        (5, 2.0, 0.0)
    """
    o = options or EvalOptions()
    a = associate(est, gt, max_diff=o.max_diff, offset=o.offset)
    if len(a) < MIN_MATCHED:
        raise TrajectoryError(
            f"only {len(a)} matched pose(s) (need {MIN_MATCHED}); check `max_diff`/`offset` and that both "
            f"files cover the same run"
        )
    _check_share(est, gt, a, o)
    P, Q = est.poses[a.est_idx], gt.poses[a.gt_idx]
    alignment = align(P, Q, o.align, n=o.align_first, origin=o.align_origin)
    P_aligned = alignment.apply(P)
    errors = ate_errors(P_aligned, Q)
    rel = rpe(P_aligned, Q, o.delta, o.delta_unit, o.all_pairs)
    kitti, kitti_absent = None, ""
    if o.kitti:
        frames = None
        if a.by == "index":
            frames = a.gt_idx if gt.frames is None else gt.frames[a.gt_idx]
        try:
            kitti = kitti_metric(P, Q, frames=frames, align=o.align)
        except NoSegment as exc:
            kitti_absent = str(exc)
    return EvalResult(
        options=o,
        association=a,
        alignment=alignment,
        ate=Stats.of(errors),
        ate_errors=errors,
        rpe=rel,
        kitti=kitti,
        est_aligned=dataclasses.replace(est.subset(a.est_idx), poses=P_aligned),
        gt_matched=gt.subset(a.gt_idx),
        est_poses_total=len(est),
        gt_poses_total=len(gt),
        kitti_absent=kitti_absent,
    )
