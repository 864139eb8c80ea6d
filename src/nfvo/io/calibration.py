"""The camera of a sequence as delivered: the layout's intrinsics, undistorted; the user's overrides; resizing.

All intrinsics are pinhole (fx, fy, cx, cy) in pixels, the principal point measured from the centre of the
top-left pixel; undistorted frames keep the image size on disk.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nfvo.errors import CalibrationError
from nfvo.geometry.camera import Camera
from nfvo.io.layouts.base import CALIBRATION_HINT, Source


def undistortion(K: tuple, distortion: tuple[str, np.ndarray], width: int, height: int):
    """Remap tables and the pinhole camera of the undistorted image (same size).

    Args:
        K: (fx, fy, cx, cy) pixels of the distorted image.
        distortion: ("radtan", k1 k2 p1 p2 [k3]) or ("equidistant", k1 k2 k3 k4).
        width, height: image size in pixels.
    Returns:
        ((map1, map2) for ``cv2.remap``, ``Camera`` of the undistorted image). Radial-tangential: the new
        camera is K itself. Equidistant (fisheye): OpenCV's new camera with balance 0.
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


def _layout_camera(src: Source, width: int, height: int):
    """(camera or None, remap tables or None, where it came from) of the layout's own calibration."""
    if src.K is None:
        return None, None, ""
    if src.distortion is not None:
        maps, cam = undistortion(src.K, src.distortion, width, height)
        return cam, maps, src.calib_from + ", undistorted"
    if src.K_size is not None and src.K_size != (width, height):
        # A downsized copy of the dataset keeps its field of view: scale the default intrinsics with it.
        cam = Camera(*map(float, src.K), *src.K_size).resized(width, height)
        return cam, None, src.calib_from + f", scaled from {src.K_size[0]}x{src.K_size[1]}"
    return Camera(*map(float, src.K), width, height), None, src.calib_from


def _overridden(base: Camera | None, root: Path, width: int, height: int, fx, fy, cx, cy) -> Camera:
    """``base`` with the given intrinsics replaced; fy defaults to fx, cx/cy to the base's or the image centre."""
    if fx is None and base is None:
        raise CalibrationError(f"{root}: `fy`/`cx`/`cy` given without `fx`; pass `fx` too")
    return Camera(
        float(fx if fx is not None else base.fx),
        float(fy if fy is not None else (fx if fx is not None else base.fy)),
        float(cx if cx is not None else (base.cx if base else (width - 1) / 2.0)),
        float(cy if cy is not None else (base.cy if base else (height - 1) / 2.0)),
        width,
        height,
    )


def resolve_camera(src: Source, width: int, height: int, *, fx: float | None = None, fy: float | None = None,
                   cx: float | None = None, cy: float | None = None, fov: float | None = None,
                   resize: int | None = None, max_width: int | None = None):
    """The camera of the frames as delivered, the undistortion remap tables, and where the camera came from.

    Args:
        src: what the layout reader found (its K belongs to the images on disk, distorted or not).
        width, height: size of the images on disk, pixels.
        fx, fy, cx, cy: pixels of the undistorted, full-size image, replacing the layout's.
        fov: horizontal field of view in degrees (square pixels, centred principal point), instead of fx.
        resize: output width in pixels (aspect kept); ``max_width``: shrink only if wider.
    Returns:
        (``Camera`` after undistortion, overrides and resizing, (map1, map2) or None, description).
    Raises:
        CalibrationError: when neither the layout nor the caller gives intrinsics.
    """
    cam, maps, calib_from = _layout_camera(src, width, height)
    if fov is not None:
        cam, calib_from = Camera.from_fov(fov, width, height), f"given fov {fov:g} deg"
    elif fx is not None or fy is not None or cx is not None or cy is not None:
        cam = _overridden(cam, src.root, width, height, fx, fy, cx, cy)
        calib_from = "given intrinsics" + (f" over {calib_from}" if calib_from else "")
    if cam is None:
        raise CalibrationError(f"{src.root}: {src.calib_missing or 'no calibration'}; {CALIBRATION_HINT}")
    new_width = resize if resize is not None else (max_width if max_width is not None and width > max_width
                                                   else None)
    if new_width is not None and new_width != width:
        cam = cam.resized(int(new_width), max(1, int(round(height * new_width / width))))
    return cam, maps, calib_from
