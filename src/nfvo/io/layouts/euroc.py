"""EuRoC MAV (ASL layout): ``mav0/camN/data.csv`` + ``data/``, ``sensor.yaml``, ``state_groundtruth_estimate0``.

``sensor.yaml`` gives a pinhole camera with radial-tangential or equidistant distortion (undistorted when the
frames are read) and ``T_BS``, the camera-to-body transform. The ground truth (``data.csv`` of
``state_groundtruth_estimate0``) holds body (IMU) poses ``T_WB``; readers move them into the camera with
``T_WC = T_WB T_BS``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfvo.errors import CalibrationError, SequenceError
from nfvo.io.layouts.base import CALIBRATION_HINT, Request, Source, read_ground_truth
from nfvo.io.timestamps import ns_to_seconds

_RADTAN = ("radial-tangential", "radtan", "plumb_bob")
_EQUIDISTANT = ("equidistant", "fisheye")


@dataclass(frozen=True)
class Sensor:
    """An ASL ``sensor.yaml`` of a camera.

    Attributes:
        K: (fu, fv, cu, cv) pixels of the distorted image, or None when the file has no pinhole intrinsics.
        distortion: ("radtan" | "equidistant", coefficients), or None when there is none.
        T_BS: (4, 4) float64 camera-to-body transform (metres), identity when the file has none.
        has_T_BS: whether the file gives ``T_BS``.
        rate_hz: the camera's rate, or None.
    """

    K: tuple[float, float, float, float] | None
    distortion: tuple[str, np.ndarray] | None
    T_BS: np.ndarray
    has_T_BS: bool
    rate_hz: float | None


def _load_yaml(path: Path) -> dict:
    """The mapping of a YAML file as OpenCV or the ASL tools write it (``%YAML:1.0``, ``!!opencv-matrix``)."""
    import yaml

    class _Loader(yaml.SafeLoader):
        """Safe loading that reads OpenCV's tagged matrices as plain mappings."""

    _Loader.add_multi_constructor("tag:yaml.org,2002:opencv-", lambda loader, _, node: loader.construct_mapping(node))
    try:
        text = path.read_text()
        # OpenCV's "%YAML:1.0" directive is not YAML; drop it (PyYAML reads YAML 1.1)
        if text.startswith("%YAML:"):
            text = text.split("\n", 1)[1] if "\n" in text else ""
        doc = yaml.load(text, Loader=_Loader)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CalibrationError(f"{path}: cannot parse ({reason}); fix it or {CALIBRATION_HINT}") from None
    if not isinstance(doc, dict):
        raise CalibrationError(f"{path}: not a YAML mapping; fix it or {CALIBRATION_HINT}")
    return doc


def _numbers(path: Path, value, key: str, count: int | None = None) -> np.ndarray | None:
    """A list of numbers under ``key`` as float64, or None when absent."""
    if value is None:
        return None
    try:
        out = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: '{key}' is not a list of numbers; fix the file") from None
    if (count is not None and len(out) != count) or not np.isfinite(out).all():
        want = f"{count} finite numbers" if count is not None else "finite numbers"
        raise CalibrationError(f"{path}: '{key}' must hold {want}, got {value!r}; fix the file")
    return out


def _transform(path: Path, node) -> np.ndarray | None:
    """(4, 4) float64 of a ``T_BS`` node (``{rows: 4, cols: 4, data: [...]}`` or a bare list), or None."""
    if node is None:
        return None
    data = node.get("data") if isinstance(node, dict) else node
    T = _numbers(path, data, "T_BS.data", 16).reshape(4, 4)
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{path}: T_BS is not a rigid transform (row-major 4x4); fix the file")
    return T


def _distortion(path: Path, doc: dict) -> tuple[str, np.ndarray] | None:
    coeffs = _numbers(path, doc.get("distortion_coefficients"), "distortion_coefficients")
    if coeffs is None or not coeffs.any():
        return None
    model = str(doc.get("distortion_model") or "radial-tangential").lower()
    if model in _RADTAN:
        return "radtan", coeffs
    if model in _EQUIDISTANT:
        return "equidistant", coeffs
    raise CalibrationError(f"{path}: unsupported distortion_model {model!r}; undistort the images first")


def read_sensor(path: str | Path) -> Sensor:
    """Parse an ASL camera ``sensor.yaml`` (intrinsics, distortion, ``T_BS``, rate).

    Raises:
        CalibrationError: unreadable YAML, malformed numbers, a non-rigid ``T_BS`` or an unsupported model.
    """
    path = Path(path)
    doc = _load_yaml(path)
    intr = _numbers(path, doc.get("intrinsics"), "intrinsics")
    model = str(doc.get("camera_model") or "pinhole").lower()
    K = tuple(float(v) for v in intr) if intr is not None and len(intr) == 4 and model == "pinhole" else None
    T = _transform(path, doc.get("T_BS"))
    rate = doc.get("rate_hz")
    return Sensor(K, _distortion(path, doc), np.eye(4) if T is None else T, T is not None,
                  float(rate) if isinstance(rate, (int, float)) else None)


def _cam_dir(root: Path, camera: int | None) -> Path:
    cam = f"cam{camera or 0}"
    for cand in (root / "mav0" / cam, root / cam, root):
        if (cand / "data.csv").is_file() and (cand / "data").is_dir():
            return cand
    raise SequenceError(f"{root}: no mav0/{cam}/data.csv with a data/ folder; check the path or pass `camera`")


def _image_list(cam_dir: Path) -> tuple[np.ndarray, list[str]]:
    """(N,) float64 seconds and image paths of ``data.csv`` (``timestamp_ns,filename``), in time order."""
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
    return ns_to_seconds(np.asarray(stamps_ns, dtype=np.int64)[order]), [str(cam_dir / "data" / names[i]) for i in order]


def read_euroc(root: Path, request: Request) -> Source:
    """A EuRoC MAV sequence (the folder holding ``mav0``, or ``mav0`` or ``camN`` itself)."""
    cam_dir = _cam_dir(root, request.camera)
    timestamps, images = _image_list(cam_dir)
    yaml_path = cam_dir / "sensor.yaml"
    sensor = read_sensor(yaml_path) if yaml_path.is_file() else None
    if sensor is not None and sensor.K is None:
        raise CalibrationError(f"{yaml_path}: no pinhole 'intrinsics: [fu, fv, cu, cv]'; {CALIBRATION_HINT}")
    gt = None
    gt_csv = cam_dir.parent / "state_groundtruth_estimate0" / "data.csv"
    if request.own_gt and gt_csv.is_file():
        gt = read_ground_truth(gt_csv, "euroc", request)
    has_T = sensor is not None and sensor.has_T_BS
    return Source("euroc", root, images, timestamps, "data.csv", K=sensor.K if sensor else None,
                  distortion=sensor.distortion if sensor else None, gt=gt,
                  calib_from=f"{cam_dir.name}/sensor.yaml" if sensor else "",
                  T_BS=sensor.T_BS if sensor else np.eye(4), T_BS_from=str(yaml_path) if has_T else "",
                  calib_missing=f"no {yaml_path}")
