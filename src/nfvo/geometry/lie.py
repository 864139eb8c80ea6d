"""SE(3)/SO(3) on numpy arrays of 4x4 homogeneous poses.

Poses are camera-to-world ``T_wc`` (N, 4, 4) in metres unless a docstring says otherwise. Quaternions are
Hamilton, scalar-last ``(qx, qy, qz, qw)`` as in TUM files, scipy's convention. Quaternion <-> matrix and the
rotation angle are plain numpy (tested against scipy): importing ``scipy.spatial.transform`` costs ~0.2 s, which
``nfvo eval`` must not pay at start-up; the exponential and logarithm import scipy when called.
"""

from __future__ import annotations

import numpy as np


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
    T[:, :3, :3] = quat_to_matrix(q_xyzw)
    T[:, :3, 3] = t
    return T


def matrix_to_tq(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translations (N, 3) and scalar-last unit quaternions (N, 4, qw >= 0) of poses (N, 4, 4)."""
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    return T[:, :3, 3].copy(), matrix_to_quat(T[:, :3, :3])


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


def se3_adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a pose T (4, 4) on twists ordered (v, w): Ad(T) (v, w) = (R v + t x R w, R w), so that
    T exp(xi) = exp(Ad(T) xi) T."""
    R, t = T[:3, :3], T[:3, 3]
    t_x = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    A = np.zeros((6, 6))
    A[:3, :3], A[:3, 3:], A[3:, 3:] = R, t_x @ R, R
    return A


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3), radians."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(w, dtype=np.float64).reshape(-1, 3)).as_matrix()


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3), radians, of rotation matrices (N, 3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)).as_rotvec()


def so3_between(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3), radians, of A_n^T B_n for rotation matrices A, B (N, 3, 3): the turn that takes
    A to B in A's own frame (B = A exp([w]x))."""
    return so3_log(np.einsum("nji,njl->nil", np.asarray(A, np.float64).reshape(-1, 3, 3),
                             np.asarray(B, np.float64).reshape(-1, 3, 3)))


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of quaternions (N, 4) ``qx qy qz qw`` (normalised here, as scipy does)."""
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = x * x - y * y - z * z + w * w
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = -x * x + y * y - z * z + w * w
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = -x * x - y * y + z * z + w * w
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4) ``qx qy qz qw`` with qw >= 0 of rotation matrices (N, 3, 3).

    The branch on the largest of (R00, R11, R22, trace) keeps every case well conditioned (Markley's method).
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    choice = np.argmax(np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2], tr], axis=1), axis=1)
    q = np.empty((len(R), 4))
    cases = [
        (1 - tr + 2 * R[:, 0, 0], R[:, 1, 0] + R[:, 0, 1], R[:, 2, 0] + R[:, 0, 2], R[:, 2, 1] - R[:, 1, 2]),
        (R[:, 1, 0] + R[:, 0, 1], 1 - tr + 2 * R[:, 1, 1], R[:, 2, 1] + R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0]),
        (R[:, 2, 0] + R[:, 0, 2], R[:, 2, 1] + R[:, 1, 2], 1 - tr + 2 * R[:, 2, 2], R[:, 1, 0] - R[:, 0, 1]),
        (R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1], 1 + tr),
    ]
    for k, comps in enumerate(cases):
        sel = choice == k
        q[sel] = np.stack(comps, axis=1)[sel]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angles in radians, [0, pi], of rotation matrices (..., 3, 3).

    atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2): accurate for small angles, where acos of the trace loses
    half the digits; equal to the norm of scipy's ``as_rotvec`` (what evo reports) to ~1e-15.
    """
    R = np.asarray(R, dtype=np.float64)
    s = 0.5 * np.sqrt(
        (R[..., 2, 1] - R[..., 1, 2]) ** 2
        + (R[..., 0, 2] - R[..., 2, 0]) ** 2
        + (R[..., 1, 0] - R[..., 0, 1]) ** 2
    )
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return np.arctan2(s, c)
