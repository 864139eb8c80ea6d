"""What a layout reader returns (:class:`Source`), what it is asked (:class:`Request`), and shared helpers."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfvo.choices import MAX_DIFF_S
from nfvo.errors import CalibrationError, SequenceError

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv"}
DEFAULT_FPS = 10.0
GT_MAX_DIFF = MAX_DIFF_S  # seconds, ground truth to frames: the tolerance of `nfvo eval` too
DEPTH_MAX_DIFF = 0.02  # seconds, depth maps to colour frames (TUM's associate.py default)
SYNTH_METADATA = "nfvo_synth.json"  # written by `nfvo synth` beside the layout it writes
CALIBRATION_HINT = "pass `intrinsics` FX,FY,CX,CY (pixels) or `fov` (degrees)"


@dataclass(frozen=True)
class Request:
    """What ``open_sequence`` asks of a reader.

    Attributes:
        camera: camera number (KITTI ``image_N``, EuRoC ``camN``), or None for the layout's default.
        fps: frame rate in Hz for layouts without timestamps, or None for the layout's default.
        own_gt: read the layout's own ground truth (False when the caller brings a ground-truth file).
        warn: callable(str) for non-fatal problems met while reading (bad quaternions ...), or None.
    """

    camera: int | None = None
    fps: float | None = None
    own_gt: bool = True
    warn: Callable[[str], None] | None = None


@dataclass
class Source:
    """What a layout reader finds, before frame selection, undistortion and resizing.

    Attributes:
        layout: the layout's name (one of ``nfvo.choices.LAYOUTS``).
        root: the sequence folder (or video file).
        images: one path per frame in time order (``video.mp4#i`` for video frames).
        timestamps: (N,) float64 seconds, one per image.
        timestamps_from: where the timestamps came from, for ``nfvo info``.
        K: (fx, fy, cx, cy) pixels of the images on disk (distorted when ``distortion`` is set), or None.
        K_size: (width, height) in pixels that K belongs to when frames may come resized (TartanAir), or None.
        distortion: ("radtan" | "equidistant", coefficients) of the images, or None.
        depths: one depth-map path (or None) per image, or None when the layout has no depth.
        gt: ground-truth ``Trajectory`` (camera-to-world; body-to-world for EuRoC, see ``T_BS``), or None.
        gt_by_index: row i of ``gt`` is frame i (KITTI, TartanAir) rather than matched by timestamp.
        calib_from: where K came from, for ``nfvo info``.
        calib_missing: why K is None, for the error message.
        T_BS: (4, 4) camera-to-body transform (EuRoC); body ground-truth poses are moved by it into the camera.
        T_BS_from: the file T_BS came from.
        notes: non-fatal warnings to show the user.
    """

    layout: str
    root: Path
    images: list[str]
    timestamps: np.ndarray
    timestamps_from: str
    K: tuple[float, float, float, float] | None = None
    K_size: tuple[int, int] | None = None
    distortion: tuple[str, np.ndarray] | None = None
    depths: list[str | None] | None = None
    gt: object | None = None
    gt_by_index: bool = False
    calib_from: str = ""
    calib_missing: str = ""
    T_BS: np.ndarray | None = None
    T_BS_from: str = ""
    notes: list[str] = field(default_factory=list)


def natural_key(name: str) -> list:
    """Sort key that orders ``img2`` before ``img10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_images(folder: Path) -> list[Path]:
    """The image files of ``folder`` in natural order."""
    return sorted(
        (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
        key=lambda p: natural_key(p.name),
    )


def read_number_column(path: Path) -> np.ndarray:
    """(N,) float64 first column of a text file (timestamps in seconds, one per line)."""
    try:
        values = [float(line.split()[0]) for line in path.read_text().splitlines() if line.strip()]
    except (ValueError, OSError) as exc:
        raise SequenceError(f"{path}: cannot read timestamps ({exc}); fix or remove the file") from None
    return np.asarray(values, dtype=np.float64)


def nominal_timestamps(n: int, fps: float | None) -> tuple[np.ndarray, float]:
    """(n,) float64 seconds ``i / fps`` (``DEFAULT_FPS`` when ``fps`` is None) and the rate used, Hz."""
    rate = fps or DEFAULT_FPS
    return np.arange(n) / rate, rate


def read_ground_truth(path: Path, fmt: str, request: Request, times_path: Path | None = None):
    """The layout's ground-truth file as a ``Trajectory`` (camera-to-world poses, metres; seconds)."""
    from nfvo.io.trajectory import read_trajectory

    return read_trajectory(path, fmt, fps=request.fps or DEFAULT_FPS, times_path=times_path, warn=request.warn)


def nearest(query: np.ndarray, ref: np.ndarray, max_diff: float) -> np.ndarray:
    """Index into sorted ``ref`` (seconds) of the nearest value to each ``query`` (seconds) within
    ``max_diff``, else -1."""
    if len(ref) == 0:
        return np.full(len(query), -1)
    j = np.clip(np.searchsorted(ref, query), 1, max(len(ref) - 1, 1))
    j0 = np.clip(j - 1, 0, len(ref) - 1)
    j = np.where(np.abs(ref[j0] - query) <= np.abs(ref[np.minimum(j, len(ref) - 1)] - query), j0,
                 np.minimum(j, len(ref) - 1))
    return np.where(np.abs(ref[j] - query) <= max_diff, j, -1)


def synth_camera(root: Path) -> tuple[tuple[float, float, float, float], tuple[int, int]] | None:
    """(fx, fy, cx, cy) pixels and (width, height) recorded by ``nfvo synth`` in the folder, or None."""
    meta = root / SYNTH_METADATA
    if not meta.is_file():
        return None
    try:
        info = json.loads(meta.read_text())
        c = info["camera"]
        return (float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"])), (int(info["width"]),
                                                                                   int(info["height"]))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CalibrationError(f"{meta}: unreadable camera ({exc}); fix the file or {CALIBRATION_HINT}") from None
