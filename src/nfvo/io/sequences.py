"""Image sequences of every layout behind one interface: frames, timestamps, the camera, ground truth, depth.

Layouts (detected from the folder, ``layout=`` overrides):

- ``kitti``: ``image_0`` (``camera=2`` for ``image_2``), ``calib.txt`` (``P0:`` / ``P2:`` rows), ``times.txt``
  (absent: nominal 10 Hz and a warning), ground truth ``poses/<name>.txt`` beside the sequence's folder
  (``<root>/poses/<name>.txt``) or two levels up (``dataset/sequences/XX`` + ``dataset/poses/XX.txt``).
- ``tum``: ``rgb.txt``, ``depth.txt`` (16-bit PNG, 5000 per metre), ``groundtruth.txt``; intrinsics of fr1/fr2/fr3
  from the folder name (TUM's published values). fr1 and fr2 images and depth are undistorted here with TUM's
  published coefficients, keeping those intrinsics (fr3 images are already undistorted), rather than
  the ROS default 525 525 319.5 239.5 on raw images; the residual error of that default is what we avoid.
- ``tartanair``: ``image_left/*_left.png``, ``depth_left/*_left_depth.npy``, ``pose_left.txt`` (NED, converted by
  the trajectory reader); fx = fy = 320, cx = 320, cy = 240; timestamps frame index / fps (10 Hz).
- ``euroc``: ``mav0/cam0/data.csv`` + ``data/``, ``sensor.yaml`` (pinhole, radial-tangential or equidistant,
  undistorted here), ground truth ``mav0/state_groundtruth_estimate0/data.csv`` (body poses) moved into the
  camera with ``T_BS``.
- ``folder``: images in natural order, intrinsics from ``fx/fy/cx/cy`` or ``fov``; timestamps from a ``times.txt``
  beside them or frame index / fps.
- ``video``: any file OpenCV opens; timestamps frame index / its frame rate.

Ground truth is always camera-to-world in the camera convention (x right, y down, z forward), associated to the
frames: by row for KITTI and TartanAir (row i is frame i), by nearest timestamp within 20 ms otherwise.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfvo.choices import LAYOUTS
from nfvo.errors import CalibrationError, SequenceError
from nfvo.geometry.camera import Camera

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv"}
DEFAULT_FPS = 10.0
GT_MAX_DIFF = 0.02  # seconds, nearest-timestamp association (TUM's associate.py default)
TUM_DEPTH_FACTOR = 5000.0  # depth PNG units per metre
TARTANAIR_INTRINSICS = (320.0, 320.0, 320.0, 240.0)
TARTANAIR_SIZE = (640, 480)  # every TartanAir frame is rendered at this size with these intrinsics
# TUM RGB-D published colour intrinsics and distortion (k1 k2 p1 p2 k3); fr3 images are already undistorted.
TUM_CAMERAS = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), None),
}
_CALIB_FLAGS = "--fx --fy --cx --cy (pixels) or --fov DEG"


@dataclass(frozen=True)
class Frame:
    """One decoded frame.

    Attributes:
        index: position in the selected sequence (0 .. len-1; skipped bad frames leave gaps).
        timestamp: seconds.
        gray: (H, W) float32 grey levels 0-255, undistorted and resized like ``Sequence.camera``.
        color: (H, W, 3) uint8 BGR, or None for grayscale sources.
        depth: (H, W) float32 z-depth in metres (NaN where unknown), or None.
        gt_pose: (4, 4) float64 camera-to-world ground-truth pose of this frame, or None.
        path: the file it came from (``video.mp4#123`` for video frames).
    """

    index: int
    timestamp: float
    gray: np.ndarray
    color: np.ndarray | None
    depth: np.ndarray | None
    gt_pose: np.ndarray | None
    path: str


@dataclass
class _Source:
    """What a layout reader finds, before selection, undistortion and resizing."""

    layout: str
    root: Path
    images: list[str]
    timestamps: np.ndarray
    timestamps_from: str
    K: tuple[float, float, float, float] | None = None
    K_size: tuple[int, int] | None = None  # image size K belongs to, when frames may come resized (TartanAir)
    distortion: tuple[str, np.ndarray] | None = None  # ("radtan" | "equidistant", coefficients)
    depths: list[str | None] | None = None
    gt: object | None = None  # Trajectory, camera-to-world
    gt_by_index: bool = False
    calib_from: str = ""
    calib_missing: str = ""  # why K is None, for the error message
    T_BS: np.ndarray | None = None  # EuRoC: camera-to-body; ground truth (body poses) is moved by it
    notes: list[str] = field(default_factory=list)


def _natural_key(name: str):
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def _list_images(folder: Path) -> list[Path]:
    return sorted(
        (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
        key=lambda p: _natural_key(p.name),
    )


def _read_number_column(path: Path) -> np.ndarray:
    try:
        values = [float(line.split()[0]) for line in path.read_text().splitlines() if line.strip()]
    except (ValueError, OSError) as exc:
        raise SequenceError(f"{path}: cannot read timestamps ({exc}); fix or remove the file") from None
    return np.asarray(values, dtype=np.float64)


def _read_trajectory(path: Path, fmt: str | None, *, fps: float, warn, times_path=None):
    from nfvo.io.trajectory import read_trajectory

    return read_trajectory(path, fmt, fps=fps, times_path=times_path, warn=warn)


# --------------------------------------------------------------------------------------------- layouts


def _kitti(root: Path, camera: int | None, fps: float | None, warn) -> _Source:
    cams = sorted(int(p.name[6:]) for p in root.glob("image_[0-9]") if p.is_dir())
    if camera is None:
        camera = 0 if 0 in cams or not cams else cams[0]
    image_dir = root / f"image_{camera}"
    if not image_dir.is_dir():
        raise SequenceError(f"{image_dir}: no such folder (cameras here: {cams or 'none'}); pass --camera N")
    images = _list_images(image_dir)
    notes: list[str] = []
    K = None
    calib = root / "calib.txt"
    if calib.is_file():
        for line in calib.read_text().splitlines():
            if line.startswith(f"P{camera}:"):
                try:
                    P = np.asarray([float(v) for v in line.split()[1:]], dtype=np.float64).reshape(3, 4)
                except ValueError:
                    raise CalibrationError(f"{calib}: bad P{camera}: row; fix it or pass {_CALIB_FLAGS}") from None
                K = (P[0, 0], P[1, 1], P[0, 2], P[1, 2])
    times = root / "times.txt"
    if times.is_file():
        timestamps, from_ = _read_number_column(times), "times.txt"
        if len(timestamps) != len(images):
            raise SequenceError(
                f"{times} has {len(timestamps)} lines for {len(images)} images in {image_dir}; fix or remove it"
            )
    else:
        rate = fps or DEFAULT_FPS
        timestamps, from_ = np.arange(len(images)) / rate, f"nominal {rate:g} Hz"
        if fps is None:
            notes.append(f"{root}: no times.txt; assuming the nominal KITTI rate of {rate:g} Hz (pass --fps)")
    gt = None
    for cand in (root.parent / "poses" / f"{root.name}.txt", root.parent.parent / "poses" / f"{root.name}.txt"):
        if cand.is_file():
            gt = _read_trajectory(
                cand, "kitti", fps=fps or DEFAULT_FPS, warn=warn, times_path=times if times.is_file() else None
            )
            break
    missing = f"{calib} has no P{camera}: row" if calib.is_file() else "no calib.txt"
    return _Source("kitti", root, [str(p) for p in images], timestamps, from_, K=K, gt=gt, gt_by_index=True,
                   calib_from=f"{calib.name} P{camera}" if K else "", calib_missing=missing, notes=notes)


def _read_assoc_list(path: Path) -> tuple[np.ndarray, list[str]]:
    stamps, names = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        try:
            stamps.append(float(parts[0]))
            names.append(parts[1])
        except (ValueError, IndexError):
            raise SequenceError(f"{path}:{n}: expected 'timestamp filename'; fix the line") from None
    return np.asarray(stamps, dtype=np.float64), names


def _nearest(query: np.ndarray, ref: np.ndarray, max_diff: float) -> np.ndarray:
    """Index into sorted ``ref`` of the nearest value to each ``query`` within ``max_diff``, else -1."""
    if len(ref) == 0:
        return np.full(len(query), -1)
    j = np.clip(np.searchsorted(ref, query), 1, max(len(ref) - 1, 1))
    j0 = np.clip(j - 1, 0, len(ref) - 1)
    j = np.where(np.abs(ref[j0] - query) <= np.abs(ref[np.minimum(j, len(ref) - 1)] - query), j0,
                 np.minimum(j, len(ref) - 1))
    return np.where(np.abs(ref[j] - query) <= max_diff, j, -1)


SYNTH_METADATA = "nfvo_synth.json"  # written by `nfvo synth` beside the layout it writes


def _synth_camera(root: Path) -> tuple[tuple[float, float, float, float], tuple[int, int]] | None:
    """(fx, fy, cx, cy) and (width, height) recorded by ``nfvo synth`` in the sequence folder, if any."""
    meta = root / SYNTH_METADATA
    if not meta.is_file():
        return None
    try:
        info = json.loads(meta.read_text())
        c = info["camera"]
        return (float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"])), (int(info["width"]),
                                                                                   int(info["height"]))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CalibrationError(f"{meta}: unreadable camera ({exc}); fix the file or pass --fx --fy --cx --cy") from exc


def _tum(root: Path, fps: float | None, warn) -> _Source:
    stamps, names = _read_assoc_list(root / "rgb.txt")
    order = np.argsort(stamps, kind="stable")
    stamps, names = stamps[order], [names[i] for i in order]
    depths = None
    if (root / "depth.txt").is_file():
        d_stamps, d_names = _read_assoc_list(root / "depth.txt")
        d_order = np.argsort(d_stamps, kind="stable")
        match = _nearest(stamps, d_stamps[d_order], GT_MAX_DIFF)
        depths = [str(root / d_names[d_order[j]]) if j >= 0 else None for j in match]
    K = distortion = K_size = None
    calib_from = ""
    for key, (k, d) in TUM_CAMERAS.items():
        if key in root.name:
            K, calib_from = k, f"TUM {key} published"
            distortion = ("radtan", np.asarray(d)) if d else None
    synth = _synth_camera(root)
    if synth is not None:
        (K, K_size), distortion, calib_from = synth, None, SYNTH_METADATA
    gt = None
    if (root / "groundtruth.txt").is_file():
        gt = _read_trajectory(root / "groundtruth.txt", "tum", fps=fps or DEFAULT_FPS, warn=warn)
    return _Source("tum", root, [str(root / n) for n in names], stamps, "rgb.txt", K=K, K_size=K_size,
                   distortion=distortion, depths=depths, gt=gt, calib_from=calib_from,
                   calib_missing=f"cannot tell the TUM camera (freiburg1/2/3) from the folder name {root.name!r}")


def _tartanair(root: Path, fps: float | None, warn) -> _Source:
    images = sorted((root / "image_left").glob("*_left.png"), key=lambda p: _natural_key(p.name))
    rate = fps or DEFAULT_FPS
    depths = None
    if (root / "depth_left").is_dir():
        depths = []
        for p in images:
            d = root / "depth_left" / f"{p.stem}_depth.npy"
            depths.append(str(d) if d.is_file() else None)
    gt = None
    if (root / "pose_left.txt").is_file():
        gt = _read_trajectory(root / "pose_left.txt", "tartanair", fps=rate, warn=warn)
    K, K_size, calib_from = TARTANAIR_INTRINSICS, TARTANAIR_SIZE, "TartanAir default"
    synth = _synth_camera(root)
    if synth is not None:
        (K, K_size), calib_from = synth, SYNTH_METADATA
    return _Source("tartanair", root, [str(p) for p in images], np.arange(len(images)) / rate,
                   f"frame index / {rate:g} Hz", K=K, K_size=K_size, depths=depths, gt=gt, gt_by_index=True,
                   calib_from=calib_from)


def _yaml_list(text: str, key: str) -> list[float] | None:
    m = re.search(rf"^\s*{key}\s*:\s*\[([^\]]*)\]", text, re.M)
    if not m:
        return None
    return [float(v) for v in m.group(1).replace("\n", " ").split(",") if v.strip()]


def _yaml_scalar(text: str, key: str) -> str | None:
    m = re.search(rf"^\s*{key}\s*:\s*([^#\n]+)", text, re.M)
    return m.group(1).strip().strip("'\"") if m else None


def _euroc_camera(yaml_path: Path) -> tuple[tuple, tuple | None, np.ndarray, float | None]:
    """Intrinsics, distortion, T_BS (4, 4) and rate of an ASL ``sensor.yaml`` (a tiny parser, no PyYAML)."""
    try:
        text = yaml_path.read_text()
        intr = _yaml_list(text, "intrinsics")
        coeffs = _yaml_list(text, "distortion_coefficients")
        m = re.search(r"T_BS\s*:.*?data\s*:\s*\[([^\]]*)\]", text, re.S)
        T_BS = np.asarray([float(v) for v in m.group(1).split(",")], dtype=np.float64).reshape(4, 4) if m else None
        rate = _yaml_scalar(text, "rate_hz")
    except (OSError, ValueError) as exc:
        raise CalibrationError(f"{yaml_path}: cannot parse ({exc}); fix it or pass {_CALIB_FLAGS}") from None
    model = (_yaml_scalar(text, "camera_model") or "pinhole").lower()
    if intr is None or len(intr) != 4 or model != "pinhole":
        raise CalibrationError(f"{yaml_path}: no pinhole 'intrinsics: [fu, fv, cu, cv]'; pass {_CALIB_FLAGS}")
    dist_model = (_yaml_scalar(text, "distortion_model") or "radial-tangential").lower()
    distortion = None
    if coeffs and any(coeffs):
        if dist_model in ("radial-tangential", "radtan", "plumb_bob"):
            distortion = ("radtan", np.asarray(coeffs))
        elif dist_model in ("equidistant", "fisheye"):
            distortion = ("equidistant", np.asarray(coeffs))
        else:
            raise CalibrationError(f"{yaml_path}: unsupported distortion_model {dist_model!r}; undistort first")
    if T_BS is None:
        T_BS = np.eye(4)
    return tuple(intr), distortion, T_BS, float(rate) if rate else None


def _euroc_cam_dir(root: Path, camera: int | None) -> Path:
    cam = f"cam{camera or 0}"
    for cand in (root / "mav0" / cam, root / cam, root):
        if (cand / "data.csv").is_file() and (cand / "data").is_dir():
            return cand
    raise SequenceError(f"{root}: no mav0/{cam}/data.csv with a data/ folder; check the path or pass --camera N")


def _euroc(root: Path, camera: int | None, fps: float | None, gt_override: bool, warn) -> _Source:
    cam_dir = _euroc_cam_dir(root, camera)
    stamps_ns, names = [], []
    for n, line in enumerate((cam_dir / "data.csv").read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        try:
            stamps_ns.append(int(parts[0]))
            names.append(parts[1])
        except (ValueError, IndexError):
            raise SequenceError(f"{cam_dir / 'data.csv'}:{n}: expected 'timestamp_ns,filename'") from None
    order = np.argsort(stamps_ns, kind="stable")
    timestamps = np.asarray(stamps_ns, dtype=np.int64)[order] * 1e-9
    images = [str(cam_dir / "data" / names[i]) for i in order]
    K = distortion = None
    T_BS = np.eye(4)
    if (cam_dir / "sensor.yaml").is_file():
        K, distortion, T_BS, _ = _euroc_camera(cam_dir / "sensor.yaml")
    gt = None
    mav0 = cam_dir.parent
    gt_csv = mav0 / "state_groundtruth_estimate0" / "data.csv"
    if not gt_override and gt_csv.is_file():
        gt = _read_trajectory(gt_csv, "euroc", fps=fps or DEFAULT_FPS, warn=warn)
    return _Source("euroc", root, images, timestamps, "data.csv", K=K, distortion=distortion, gt=gt,
                   calib_from=f"{cam_dir.name}/sensor.yaml" if K else "", T_BS=T_BS,
                   calib_missing=f"no {cam_dir / 'sensor.yaml'}")


def _folder(root: Path, fps: float | None) -> _Source:
    images = _list_images(root)
    times = root / "times.txt"
    notes: list[str] = []
    if times.is_file():
        timestamps, from_ = _read_number_column(times), "times.txt"
        if len(timestamps) != len(images):
            raise SequenceError(f"{times} has {len(timestamps)} lines for {len(images)} images; fix or remove it")
    else:
        rate = fps or DEFAULT_FPS
        timestamps, from_ = np.arange(len(images)) / rate, f"frame index / {rate:g} Hz"
        if fps is None:
            notes.append(f"{root}: no timestamps; assuming {rate:g} Hz (pass --fps)")
    return _Source("folder", root, [str(p) for p in images], timestamps, from_, notes=notes)


def _video(path: Path, fps: float | None) -> _Source:
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise SequenceError(f"{path}: OpenCV cannot open this video; convert it (e.g. ffmpeg -i IN out.mp4)")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    native = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    notes = []
    rate = fps or (native if native and np.isfinite(native) and native > 0 else None)
    if rate is None:
        rate = DEFAULT_FPS
        notes.append(f"{path}: no frame rate in the video; assuming {rate:g} Hz (pass --fps)")
    images = [f"{path}#{i}" for i in range(max(count, 0))]
    return _Source("video", path, images, np.arange(len(images)) / rate, f"video {rate:g} Hz", notes=notes)


def detect_layout(path: str | os.PathLike) -> tuple[str, Path]:
    """The layout of a sequence path and the root it reads from (an ``image_0`` folder gives its KITTI parent).

    Raises SequenceError when the path is missing or holds nothing readable.
    """
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"{path}: no such file or folder; check the path")
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            raise SequenceError(f"{path}: a single image, not a sequence; pass the folder that holds the images")
        return "video", path
    if re.fullmatch(r"image_\d", path.name) and (path.parent / "calib.txt").is_file():
        return "kitti", path.parent
    if path.name == "image_left" and (path.parent / "pose_left.txt").is_file():
        return "tartanair", path.parent
    if any((path / f"image_{i}").is_dir() for i in range(4)):
        return "kitti", path
    if (path / "sequences").is_dir():  # a KITTI dataset root: read its sequence when there is one
        seqs = sorted(p for p in (path / "sequences").iterdir() if p.is_dir())
        if len(seqs) == 1:
            return detect_layout(seqs[0])
        if seqs:
            raise SequenceError(f"{path}: a KITTI dataset of {len(seqs)} sequences; pass one, e.g. {seqs[0]}")
    if (path / "rgb.txt").is_file():
        return "tum", path
    if (path / "image_left").is_dir():
        return "tartanair", path
    if any((c / "data.csv").is_file() for c in (path / "mav0" / "cam0", path / "cam0", path)):
        return "euroc", path
    if path.name == "data" and (path.parent / "data.csv").is_file():
        return "euroc", path.parent
    if _list_images(path):
        return "folder", path
    videos = [p for p in path.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES]
    hint = f" (it holds a video: pass {videos[0]})" if len(videos) == 1 else ""
    raise SequenceError(f"{path}: no images and no known dataset layout found{hint}; pass a folder of images")


# --------------------------------------------------------------------------------------------- decoding


def _undistortion(K: tuple, distortion: tuple[str, np.ndarray], width: int, height: int):
    """Remap tables and the pinhole camera of the undistorted image (same size).

    Radial-tangential: the new camera is K itself. Equidistant (fisheye): OpenCV's new camera with balance 0.
    """
    import cv2

    Km = np.array([[K[0], 0.0, K[2]], [0.0, K[1], K[3]], [0.0, 0.0, 1.0]])
    model, coeffs = distortion
    size = (width, height)
    if model == "equidistant":
        D = np.asarray(coeffs[:4], dtype=np.float64).reshape(4, 1)
        newK = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(Km, D, size, np.eye(3), balance=0.0)
        maps = cv2.fisheye.initUndistortRectifyMap(Km, D, np.eye(3), newK, size, cv2.CV_16SC2)
    else:
        # Keep K (as TUM's and EuRoC's published pipelines do): square pixels stay square; EuRoC's barrel
        # distortion leaves every pixel valid, TUM fr1/fr2 lose ~6 % in the corners (border replicated).
        D = np.asarray(coeffs, dtype=np.float64)
        newK = Km
        maps = cv2.initUndistortRectifyMap(Km, D, None, newK, size, cv2.CV_16SC2)
    return maps, Camera(float(newK[0, 0]), float(newK[1, 1]), float(newK[0, 2]), float(newK[1, 2]), width, height)


def _png_jpeg_size(path: str) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header without decoding, or None if not recognised."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return None
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if head[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(head):
            if head[i] != 0xFF:
                return None
            marker = head[i + 1]
            seg = int.from_bytes(head[i + 2 : i + 4], "big")
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                return int.from_bytes(head[i + 7 : i + 9], "big"), int.from_bytes(head[i + 5 : i + 7], "big")
            i += 2 + seg
    return None


class _Bad:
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
        gt_path: file the ground truth came from, or None.
        has_depth: whether frames carry depth.
        undistorted: whether frames are undistorted here (the camera is then the new pinhole camera).
        warnings: the non-fatal problems found so far (bad frames skipped during iteration are appended).

    Iterating yields ``Frame`` objects, decoded lazily in background threads; ``seq[i]`` decodes one.
    """

    def __init__(self, src: _Source, *, camera: Camera, source_size: tuple[int, int], selection: np.ndarray,
                 undistort_maps, gt_poses: np.ndarray | None, gt_path: str | None, skip_bad: bool,
                 warn: Callable[[str], None] | None, calib_from: str):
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
        self.gt_path = gt_path
        self.warnings: list[str] = []
        self._warn = warn
        self._images = [src.images[i] for i in selection]
        self._depths = [src.depths[i] for i in selection] if self.has_depth else None
        self._maps = undistort_maps
        self._gt_poses = gt_poses  # (N, 4, 4) with NaN rows where uncovered, or None
        self._skip_bad = skip_bad
        self.ground_truth = None
        if gt_poses is not None:
            from nfvo.io.trajectory import from_poses

            ok = np.isfinite(gt_poses[:, 0, 0])
            self.ground_truth = from_poses(self.timestamps[ok], gt_poses[ok])
        for note in src.notes:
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

    # decoding ------------------------------------------------------------------------------------

    def _decode(self, i: int, depth: bool = True):
        """Frame i of the selection, or a _Bad. Runs in worker threads (OpenCV releases the GIL)."""
        import cv2

        path = self._images[i]
        img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if img is None or img.size == 0:
            return _Bad(i, path, "cannot decode image" if os.path.exists(path) else "file is missing")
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
            raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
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
            raise SequenceError(f"{item.path}: {item.reason} (frame {item.index}); fix or remove it, "
                                f"or pass --skip-bad to skip bad frames")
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
        """Compare every image's header size with the sequence's (no decoding); returns how many were checked.

        Raises SequenceError at the first mismatch unless ``skip_bad`` (then each mismatch is a warning).
        """
        checked = 0
        if self.layout == "video":
            return 0
        for i, path in enumerate(self._images):
            size = _png_jpeg_size(path)
            if size is None:
                continue
            checked += 1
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
            "gt_frames": self.gt_frames,
            "gt_length_m": float(self.ground_truth.length_m) if self.ground_truth is not None else None,
            "warnings": list(self.warnings),
        }


