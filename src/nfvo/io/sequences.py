"""Image sequences of every layout behind one interface: frames, timestamps, the camera, ground truth, depth.

The layouts (KITTI, TUM RGB-D, TartanAir, EuRoC, a folder of images, a video) and what each reads are
described in :mod:`nfvo.io.layouts`; ``layout=`` overrides the detected one. :func:`open_sequence` reads the
layout, selects frames, resolves the camera (:func:`nfvo.io.calibration.resolve_camera`: undistortion, the
caller's intrinsics, resizing) and attaches the ground truth (:func:`nfvo.io.groundtruth.attach_ground_truth`).

Ground truth is always camera-to-world in the camera convention (x right, y down, z forward), associated to the
frames: by row for KITTI and TartanAir (row i is frame i), by nearest timestamp within 10 ms otherwise.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfvo.choices import LAYOUTS
from nfvo.errors import FrameError, SequenceError
from nfvo.geometry.camera import Camera
from nfvo.io.calibration import resolve_camera
from nfvo.io.groundtruth import GroundTruth, attach_ground_truth
from nfvo.io.imagefile import check_header, read_image
from nfvo.io.layouts import READERS, Request, Source, detect_layout
from nfvo.io.layouts.tum import TUM_CAMERAS, TUM_DEPTH_FACTOR

__all__ = ["TUM_CAMERAS", "Frame", "Sequence", "detect_layout", "open_sequence"]


@dataclass(frozen=True)
class Frame:
    """One decoded frame.

    Attributes:
        index: position in the selected sequence (0 .. len-1; skipped bad frames leave gaps).
        timestamp: seconds.
        gray: (H, W) float32 grey levels 0-255, undistorted and resized like ``Sequence.camera``.
        color: (H, W, 3) uint8 BGR, or None for grayscale sources.
        depth: (H, W) float32 z-depth in metres (NaN where unknown), or None.
        gt_pose: (4, 4) float64 camera-to-world ground-truth pose of this frame, metres, or None.
        path: the file it came from (``video.mp4#123`` for video frames).
    """

    index: int
    timestamp: float
    gray: np.ndarray
    color: np.ndarray | None
    depth: np.ndarray | None
    gt_pose: np.ndarray | None
    path: str


class _Bad:
    """A frame that could not be delivered, and why."""

    def __init__(self, index: int, path: str, reason: str):
        self.index, self.path, self.reason = index, path, reason


class Sequence:
    """An image sequence of any layout: the selected frames, their timestamps, camera and ground truth.

    Attributes:
        layout: one of ``LAYOUTS``.
        path: the root folder (or video file).
        camera: ``Camera`` of the frames as delivered (after undistortion and resizing).
        source_size: (width, height) of the images on disk.
        timestamps: (N,) float64 seconds of the selected frames.
        timestamps_from: where the timestamps came from (``times.txt``, ``nominal 10 Hz`` ...).
        frame_indices: (N,) indices of the selected frames in the full sequence.
        ground_truth: ``Trajectory`` (camera-to-world) at the timestamps of the frames it covers, or None.
        gt_trajectory: the whole ground-truth ``Trajectory`` as read (camera frame), or None: what evaluation
            scores against, so ``nfvo track --gt`` and ``nfvo eval`` associate the same way.
        gt_path: file the ground truth came from, or None.
        gt_frame: which frame the ground-truth poses are of, in words (EuRoC: body poses moved by ``T_BS``).
        has_depth: whether frames carry depth.
        undistorted: whether frames are undistorted here (the camera is then the new pinhole camera).
        warnings: the non-fatal problems found so far (bad frames skipped during iteration are appended).

    Iterating yields ``Frame`` objects, decoded lazily in background threads; ``seq[i]`` decodes one.
    """

    def __init__(self, src: Source, *, camera: Camera, source_size: tuple[int, int], selection: np.ndarray,
                 undistort_maps, gt: GroundTruth | None, skip_bad: bool, warn: Callable[[str], None] | None,
                 calib_from: str, notes: list[str]):
        self.layout = src.layout
        self.path = src.root
        self.camera = camera
        self.source_size = source_size
        self.frame_indices = selection
        self.timestamps = src.timestamps[selection].astype(np.float64)
        self.timestamps_from = src.timestamps_from
        self.calib_from = calib_from
        self.has_depth = src.depths is not None and any(src.depths[i] is not None for i in selection)
        self.undistorted = undistort_maps is not None
        self.gt_path = gt.path if gt is not None else None
        self.gt_frame = gt.frame if gt is not None else None
        self.gt_trajectory = gt.trajectory if gt is not None else None
        self.warnings: list[str] = []
        self._warn = warn
        self._images = [src.images[i] for i in selection]
        self._depths = [src.depths[i] for i in selection] if self.has_depth else None
        self._maps = undistort_maps
        self._gt_poses = gt.poses if gt is not None else None  # (N, 4, 4), NaN rows where uncovered
        self._skip_bad = skip_bad
        self.ground_truth = None
        if gt is not None:
            from nfvo.io.trajectory import from_poses

            ok = np.isfinite(gt.poses[:, 0, 0])
            self.ground_truth = from_poses(self.timestamps[ok], gt.poses[ok])
        for note in notes:
            self._note(note)

    def _note(self, message: str) -> None:
        self.warnings.append(message)
        if self._warn is not None:
            self._warn(message)

    def __len__(self) -> int:
        return len(self._images)

    @property
    def fps(self) -> float:
        """Frame rate of the selected frames, Hz (from the median timestamp step)."""
        if len(self.timestamps) < 2:
            return float("nan")
        return float(1.0 / np.median(np.diff(self.timestamps)))

    @property
    def gt_frames(self) -> int:
        """How many selected frames have a ground-truth pose."""
        return 0 if self.ground_truth is None else len(self.ground_truth)

    @property
    def image_paths(self) -> list[str]:
        """The selected frames' files, in order (``video.mp4#i`` for video frames)."""
        return list(self._images)

    @property
    def depth_paths(self) -> list[str | None]:
        """The selected frames' depth-map files (None where a frame has none; empty without depth)."""
        return list(self._depths or [])

    # decoding ------------------------------------------------------------------------------------

    def _decode(self, i: int, depth: bool = True):
        """Frame i of the selection, or a _Bad. Runs in worker threads (OpenCV releases the GIL)."""
        path = self._images[i]
        img, why = read_image(path)
        if img is None:
            return _Bad(i, path, why)
        return self._finish(i, path, img, depth)

    def _finish(self, i: int, path: str, img: np.ndarray, depth: bool = True):
        import cv2

        from nfvo.geometry.warp import to_gray255

        if img.shape[1] != self.source_size[0] or img.shape[0] != self.source_size[1]:
            return _Bad(i, path, f"image is {img.shape[1]}x{img.shape[0]} but the sequence is "
                                 f"{self.source_size[0]}x{self.source_size[1]}; all frames must have the same size")
        if img.dtype == np.uint16:
            img = (img / 257.0).astype(np.float32)
        if img.ndim == 3 and img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        elif img.ndim == 3 and img.shape[2] == 1:
            img = img[..., 0]
        if self._maps is not None:
            img = cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        size = (self.camera.width, self.camera.height)
        if size != self.source_size:
            shrink = size[0] < self.source_size[0]
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        color = img if img.ndim == 3 and img.dtype == np.uint8 else None
        depth = self._read_depth(i) if depth and self._depths is not None else None
        gt = None
        if self._gt_poses is not None and np.isfinite(self._gt_poses[i, 0, 0]):
            gt = self._gt_poses[i].copy()
        return Frame(i, float(self.timestamps[i]), to_gray255(img), color, depth, gt, path)

    def _read_depth(self, i: int) -> np.ndarray | None:
        import cv2

        path = self._depths[i]
        if path is None:
            return None
        if path.endswith(".npy"):
            try:
                depth = np.load(path).astype(np.float32)
            except (OSError, ValueError):
                return None
        else:
            raw, _ = read_image(path)
            if raw is None:
                return None
            depth = raw.astype(np.float32) / TUM_DEPTH_FACTOR
            depth[raw == 0] = np.nan
        if self._maps is not None:
            depth = cv2.remap(depth, self._maps[0], self._maps[1], cv2.INTER_NEAREST, borderValue=np.nan)
        size = (self.camera.width, self.camera.height)
        if depth.shape[::-1] != size:
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        return depth

    def _video_frames(self, depth: bool) -> Iterator:
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            wanted = self.frame_indices
            pos = 0
            for i, src_index in enumerate(wanted):
                while pos < src_index:
                    if not cap.grab():
                        break
                    pos += 1
                ok, img = cap.read()
                pos += 1
                if not ok:
                    self._note(f"{self.path}: video ended after {pos - 1} frames, before frame {src_index}")
                    return
                yield self._finish(i, self._images[i], img, depth)
        finally:
            cap.release()

    def _checked(self, item) -> Frame | None:
        if isinstance(item, Frame):
            return item
        if not self._skip_bad:
            raise FrameError(f"{item.path}: {item.reason} (frame {item.index})",
                             "fix or remove it, or pass `skip_bad` to skip bad frames")
        self._note(f"skipped {item.path}: {item.reason} (frame {item.index}, t={self.timestamps[item.index]:.6f})")
        return None

    def frames(self, workers: int = 2, prefetch: int = 8, depth: bool = True) -> Iterator[Frame]:
        """Decoded frames in order, ``workers`` threads decoding up to ``prefetch`` frames ahead.

        ``depth=False`` skips reading depth maps (``Frame.depth`` is then None) when only images are needed.

        Raises SequenceError at an unreadable or wrongly sized frame unless ``skip_bad`` was set, in which case
        the frame is skipped with a warning (the following frames keep their own index and timestamp).
        """
        if self.layout == "video":
            for item in self._video_frames(depth):
                frame = self._checked(item)
                if frame is not None:
                    yield frame
            return
        if workers <= 1:
            for i in range(len(self)):
                frame = self._checked(self._decode(i, depth))
                if frame is not None:
                    yield frame
            return
        pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="nfvo-decode")
        try:
            pending = [pool.submit(self._decode, i, depth) for i in range(min(prefetch, len(self)))]
            next_i = len(pending)
            head = 0
            while head < len(pending):
                item = pending[head].result()
                pending[head] = None
                head += 1
                if next_i < len(self):
                    pending.append(pool.submit(self._decode, next_i, depth))
                    next_i += 1
                frame = self._checked(item)
                if frame is not None:
                    yield frame
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i %= len(self)
        if self.layout == "video":
            raise TypeError("video sequences are read in order; iterate instead")
        frame = self._checked(self._decode(i))
        if frame is None:
            raise SequenceError(f"{self._images[i]}: unreadable frame {i}")
        return frame

    def check_sizes(self) -> int:
        """Check every image's first bytes (the format its extension names) and header size against the
        sequence's, without decoding; returns how many headers passed.

        Raises SequenceError at the first bad header unless ``skip_bad`` (then each is a warning).
        """
        checked = 0
        if self.layout == "video":
            return 0
        for i, path in enumerate(self._images):
            size, why = check_header(path)
            if why is not None:
                self._checked(_Bad(i, path, why))
                continue
            checked += 1
            if size is None:
                continue
            if size != self.source_size:
                self._checked(_Bad(i, path, f"image is {size[0]}x{size[1]} but the sequence is "
                                            f"{self.source_size[0]}x{self.source_size[1]}; all frames must have "
                                            f"the same size"))
        return checked

    def describe(self) -> dict:
        """A JSON-ready summary (what ``nfvo info --json`` prints)."""
        cam = self.camera
        return {
            "layout": self.layout,
            "path": str(self.path),
            "frames": len(self),
            "width": cam.width,
            "height": cam.height,
            "source_width": self.source_size[0],
            "source_height": self.source_size[1],
            "fx": cam.fx,
            "fy": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "intrinsics_from": self.calib_from,
            "undistorted": self.undistorted,
            "fps": self.fps,
            "timestamps_from": self.timestamps_from,
            "duration_s": float(self.timestamps[-1] - self.timestamps[0]) if len(self) else 0.0,
            "first_timestamp": float(self.timestamps[0]) if len(self) else None,
            "has_depth": self.has_depth,
            "has_gt": self.ground_truth is not None,
            "gt_path": self.gt_path,
            "gt_frame": self.gt_frame,
            "gt_frames": self.gt_frames,
            "gt_length_m": float(self.ground_truth.length_m) if self.ground_truth is not None else None,
            "warnings": list(self.warnings),
        }


