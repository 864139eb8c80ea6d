"""TartanAir's NED frames (x forward, y right, z down) <-> nfvo's camera convention (x right, y down, z forward).

Both the world and the body axes are permuted, ``T_cam = M T_ned M^T`` with M mapping NED axes onto camera
axes, so a camera-to-world pose stays camera-to-world and the world frame becomes "camera-like" (its z is
the first camera's forward direction when that camera looks along NED x).
"""

from __future__ import annotations

import numpy as np

# camera_x = ned_y (right), camera_y = ned_z (down), camera_z = ned_x (forward)
NED_TO_CAM = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def _conjugate(T: np.ndarray, M: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    out = T.copy()
    out[..., :3, :3] = M @ T[..., :3, :3] @ M.T
    out[..., :3, 3] = np.einsum("ij,...j->...i", M, T[..., :3, 3])
    return out


def ned_to_camera(T_ned: np.ndarray) -> np.ndarray:
    """Camera-to-world poses (..., 4, 4) in NED body/world axes -> camera convention (x right, y down, z fwd)."""
    return _conjugate(T_ned, NED_TO_CAM)


def camera_to_ned(T_cam: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ned_to_camera`."""
    return _conjugate(T_cam, NED_TO_CAM.T)
