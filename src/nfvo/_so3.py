"""Quaternion <-> rotation matrix and rotation angles in plain numpy, for the fast start-up path.

``nfvo eval`` must start in well under evo's start-up time; importing ``scipy.spatial.transform`` (which
``nfvo.geometry`` does at import) costs about 0.2 s on its own, so the trajectory reader and the metrics
use these few functions instead. They follow scipy's conventions: Hamilton quaternions, scalar last.
"""

from __future__ import annotations

import numpy as np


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