# --------------------------------------------------------------------------------------------- opening


def _check_options(*, fps, fx, fy, resize, max_width, stride, fov, start, stop) -> None:
    """Refuse option values no layout can use (one line naming the parameter)."""
    for name, value in (("fps", fps), ("fx", fx), ("fy", fy), ("resize", resize), ("max_width", max_width),
                        ("stride", stride)):
        if value is not None and not value > 0:
            raise SequenceError(f"`{name}` must be positive, got {value}")
    if fov is not None and not 0 < fov < 180:
        raise SequenceError(f"`fov` must be between 0 and 180 degrees, got {fov}")
    if start < 0 or (stop is not None and stop < 0):
        raise SequenceError(f"`start`/`stop` must be >= 0, got {start}/{stop}")
    if resize is not None and max_width is not None:
        raise SequenceError("pass either `resize` or `max_width`, not both")
    if fov is not None and fx is not None:
        raise SequenceError("pass either `fov` or `intrinsics`, not both")


def _layout_and_root(path, layout: str | None, camera: int | None) -> tuple[str, Path]:
    if layout == "video" and Path(path).is_file():  # the caller says it is a video, whatever its extension
        return layout, Path(path)
    detected, root = detect_layout(path)
    if layout is None:
        layout = detected
    elif layout not in LAYOUTS:
        raise SequenceError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    elif detected in ("kitti", "tartanair", "euroc") and layout == "folder":
        root = Path(path)
    if camera is not None and layout not in ("kitti", "euroc"):
        raise SequenceError("`camera` applies to the kitti and euroc layouts only")
    return layout, root


