"""The ground truth of a sequence's selected frames: the layout's own or a given file, in the camera frame.

Poses are camera-to-world ``T_wc`` (4, 4) in metres, camera axes x right, y down, z forward. EuRoC ground
truth holds body (IMU) poses ``T_WB``; they are moved into the camera with the sensor's ``T_BS``
(``T_WC = T_WB T_BS``). Association: by row for KITTI and TartanAir (row i is frame i), else the nearest
timestamp within ``GT_MAX_DIFF`` (10 ms, the tolerance of ``nfvo eval``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfvo.errors import SequenceError
from nfvo.io.layouts.base import GT_MAX_DIFF, Request, Source, nearest, read_ground_truth


@dataclass
class GroundTruth:
    """Ground-truth poses of the selected frames.

    Attributes:
        poses: (N, 4, 4) float64 camera-to-world poses, metres, NaN for frames without one.
        path: the file they came from.
        frame: which frame the poses are of, in words (``camera frame``, and how body poses were moved into it).
        trajectory: the whole ground truth as read (in the camera frame), before it met the frames: what
            ``nfvo track --gt`` scores against, as ``nfvo eval`` does with the file.
    """

    poses: np.ndarray
    path: str | None
    frame: str
    trajectory: object = None


def body_to_camera(traj, T_BS: np.ndarray):
    """``traj`` (body-to-world poses ``T_WB`` (N, 4, 4), metres) as camera-to-world poses ``T_WB T_BS``.

    Args:
        traj: a ``Trajectory`` of body poses (EuRoC ground truth).
        T_BS: (4, 4) camera-to-body transform in metres (``sensor.yaml``'s ``T_BS``).
    Returns:
        A ``Trajectory`` with the same timestamps, frames, format and path.
    """
    from nfvo.io.trajectory import Trajectory

    return Trajectory(traj.timestamps.copy(), traj.poses @ T_BS, traj.format, traj.path,
                      None if traj.frames is None else traj.frames.copy(), traj.frames_from)


def body_to_camera_of(traj, sensor_yaml: str | os.PathLike):
    """``traj`` (body-to-world poses, metres) moved into the camera of an EuRoC ``sensor_yaml`` (its ``T_BS``, as
    the EuRoC layout's own ground truth is); CalibrationError for a missing file or one without ``T_BS``."""
    from nfvo.errors import CalibrationError
    from nfvo.io.layouts.euroc import read_sensor

    if not Path(sensor_yaml).is_file():
        raise CalibrationError(f"{sensor_yaml}: no such sensor.yaml; check --gt-sensor")
    sensor = read_sensor(sensor_yaml)
    if not sensor.has_T_BS:
        raise CalibrationError(f"{sensor_yaml}: no T_BS in it; pass the camera's sensor.yaml (mav0/camN/sensor.yaml)")
    return body_to_camera(traj, sensor.T_BS)


def _by_row(traj, n_all: int, selection: np.ndarray, name: str, note) -> np.ndarray:
    """(N, 4, 4) poses of the selected frames, row i of ``traj`` being frame i (or its frame index)."""
    poses = np.full((len(selection), 4, 4), np.nan)
    if len(traj) != n_all:
        note(f"ground truth {name} has {len(traj)} poses for {n_all} frames; row i is taken as frame i")
    frames = traj.frames if getattr(traj, "frames", None) is not None else np.arange(len(traj))
    row_of = np.full(max(n_all, int(frames.max()) + 1), -1)
    row_of[frames] = np.arange(len(frames))
    rows = row_of[selection]
    poses[rows >= 0] = traj.poses[rows[rows >= 0]]
    return poses


def _associate(src: Source, traj, selection: np.ndarray, by_index: bool, name: str, note) -> np.ndarray:
    """(N, 4, 4) ground-truth poses of the selected frames, NaN where none; a note when some lack one."""
    if by_index:
        poses = _by_row(traj, len(src.images), selection, name, note)
    else:
        poses = np.full((len(selection), 4, 4), np.nan)
        match = nearest(src.timestamps[selection], np.asarray(traj.timestamps), GT_MAX_DIFF)
        poses[match >= 0] = traj.poses[match[match >= 0]]
    covered = int(np.isfinite(poses[:, 0, 0]).sum())
    if covered < len(selection):
        if by_index:
            how = "by row"
        else:
            t, tg = src.timestamps[selection], np.asarray(traj.timestamps)
            how = (f"within {GT_MAX_DIFF * 1000:g} ms; frames span {t[0]:.3f}..{t[-1]:.3f} s, "
                   f"ground truth {tg[0]:.3f}..{tg[-1]:.3f} s")
        note(f"ground truth {name} covers {covered} of {len(selection)} frames ({how}); the others have none")
    return poses


def _given_file(gt: str | os.PathLike, fps: float | None, warn):
    """The trajectory of a ground-truth file given by the caller, and whether its rows are frames."""
    from nfvo.io.trajectory import detect_format

    gt_file = Path(gt)
    if not gt_file.is_file():
        raise SequenceError(f"{gt_file}: no such ground-truth file; check `gt`")
    fmt = detect_format(gt_file)
    return read_ground_truth(gt_file, fmt, Request(fps=fps, warn=warn)), fmt in ("kitti", "tartanair")


def attach_ground_truth(src: Source, selection: np.ndarray, *, gt: str | os.PathLike | None = None,
                        fps: float | None = None, warn: Callable[[str], None] | None = None,
                        note: Callable[[str], None]) -> GroundTruth | None:
    """Ground truth of the selected frames: the file ``gt`` when given, else the layout's own.

    Args:
        src: what the layout reader found (``src.gt``, ``src.T_BS``).
        selection: (N,) indices of the selected frames into ``src.images``.
        gt: a ground-truth file (TUM, KITTI, TartanAir or EuRoC format) replacing the layout's; for EuRoC it is
            taken as body poses, like the dataset's own, and moved into the camera with T_BS.
        fps: frame rate for ground-truth formats without timestamps (default 10 Hz).
        warn: callable(str) for problems found while reading the file.
        note: callable(str) receiving the association's remarks (frames without ground truth).
    Returns:
        A :class:`GroundTruth` (camera-to-world poses, metres), or None when no selected frame has one.
    """
    traj, by_index, path = src.gt, src.gt_by_index, None
    if gt is not None:
        traj, by_index = _given_file(gt, fps, warn)
        path = str(gt)
    elif traj is not None:
        path = str(traj.path) if getattr(traj, "path", None) else None
    if traj is None:
        return None
    frame = "camera frame"
    if src.T_BS is not None:
        traj = body_to_camera(traj, src.T_BS)
        frame = (f"camera frame (body poses times T_BS of {src.T_BS_from})" if src.T_BS_from
                 else "body frame (no sensor.yaml with a T_BS: taken as the camera's)")
    poses = _associate(src, traj, selection, by_index, path or "", note)
    if not np.isfinite(poses[:, 0, 0]).any():
        return None
    return GroundTruth(poses, path, frame, traj)
