"""Which pose of an estimate goes with which pose of the ground truth.

By time when both carry timestamps: evo's nearest-stamp matching within ``max_diff`` seconds, made one-to-one.
By frame index when neither has real timestamps (two KITTI files, as evo does), but only when their lengths
agree or one side states its frames (a frame column, the ``.json`` record nfvo writes beside a KITTI output,
the caller's first frame): rows of different lengths could pair any frames with any. When only one side has real
timestamps: an untimed KITTI file with as many poses as the timed side is matched row by row (an nfvo output
of a KITTI sequence carries times.txt's stamps, its ground truth none); otherwise the untimed side's nominal
``frames / fps`` stands in for time (so an nfvo output of TartanAir frames 80-99, stamped 8.0-9.9 s, meets rows
80-99 of ``pose_left.txt``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.errors import TrajectoryError
from nfvo.io.trajectory import Trajectory


@dataclass
class Association:
    """Matched rows of two trajectories: ``est_idx[k]`` of the estimate pairs with ``gt_idx[k]`` of the GT.

    ``by`` is ``"time"`` or ``"index"`` (frame indices, or rows when an untimed KITTI file meets a timed one of
    the same length); ``note`` says why when the choice is not the obvious one ("" otherwise).
    """

    est_idx: np.ndarray
    gt_idx: np.ndarray
    by: str
    note: str = ""

    def __len__(self) -> int:
        return len(self.est_idx)


def _nearest(short: np.ndarray, long: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """For each stamp of ``short`` (seconds) the nearest of sorted ``long`` within max_diff seconds (evo's
    matching_time_indices)."""
    j = np.searchsorted(long, short, side="right")
    j = np.minimum(j, len(long) - 1)
    diff_ub = long[j] - short
    diff_lb = np.where(j > 0, short - long[np.maximum(j - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    inside = (short >= long[0] - max_diff) & (short <= long[-1] + max_diff)
    ok = (take_ub | take_lb) & inside
    best = np.where(take_ub, j, j - 1)
    i_short = np.nonzero(ok)[0]
    i_long = best[ok]
    # One-to-one: where several stamps chose the same partner keep the closest (first on ties).
    if len(i_long) and np.any(np.diff(i_long) == 0):
        d = np.abs(long[i_long] - short[i_short])
        order = np.lexsort((i_short, d, i_long))
        _, first = np.unique(i_long[order], return_index=True)
        keep = np.sort(order[first])
        i_short, i_long = i_short[keep], i_long[keep]
    return i_short, i_long


def _refuse_rows(est: Trajectory, gt: Trajectory) -> None:
    """Two trajectories of different lengths whose rows are just row numbers cannot be paired row by row: the
    estimate may start anywhere in the ground truth (``--start 100``) or be of another sequence."""
    if len(est) == len(gt) or est.frames_from or gt.frames_from:
        return
    raise TrajectoryError(
        f"{est.path or 'the estimate'} has {len(est)} poses and {gt.path or 'the ground truth'} {len(gt)}, and "
        "neither says which frames its rows are (no timestamps, no frame column, no .json record): matching row "
        "by row could pair the wrong frames; pass `gt_start` N when the estimate's first row is frame N of the "
        "ground truth, or the times files (`est_times`, `gt_times`)"
    )


def _by_frames(est: Trajectory, gt: Trajectory) -> Association:
    _refuse_rows(est, gt)
    fe = est.frames if est.frames is not None else np.arange(len(est))
    fg = gt.frames if gt.frames is not None else np.arange(len(gt))
    _, ie, ig = np.intersect1d(fe, fg, assume_unique=True, return_indices=True)
    if len(ie) == 0:
        raise TrajectoryError(
            f"no frame indices in common: estimate has frames {fe[0]}..{fe[-1]}, ground truth {fg[0]}..{fg[-1]}"
        )
    return Association(ie, ig, "index")


def _untimed_kitti_side(est: Trajectory, gt: Trajectory) -> Trajectory | None:
    """The side that is a KITTI file without timestamps, when the other side has real ones."""
    for this, other in ((gt, est), (est, gt)):
        if not this.timed and this.format == "kitti" and not this.frames_from and other.timed:
            return this
    return None


def _no_match_hint(est: Trajectory, gt: Trajectory) -> str:
    """What to try when no stamps meet: a side without timestamps needs its times file, not a clock offset."""
    for this, name in ((est, "est"), (gt, "gt")):
        if not this.timed and not this.frames_from:
            return (f"{this.path or 'one side'} has no timestamps (its frame index / fps stands in): pass its times "
                    f"file (`{name}_times`) or the frame rate (`fps`), not a clock offset")
    return (f"if the clocks differ pass `offset` (about {gt.timestamps[0] - est.timestamps[0]:.6f} aligns the "
            "starts), if the rates differ raise `max_diff`")


def associate(est: Trajectory, gt: Trajectory, max_diff: float = 0.01, offset: float = 0.0) -> Association:
    """Pair the poses of an estimate with those of the ground truth.

    Args:
        est, gt: the trajectories (timestamps in seconds).
        max_diff: largest time difference of a pair, seconds (evo's ``--t_max_diff``).
        offset: seconds added to the estimate's stamps first (evo's ``--t_offset``).
    Returns:
        An :class:`Association`. By time, for each stamp of the shorter trajectory the nearest stamp of the
        longer within ``max_diff`` (evo's ``associate_trajectories``, made one-to-one by keeping the closest
        where two stamps pick the same partner); by index as the module docstring says.
    Raises:
        TrajectoryError: when nothing matches; the message gives both time ranges and what to try.
    """
    if not est.timed and not gt.timed:
        return _by_frames(est, gt)
    untimed = _untimed_kitti_side(est, gt)
    if untimed is not None and len(est) == len(gt):
        rows = np.arange(len(est))
        note = (f"{untimed.path or 'the KITTI trajectory'} has no timestamps: matched row by row "
                f"({len(est)} poses on both sides)")
        return Association(rows, rows.copy(), "index", note)
    te = est.timestamps + offset
    tg = gt.timestamps
    if len(te) <= len(tg):
        ie, ig = _nearest(te, tg, max_diff)
    else:
        ig, ie = _nearest(tg, te, max_diff)
    if len(ie) == 0:
        shift = f" (after `offset` {offset:g})" if offset else ""
        raise TrajectoryError(
            f"no matching timestamps within `max_diff` {max_diff:g} s: estimate spans "
            f"{te[0]:.6f}..{te[-1]:.6f}{shift}, ground truth {tg[0]:.6f}..{tg[-1]:.6f}; {_no_match_hint(est, gt)}"
        )
    return Association(ie, ig, "time")


def matchable(est: Trajectory, gt: Trajectory, max_diff: float = 0.01, offset: float = 0.0) -> int:
    """How many pairs a time association could make at most: the poses of each side inside the other's time
    span (widened by ``max_diff`` seconds), the smaller count."""
    te, tg = est.timestamps + offset, gt.timestamps
    in_gt = int(np.count_nonzero((te >= tg[0] - max_diff) & (te <= tg[-1] + max_diff)))
    in_est = int(np.count_nonzero((tg >= te[0] - max_diff) & (tg <= te[-1] + max_diff)))
    return min(in_gt, in_est)
