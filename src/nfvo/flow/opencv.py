"""Optical-flow methods a user could pick instead of NFlowNet (OpenCV DIS, Farneback), as dense flow.

Normal flow of any of them is its projection onto the gradient of frame 1
(:func:`nfvo.geometry.warp.normal_flow_from_flow` on :func:`nfvo.geometry.warp.image_gradient`).
"""

from __future__ import annotations

import numpy as np

DIS_PRESETS = ("ultrafast", "fast", "medium")


def to_uint8(gray255: np.ndarray) -> np.ndarray:
    """(H, W) uint8 of a grey image 0-255 (rounded, clipped)."""
    return np.clip(np.rint(np.asarray(gray255, dtype=np.float32)), 0, 255).astype(np.uint8)


def dis_flow(gray1: np.ndarray, gray2: np.ndarray, preset: str = "medium") -> np.ndarray:
    """OpenCV DIS optical flow of frame 1 to frame 2.

    Args:
        gray1, gray2: (H, W) grey levels 0-255.
        preset: "ultrafast", "fast" or "medium".
    Returns:
        (H, W, 2) float32 flow in pixels (u, v).
    """
    import cv2

    code = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }[preset]
    dis = cv2.DISOpticalFlow_create(code)
    return dis.calc(to_uint8(gray1), to_uint8(gray2), None).astype(np.float32)


def farneback_flow(gray1: np.ndarray, gray2: np.ndarray) -> np.ndarray:
    """OpenCV Farneback optical flow (pyr 0.5, 5 levels, window 15, 3 iterations, poly 5/1.2); (H, W, 2) px."""
    import cv2

    return cv2.calcOpticalFlowFarneback(
        to_uint8(gray1), to_uint8(gray2), None, 0.5, 5, 15, 3, 5, 1.2, 0
    ).astype(np.float32)


def optical_flow(gray1: np.ndarray, gray2: np.ndarray, method: str) -> np.ndarray:
    """Dense flow (H, W, 2) pixels by ``method``: "dis-ultrafast", "dis-fast", "dis-medium" or "farneback"."""
    if method == "farneback":
        return farneback_flow(gray1, gray2)
    if method.startswith("dis-") and method[4:] in DIS_PRESETS:
        return dis_flow(gray1, gray2, method[4:])
    raise ValueError(f"unknown optical-flow method {method!r}")


PEERS = ("dis-fast", "dis-medium", "farneback")
