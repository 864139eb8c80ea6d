"""The record beside a KITTI-format trajectory nfvo writes (``traj.kitti`` -> ``traj.kitti.json``).

A KITTI line carries no time and no frame number, so ``nfvo track --start 100 --format kitti`` would otherwise
meet the ground truth's frames 0, 1, ... The record says which frame each row is: the sequence, its first
frame and stride, every row's frame index in the full sequence and timestamp (s), and the ground truth the run
had. It is written atomically just before the trajectory is renamed into place, and :func:`read_estimate`
reads it whenever it lies beside a KITTI file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from nfvo.errors import TrajectoryError

GENERATOR = "nfvo track"


def sidecar_path(out: str | os.PathLike) -> Path:
    """The record's path: the trajectory's name plus ``.json``."""
    out = Path(out)
    return out.with_name(out.name + ".json")


def frame_record(seq, positions: np.ndarray, fmt: str) -> dict:
    """The record of a trajectory whose rows are the frames at ``positions`` (indices into the selection of the
    :class:`~nfvo.io.sequences.Sequence` ``seq``)."""
    positions = np.asarray(positions, dtype=np.int64)
    frames = np.asarray(seq.frame_indices)[positions]
    steps = np.unique(np.diff(frames))
    return {
        "generator": GENERATOR,
        "format": fmt,
        "poses": len(frames),
        "sequence": os.path.abspath(os.fspath(seq.path)),
        "layout": seq.layout,
        "first_frame": int(frames[0]) if len(frames) else None,
        "stride": int(steps[0]) if len(steps) == 1 else None,
        "frames": [int(f) for f in frames],
        "timestamps": [float(t) for t in np.asarray(seq.timestamps)[positions]],
        "timestamps_from": seq.timestamps_from,
        "ground_truth": os.path.abspath(seq.gt_path) if seq.gt_path else None,
    }


def read_record(path: str | os.PathLike) -> dict | None:
    """The record beside the trajectory ``path``, or None when there is none (or it is not nfvo's)."""
    side = sidecar_path(path)
    if not side.is_file():
        return None
    try:
        record = json.loads(side.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        raise TrajectoryError(f"{side}: unreadable frame record of {Path(path).name}; fix or delete it") from None
    if not isinstance(record, dict) or record.get("generator") != GENERATOR:
        return None
    return record


def _with_record(traj, record: dict, side: Path):
    """``traj`` (a KITTI file's rows) with the recorded frames and timestamps."""
    try:
        frames = np.asarray(record["frames"], dtype=np.int64)
        stamps = np.asarray(record["timestamps"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise TrajectoryError(f"{side}: no usable frames in this record; delete it") from None
    if len(frames) != len(traj) or len(stamps) != len(traj):
        raise TrajectoryError(f"{side} records {len(frames)} rows but {traj.path} has {len(traj)}: the record is of "
                              "another run; delete it, or rerun the track that wrote the file")
    traj.frames, traj.timestamps, traj.frames_from = frames, stamps, side.name
    return traj


def read_estimate(path, fmt: str | None = None, *, fps: float = 10.0, times_path=None, gt_start: int | None = None,
                  warn: Callable[[str], None] | None = None):
    """An estimated trajectory, with its frames stated when something states them.

    Args:
        path, fmt, fps, times_path, warn: as :func:`nfvo.io.trajectory.read_trajectory`.
        gt_start: the frame of the ground truth that the estimate's first row is (rows then follow one frame
            apart); only for a file without timestamps or frame numbers.
    Returns:
        A :class:`~nfvo.io.trajectory.Trajectory` (camera-to-world, metres); a KITTI file with a record
        (:func:`frame_record`) beside it gets the record's frame indices and timestamps (s).
    Raises:
        TrajectoryError: a bad file, a record of another run, or ``gt_start`` on a file that states its frames.
    """
    from nfvo.io.trajectory import read_trajectory

    traj = read_trajectory(path, fmt, fps=fps, times_path=times_path, warn=warn)
    record = read_record(path) if traj.format == "kitti" and times_path is None else None
    if gt_start is not None:
        if traj.timed or traj.frames_from or record is not None:
            why = "has timestamps" if traj.timed else f"states its frames ({traj.frames_from or 'a .json record'})"
            raise TrajectoryError(f"{path}: `gt_start` is for a file without timestamps or frame numbers; this one "
                                  f"{why}")
        traj.frames = gt_start + np.arange(len(traj), dtype=np.int64)
        traj.timestamps, traj.frames_from = traj.frames / float(fps), "`gt_start`"
        return traj
    return traj if record is None else _with_record(traj, record, sidecar_path(path))