def _first_size(src: Source, selection: np.ndarray, skip_bad: bool) -> tuple[int, int]:
    """(width, height) in pixels of the first decodable selected frame."""
    import cv2

    if src.layout == "video":
        cap = cv2.VideoCapture(str(src.root))
        ok, img = cap.read()
        cap.release()
        if not ok:
            raise SequenceError(f"{src.root}: cannot decode the first video frame; convert the video")
        return img.shape[1], img.shape[0]
    for i in selection:
        img, why = read_image(src.images[i])
        if img is not None:
            return img.shape[1], img.shape[0]
        if not skip_bad:
            raise SequenceError(f"{src.images[i]}: {why} (frame {i}); fix or remove it, "
                                f"or pass `skip_bad` to skip bad frames")
    raise SequenceError(f"{src.root}: none of the selected images can be decoded")


def _selection(src: Source, start: int, stop: int | None, stride: int) -> np.ndarray:
    if not src.images:
        raise SequenceError(f"{src.root}: no images found; pass a folder of images or a dataset folder")
    if src.layout in ("tum", "euroc") and not Path(src.images[0]).exists():
        raise SequenceError(f"{src.images[0]}: listed but missing; check the dataset is complete")
    selection = np.arange(len(src.images))[start:stop:stride]
    if len(selection) == 0:
        raise SequenceError(f"{src.root}: `start` {start} `stop` {stop} `stride` {stride} selects no frames "
                            f"of {len(src.images)}")
    return selection


