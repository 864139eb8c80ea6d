"""Trajectory files: TUM, KITTI, TartanAir and EuRoC readers/writers, and format detection.

Every reader returns a :class:`Trajectory` of camera-to-world poses ``T_wc`` (N, 4, 4) in metres with
timestamps in seconds. TartanAir's NED axes are converted to the camera convention (x right, y down,
z forward) here, once. EuRoC ground truth is body-to-world ``T_WB`` as the file gives it.

Formats carrying no timestamps (KITTI without a times file, TartanAir) keep their frame indices in
``Trajectory.frames`` and get ``timestamps = frames / fps``; :mod:`nfvo.io.association` says how such a
trajectory meets a timed one.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfvo.choices import TRAJECTORY_FORMATS as FORMATS
from nfvo.errors import TrajectoryError
from nfvo.geometry.lie import matrix_to_quat, quat_to_matrix
from nfvo.io.parsing import check_increasing, drop_repeats, read_rows, read_text, to_matrix, unit_quaternions
from nfvo.io.timestamps import format_timestamp, ns_to_seconds, seconds_to_ns

# Rotation blocks of KITTI lines must be orthonormal to this (files print 6-9 digits).
_ROT_TOL = 1e-3

TUM_HEADER = "# timestamp tx ty tz qx qy qz qw\n"
_EUROC_HEADER = (
    "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"
)


@dataclass
class Trajectory:
    """Timestamped camera-to-world poses.

    Attributes:
        timestamps: (N,) float64 seconds, strictly increasing.
        poses: (N, 4, 4) float64 camera-to-world ``T_wc``, metres; camera x right, y down, z forward (EuRoC
            files: body-to-world ``T_WB`` in the IMU's axes, as the file gives it;
            :func:`nfvo.io.groundtruth.body_to_camera` moves it into the camera).
        format: the format it was read from (one of :data:`FORMATS`).
        path: the file it was read from, if any.
        frames: (N,) int frame indices when the file carries no timestamps (then ``timestamps`` are
            ``frames / fps``, or the frames' own stamps when a record gives them); None when the timestamps
            are real.
        frames_from: where ``frames`` came from when something states them (``frame column`` of a 13-column
            KITTI file, a ``.json`` record beside the file, the caller's first frame); "" when they are just
            the row numbers.
    """

    timestamps: np.ndarray
    poses: np.ndarray
    format: str = "tum"
    path: str | None = None
    frames: np.ndarray | None = None
    frames_from: str = ""

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame, metres."""
        return self.poses[:, :3, 3]

    @property
    def length_m(self) -> float:
        """Path length in metres: the sum of the distances between consecutive positions."""
        if len(self) < 2:
            return 0.0
        return float(np.sum(np.linalg.norm(np.diff(self.positions, axis=0), axis=1)))

    @property
    def timed(self) -> bool:
        """True when the timestamps come from the file (not from frame indices)."""
        return self.frames is None

    def subset(self, idx: np.ndarray) -> Trajectory:
        """The trajectory restricted to the rows ``idx`` (int array, increasing)."""
        return Trajectory(
            self.timestamps[idx],
            self.poses[idx],
            self.format,
            self.path,
            None if self.frames is None else self.frames[idx],
            self.frames_from,
        )


# ----------------------------------------------------------------------------------------------- reading


def _poses_tq(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    T = np.zeros((len(t), 4, 4))
    T[:, :3, :3] = quat_to_matrix(q_xyzw)
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def _read_times(times_path, n_needed: int) -> np.ndarray:
    path = Path(times_path)
    rows, lines = read_rows(path)
    t = to_matrix(path, rows, lines, (1,), "times")[:, 0]
    check_increasing(path, t, lines)
    if len(t) < n_needed:
        raise TrajectoryError(f"{path}: {len(t)} timestamps for {n_needed} poses")
    return t


def _read_tum(path: Path, warn) -> Trajectory:
    rows, lines = read_rows(path)
    m = to_matrix(path, rows, lines, (8,), "TUM (t tx ty tz qx qy qz qw)")
    keep = drop_repeats(path, m[:, 0], lines, warn)
    m, lines = m[keep], [n for n, k in zip(lines, keep, strict=True) if k]
    q = unit_quaternions(path, m[:, 4:8], lines, warn)
    return Trajectory(m[:, 0].copy(), _poses_tq(m[:, 1:4], q), "tum", str(path))


def _read_kitti(path: Path, fps: float, times_path) -> Trajectory:
    rows, lines = read_rows(path)
    m = to_matrix(
        path, rows, lines, (12, 13), "KITTI (12 numbers of a 3x4 pose, optionally after a frame index)"
    )
    m13 = m.shape[1] == 13
    if m13:
        frames = m[:, 0]
        if np.any(frames != np.round(frames)) or np.any(frames < 0):
            raise TrajectoryError(f"{path}: the first of 13 columns must be a frame index (integer >= 0)")
        frames = frames.astype(np.int64)
        check_increasing(path, frames, lines, "frame index")
        m = m[:, 1:]
    else:
        frames = np.arange(len(m), dtype=np.int64)
    T = np.zeros((len(m), 4, 4))
    T[:, :3, :] = m.reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    R = T[:, :3, :3]
    err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (err > _ROT_TOL) | (det <= 0)
    if bad.any():
        i = int(np.argmax(bad))
        raise TrajectoryError(
            f"{path}:{lines[i]}: the 3x3 block is not a rotation (expected r11 r12 r13 tx r21 ...)"
        )
    if times_path is not None:
        t = _read_times(times_path, int(frames[-1]) + 1)[frames]
        return Trajectory(t, T, "kitti", str(path))
    return Trajectory(frames / float(fps), T, "kitti", str(path), frames, "frame column" if m13 else "")


def _read_tartanair(path: Path, fps: float, warn) -> Trajectory:
    from nfvo.geometry.ned import ned_to_camera

    rows, lines = read_rows(path)
    m = to_matrix(path, rows, lines, (7,), "TartanAir (tx ty tz qx qy qz qw, NED)")
    q = unit_quaternions(path, m[:, 3:7], lines, warn)
    frames = np.arange(len(m), dtype=np.int64)
    return Trajectory(
        frames / float(fps), ned_to_camera(_poses_tq(m[:, 0:3], q)), "tartanair", str(path), frames
    )


def _euroc_ns(rows, ns_float: np.ndarray) -> np.ndarray:
    """The nanosecond column as int64 when it is integral (a float64 holds 1.4e18 ns only to ~256 ns), else
    as the floats read."""
    try:
        return np.asarray([int(r[0]) for r in rows], dtype=np.int64)
    except ValueError:
        return ns_float


def _read_euroc(path: Path, warn) -> Trajectory:
    rows, lines = read_rows(path, ",")
    width = len(rows[0])
    if width < 8:
        raise TrajectoryError(
            f"{path}:{lines[0]}: {width} columns, a EuRoC ground-truth line has at least 8 "
            f"(t_ns, p_RS_R xyz, q_RS wxyz, ...)"
        )
    m = to_matrix(path, [r[:8] for r in rows], lines, (8,), "EuRoC")
    ns = _euroc_ns(rows, m[:, 0])
    keep = drop_repeats(path, ns, lines, warn)
    m, ns, lines = m[keep], ns[keep], [n for n, k in zip(lines, keep, strict=True) if k]
    t = ns_to_seconds(ns) if ns.dtype == np.int64 else ns / 1e9
    q = unit_quaternions(path, m[:, [5, 6, 7, 4]], lines, warn, order="qw qx qy qz")
    return Trajectory(t, _poses_tq(m[:, 1:4], q), "euroc", str(path))


def _euroc_like(header: str, first: list[str]) -> bool:
    """Whether a comma-separated file is EuRoC ground truth: its header names nanoseconds or ``p_RS_R``, it has
    the velocity and bias columns, or its first field is an integer nanosecond timestamp."""
    if any(key in header for key in ("[ns]", "(ns)", "p_RS_R")) or len(first) > 8:
        return True
    return first[0].isdigit() and int(first[0]) >= 10**12


def detect_format(path) -> str:
    """The format of a trajectory file, from its name, its header comments and its first pose line.

    EuRoC: comma-separated with a nanosecond header, more than 8 columns, or integer nanoseconds first;
    ``pose_left.txt`` or 7 columns: tartanair; 8 columns: tum; 12 or 13: kitti (any of these also
    comma-separated).
    Raises TrajectoryError when the file is missing, empty or of no known shape.
    """
    path = Path(path)
    text = read_text(path)
    rows, lines = read_rows(path, "auto", text)
    all_lines = text.splitlines()
    header = " ".join(all_lines[: lines[0] - 1])
    if "," in all_lines[lines[0] - 1] and _euroc_like(header, rows[0]):
        return "euroc"
    width = len(rows[0])
    if path.name.startswith("pose_") or width == 7:
        return "tartanair"
    if width == 8:
        return "tum"
    if width in (12, 13):
        return "kitti"
    raise TrajectoryError(
        f"{path}:{lines[0]}: cannot tell the format from {width} columns "
        f"(tum has 8, kitti 12, tartanair 7, euroc is csv); name the format (`format`, `gt_format`)"
    )


def read_trajectory(
    path,
    fmt: str | None = None,
    *,
    fps: float = 10.0,
    times_path=None,
    warn: Callable[[str], None] | None = None,
) -> Trajectory:
    """Read a trajectory file into camera-to-world poses.

    Args:
        path: the file.
        fmt: one of :data:`FORMATS`, or None to detect it (:func:`detect_format`).
        fps: frame rate for formats without timestamps (KITTI without ``times_path``, TartanAir).
        times_path: KITTI only: a times file (one timestamp in seconds per frame).
        warn: optional callable(str) for non-fatal problems (near-unit quaternions normalised).
    Returns:
        A :class:`Trajectory`; poses (N, 4, 4) T_wc in metres (EuRoC: body-to-world T_WB, see
        :class:`Trajectory`), timestamps (N,) seconds.
    Raises:
        TrajectoryError: one line naming the file (and line) on bad input.

    Examples:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "t.txt"
        >>> _ = p.write_text("0.0 1 2 3 0 0 0 1\\n0.1 1 2 4 0 0 0 1\\n")
        >>> tr = read_trajectory(p)
        >>> tr.format, len(tr), tr.length_m
        ('tum', 2, 1.0)
    """
    path = Path(path)
    detected = fmt is None
    fmt = detect_format(path) if fmt is None else fmt.lower()
    if fmt not in FORMATS:
        raise TrajectoryError(f"unknown trajectory format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fps <= 0:
        raise TrajectoryError(f"frame rate must be positive, got {fps}")
    if times_path is not None and fmt != "kitti":
        raise TrajectoryError(f"{path}: a times file only applies to KITTI poses, this is {fmt}")
    if fmt == "tum":
        return _read_tum(path, warn)
    if fmt == "kitti":
        return _read_kitti(path, fps, times_path)
    if fmt == "tartanair":
        try:
            return _read_tartanair(path, fps, warn)
        except TrajectoryError as exc:
            if not detected or path.name.startswith("pose_"):
                raise
            # 7 columns were taken for TartanAir: more often a TUM file that lost a column
            raise TrajectoryError(f"{exc}; its 7 columns were read as TartanAir (tx ty tz qx qy qz qw): a TUM file "
                                  "needs 8 (timestamp tx ty tz qx qy qz qw)") from None
    return _read_euroc(path, warn)


# ----------------------------------------------------------------------------------------------- writing


def _tq(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return poses[:, :3, 3], matrix_to_quat(poses[:, :3, :3])


def _fmt_rows(*cols: np.ndarray) -> str:
    mat = np.column_stack(cols)
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in mat)


def format_poses(fmt: str, timestamps, poses: np.ndarray) -> str:
    """The lines of poses (N, 4, 4) camera-to-world, metres, at ``timestamps`` (N,) seconds, without a header:
    ``tum`` (``t tx ty tz qx qy qz qw``) or ``kitti`` (the 12 numbers of the 3x4 block, no time); the one
    formatting of both, whole files (:func:`write_trajectory`) and streamed lines alike."""
    poses = np.asarray(poses, dtype=np.float64)
    if fmt == "kitti":
        return _fmt_rows(poses[:, :3, :].reshape(-1, 12))
    t, q = _tq(poses)
    body = _fmt_rows(t, q).splitlines()
    return "".join(f"{format_timestamp(s)} {b}\n" for s, b in zip(timestamps, body, strict=True))


def write_trajectory(path, traj: Trajectory, fmt: str = "tum") -> None:
    """Write ``traj`` atomically (temporary file, then rename).

    Args:
        path: output file.
        traj: poses (N, 4, 4) camera-to-world, metres; timestamps (N,) seconds.
        fmt: ``tum`` (``t tx ty tz qx qy qz qw``), ``kitti`` (12 numbers; a leading frame index column
            when ``traj.frames`` is not 0..N-1), ``tartanair`` (NED ``tx ty tz qx qy qz qw``) or ``euroc``
            (csv, ns timestamps, p xyz, q wxyz).
    """
    from nfvo.io.files import atomic_write

    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise TrajectoryError(f"unknown trajectory format {fmt!r}; choose one of {', '.join(FORMATS)}")
    poses = np.asarray(traj.poses, dtype=np.float64)
    if fmt == "tum":
        text = TUM_HEADER + format_poses("tum", traj.timestamps, poses)
    elif fmt == "kitti":
        text = format_poses("kitti", traj.timestamps, poses)
        frames = traj.frames
        if frames is not None and not np.array_equal(frames, np.arange(len(poses))):
            text = "".join(f"{int(f)} {line}\n" for f, line in zip(frames, text.splitlines(), strict=True))
    elif fmt == "tartanair":
        from nfvo.geometry.ned import camera_to_ned

        t, q = _tq(camera_to_ned(poses))
        text = _fmt_rows(t, q)
    else:
        t, q = _tq(poses)
        ns = [seconds_to_ns(s) for s in traj.timestamps]
        body = _fmt_rows(t, q[:, [3, 0, 1, 2]]).splitlines()
        text = (
            _EUROC_HEADER
            + "\n"
            + "".join(f"{n}," + b.replace(" ", ",") + "\n" for n, b in zip(ns, body, strict=True))
        )
    with atomic_write(os.fspath(path)) as fh:
        fh.write(text)


def from_poses(timestamps, poses, format: str = "tum") -> Trajectory:
    """A validated :class:`Trajectory` from arrays.

    Args:
        timestamps: (N,) seconds, strictly increasing.
        poses: (N, 4, 4) camera-to-world ``T_wc``, metres; rotation blocks orthonormal.
        format: the format name to record.
    Raises:
        TrajectoryError: on shape mismatch, non-finite values, non-increasing times or non-rotations.
    """
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != len(t):
        raise TrajectoryError(f"expected (N,) timestamps and (N, 4, 4) poses, got {t.shape} and {T.shape}")
    if not (np.isfinite(t).all() and np.isfinite(T).all()):
        raise TrajectoryError("trajectory has NaN or infinite values")
    if np.any(np.diff(t) <= 0):
        raise TrajectoryError("trajectory timestamps are not strictly increasing")
    R = T[:, :3, :3]
    if len(T) and np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max() > _ROT_TOL:
        raise TrajectoryError("trajectory poses have rotation blocks that are not orthonormal")
    return Trajectory(t.copy(), T.copy(), format)
