"""SE(3)/SO(3) on numpy arrays of 4x4 homogeneous poses.

Poses are camera-to-world ``T_wc`` (N, 4, 4) in metres unless a docstring says otherwise. Quaternions are
Hamilton, scalar-last ``(qx, qy, qz, qw)`` as in TUM files; scipy does the conversions.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def tq_to_matrix(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Poses from translations and quaternions.

    Args:
        t: (N, 3) translations, metres.
        q_xyzw: (N, 4) unit quaternions, scalar last.
    Returns:
        (N, 4, 4) float64 homogeneous poses.

    Examples:
        >>> tq_to_matrix(np.zeros((1, 3)), np.array([[0, 0, 0, 1.0]]))[0, :3, :3]
        array([[1., 0., 0.],
               [0., 1., 0.],
               [0., 0., 1.]])
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4)).as_matrix()
    T[:, :3, 3] = t
    return T


def matrix_to_tq(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translations (N, 3) and scalar-last unit quaternions (N, 4, qw >= 0) of poses (N, 4, 4)."""
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1.0
    return T[:, :3, 3].copy(), q


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid poses (..., 4, 4) without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def compose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Matrix product A @ B of poses, broadcast over leading axes."""
    return np.matmul(A, B)


def relative_poses(T_wc: np.ndarray, delta: int = 1) -> np.ndarray:
    """Relative motions ``T_i^{-1} T_{i+delta}`` (N-delta, 4, 4): pose of camera i+delta in camera i's frame."""
    return np.matmul(inverse(T_wc[:-delta]), T_wc[delta:])


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of rotation matrices (..., 3, 3), clipped acos((tr R - 1)/2) like evo."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3), radians."""
    return Rotation.from_rotvec(np.asarray(w, dtype=np.float64).reshape(-1, 3)).as_matrix()


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3), radians, of rotation matrices (N, 3, 3)."""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)).as_rotvec()