def open_sequence(
    path: str | os.PathLike,
    layout: str | None = None,
    *,
    camera: int | None = None,
    fps: float | None = None,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    fov: float | None = None,
    gt: str | os.PathLike | None = None,
    resize: int | None = None,
    max_width: int | None = None,
    start: int = 0,
    stop: int | None = None,
    stride: int = 1,
    skip_bad: bool = False,
    warn: Callable[[str], None] | None = None,
) -> Sequence:
    """Open an image sequence of any layout.

    Args:
        path: dataset folder, image folder or video file.
        layout: one of ``LAYOUTS``; detected when None.
        camera: KITTI camera number (``image_N``, ``PN:``) or EuRoC ``camN``.
        fps: frame rate for layouts without timestamps (default 10 Hz; a video's own rate).
        fx, fy, cx, cy: intrinsics in pixels of the undistorted, full-size image (override the layout's).
            fy defaults to fx, cx/cy to the image centre.
        fov: horizontal field of view in degrees (square pixels, centred principal point), instead of fx.
        gt: ground-truth file (TUM, KITTI, TartanAir or EuRoC format) replacing the layout's own. For EuRoC it is
            taken as body (IMU) poses like the dataset's files and moved into the camera with T_BS.
        resize: output width in pixels (height keeps the aspect ratio); ``max_width``: shrink only if wider.
        start, stop, stride: frame selection, like ``range(start, stop, stride)`` over the full sequence.
        skip_bad: skip unreadable or wrongly sized frames with a warning instead of raising.
        warn: callable(str) receiving non-fatal warnings as they arise (also kept in ``Sequence.warnings``).
    Returns:
        a ``Sequence``.
    Raises:
        SequenceError (CalibrationError for missing intrinsics), TrajectoryError for a bad ground-truth file.
    """
    _check_options(fps=fps, fx=fx, fy=fy, resize=resize, max_width=max_width, stride=stride, fov=fov,
                   start=start, stop=stop)
    layout, root = _layout_and_root(path, layout, camera)
    src = READERS[layout](root, Request(camera=camera, fps=fps, own_gt=gt is None, warn=warn))
    notes = list(src.notes)
    selection = _selection(src, start, stop, stride)
    width, height = _first_size(src, selection, skip_bad)
    cam, maps, calib_from = resolve_camera(src, width, height, fx=fx, fy=fy, cx=cx, cy=cy, fov=fov,
                                           resize=resize, max_width=max_width)
    truth = attach_ground_truth(src, selection, gt=gt, fps=fps, warn=warn, note=notes.append)
    return Sequence(src, camera=cam, source_size=(width, height), selection=selection, undistort_maps=maps,
                    gt=truth, skip_bad=skip_bad, warn=warn, calib_from=calib_from, notes=notes)