# --------------------------------------------------------------------------------------------- opening


def _first_size(src: _Source, selection: np.ndarray, skip_bad: bool) -> tuple[int, int]:
    import cv2

    if src.layout == "video":
        cap = cv2.VideoCapture(str(src.root))
        ok, img = cap.read()
        cap.release()
        if not ok:
            raise SequenceError(f"{src.root}: cannot decode the first video frame; convert the video")
        return img.shape[1], img.shape[0]
    for i in selection:
        img = cv2.imread(src.images[i], cv2.IMREAD_UNCHANGED)
        if img is not None and img.size:
            return img.shape[1], img.shape[0]
        if not skip_bad:
            raise SequenceError(f"{src.images[i]}: cannot decode image (frame {i}); fix or remove it, "
                                f"or pass --skip-bad to skip bad frames")
    raise SequenceError(f"{src.root}: none of the selected images can be decoded")


def _associate_gt(src: _Source, traj, selection: np.ndarray, by_index: bool, name: str, note) -> np.ndarray:
    """(N, 4, 4) ground-truth poses of the selected frames, NaN where none."""
    n_all = len(src.images)
    poses = np.full((len(selection), 4, 4), np.nan)
    if by_index:
        if len(traj) != n_all:
            note(f"ground truth {name} has {len(traj)} poses for {n_all} frames; row i is taken as frame i")
        frames = traj.frames if getattr(traj, "frames", None) is not None else np.arange(len(traj))
        row_of = np.full(max(n_all, int(frames.max()) + 1), -1)
        row_of[frames] = np.arange(len(frames))
        rows = row_of[selection]
        poses[rows >= 0] = traj.poses[rows[rows >= 0]]
    else:
        match = _nearest(src.timestamps[selection], np.asarray(traj.timestamps), GT_MAX_DIFF)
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
        gt: ground-truth file (TUM, KITTI, TartanAir or EuRoC format) replacing the layout's own. For EuRoC it
            is taken as body (IMU) poses like the dataset's files and moved into the camera with T_BS.
        resize: output width in pixels (height keeps the aspect ratio); ``max_width``: shrink only if wider.
        start, stop, stride: frame selection, like ``range(start, stop, stride)`` over the full sequence.
        skip_bad: skip unreadable or wrongly sized frames with a warning instead of raising.
        warn: callable(str) receiving non-fatal warnings as they arise (also kept in ``Sequence.warnings``).
    Returns:
        a ``Sequence``.
    Raises:
        SequenceError (CalibrationError for missing intrinsics), TrajectoryError for a bad ground-truth file.
    """
    for name, value, low in (("--fps", fps, 0), ("--fx", fx, 0), ("--fy", fy, 0), ("--resize", resize, 0),
                             ("--max-width", max_width, 0), ("--stride", stride, 0)):
        if value is not None and not value > low:
            raise SequenceError(f"{name} must be positive, got {value}")
    if fov is not None and not 0 < fov < 180:
        raise SequenceError(f"--fov must be between 0 and 180 degrees, got {fov}")
    if start < 0 or (stop is not None and stop < 0):
        raise SequenceError(f"--start/--stop must be >= 0, got {start}/{stop}")
    if resize is not None and max_width is not None:
        raise SequenceError("pass either --resize or --max-width, not both")
    if fov is not None and fx is not None:
        raise SequenceError("pass either --fov or --fx, not both")
    detected, root = detect_layout(path)
    if layout is None:
        layout = detected
    elif layout not in LAYOUTS:
        raise SequenceError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    elif detected in ("kitti", "tartanair", "euroc") and layout == "folder":
        root = Path(path)
    if camera is not None and layout not in ("kitti", "euroc"):
        raise SequenceError("--camera applies to the kitti and euroc layouts only")
    notes: list[str] = []
    note = notes.append
    if layout == "kitti":
        src = _kitti(root, camera, fps, warn)
    elif layout == "tum":
        if not (root / "rgb.txt").is_file():
            raise SequenceError(f"{root}: no rgb.txt, so not a TUM RGB-D sequence; check the path or --layout")
        src = _tum(root, fps, warn)
    elif layout == "tartanair":
        if not (root / "image_left").is_dir():
            raise SequenceError(f"{root}: no image_left folder, so not a TartanAir sequence; check --layout")
        src = _tartanair(root, fps, warn)
    elif layout == "euroc":
        src = _euroc(root, camera, fps, gt is not None, warn)
    elif layout == "folder":
        if root.is_file():
            raise SequenceError(f"{root}: a file, not a folder of images; check --layout")
        src = _folder(root, fps)
    else:
        if not root.is_file():
            raise SequenceError(f"{root}: not a video file; check --layout")
        src = _video(root, fps)
    notes.extend(src.notes)
    if not src.images:
        where = root / f"image_{camera or 0}" if layout == "kitti" else root
        raise SequenceError(f"{where}: no images found; pass a folder of images or a dataset folder")
    if src.layout != "video" and not Path(src.images[0]).exists() and layout in ("tum", "euroc"):
        raise SequenceError(f"{src.images[0]}: listed but missing; check the dataset is complete")
    selection = np.arange(len(src.images))[start:stop:stride]
    if len(selection) == 0:
        raise SequenceError(f"{root}: --start {start} --stop {stop} --stride {stride} selects no frames "
                            f"of {len(src.images)}")
    width, height = _first_size(src, selection, skip_bad)

    # intrinsics: the layout's, undistorted; then the user's overrides; then resizing
    maps = None
    calib_from = src.calib_from
    if src.K is not None and src.distortion is not None:
        maps, cam = _undistortion(src.K, src.distortion, width, height)
        calib_from += ", undistorted"
    elif src.K is not None and src.K_size is not None and src.K_size != (width, height):
        # A downsized copy of the dataset keeps its field of view: scale the default intrinsics with it.
        cam = Camera(*map(float, src.K), *src.K_size).resized(width, height)
        calib_from += f", scaled from {src.K_size[0]}x{src.K_size[1]}"
    elif src.K is not None:
        cam = Camera(*map(float, src.K), width, height)
    else:
        cam = None
    if fov is not None:
        cam, calib_from = Camera.from_fov(fov, width, height), f"--fov {fov:g}"
    elif fx is not None or fy is not None or cx is not None or cy is not None:
        base = cam
        if fx is None and base is None:
            raise CalibrationError(f"{root}: --fy/--cx/--cy given without --fx; pass --fx too")
        cam = Camera(
            float(fx if fx is not None else base.fx),
            float(fy if fy is not None else (fx if fx is not None else base.fy)),
            float(cx if cx is not None else (base.cx if base else (width - 1) / 2.0)),
            float(cy if cy is not None else (base.cy if base else (height - 1) / 2.0)),
            width,
            height,
        )
        calib_from = "command line" + (f" over {calib_from}" if calib_from else "")
    if cam is None:
        raise CalibrationError(f"{root}: {src.calib_missing or 'no calibration for a plain ' + layout}; "
                               f"pass {_CALIB_FLAGS}")
    new_width = resize if resize is not None else (max_width if max_width is not None and width > max_width
                                                   else None)
    if new_width is not None and new_width != width:
        new_height = max(1, int(round(height * new_width / width)))
        cam = cam.resized(int(new_width), new_height)

    # ground truth
    gt_poses = gt_path = None
    traj = src.gt
    by_index = src.gt_by_index
    if gt is not None:
        gt_file = Path(gt)
        if not gt_file.is_file():
            raise SequenceError(f"{gt_file}: no such ground-truth file; check --gt")
        from nfvo.io.trajectory import detect_format

        fmt = detect_format(gt_file)
        traj = _read_trajectory(gt_file, fmt, fps=fps or DEFAULT_FPS, warn=warn)
        by_index = fmt in ("kitti", "tartanair")
        gt_path = str(gt_file)
    elif traj is not None:
        gt_path = str(traj.path) if getattr(traj, "path", None) else None
    if traj is not None:
        if src.T_BS is not None:
            from nfvo.io.trajectory import from_poses

            traj = from_poses(traj.timestamps, traj.poses @ src.T_BS, format=traj.format)
        gt_poses = _associate_gt(src, traj, selection, by_index, gt_path or "", note)
        if not np.isfinite(gt_poses[:, 0, 0]).any():
            gt_poses = None
    src.notes = notes
    return Sequence(src, camera=cam, source_size=(width, height), selection=selection, undistort_maps=maps,
                    gt_poses=gt_poses, gt_path=gt_path if gt_poses is not None else None, skip_bad=skip_bad,
                    warn=warn, calib_from=calib_from)
