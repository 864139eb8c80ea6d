"""The instantaneous motion field of the paper and its discrete counterpart.

A camera moving with translation V (metres/frame) and rotation Omega (rad/frame), both in the camera frame
at time t, sees a static point move as dX/dt = -V - Omega x X. In calibrated coordinates the image motion is
u = (1/Z) A(x) V + B(x) Omega with

    A = [[-1, 0, x], [0, -1, y]],    B = [[x y, -(x^2 + 1), y], [y^2 + 1, -x y, -x]].

The discrete relative pose of a pair is ``T_rel = T_wc(t)^{-1} T_wc(t+1)`` (camera t+1 in camera t's frame);
to first order V = t(T_rel) and Omega = log R(T_rel). Functions here accept numpy arrays or torch tensors.
"""

from __future__ import annotations

import numpy as np

from nfvo.geometry.lie import so3_exp, so3_log


def _stack(arrays, axis):
    if type(arrays[0]).__module__.startswith("torch"):
        import torch

        return torch.stack(arrays, dim=axis)
    return np.stack(arrays, axis=axis)


def A_matrix(xy):
    """A(x) (..., 2, 3) for calibrated coordinates xy (..., 2)."""
    x, y = xy[..., 0], xy[..., 1]
    one, zero = x * 0 + 1, x * 0
    return _stack([_stack([-one, zero, x], -1), _stack([zero, -one, y], -1)], -2)


def B_matrix(xy):
    """B(x) (..., 2, 3) for calibrated coordinates xy (..., 2)."""
    x, y = xy[..., 0], xy[..., 1]
    return _stack([_stack([x * y, -(x * x + 1), y], -1), _stack([y * y + 1, -x * y, -x], -1)], -2)


def gradient_rows(g, xy, axis: int = -1):
    """The motion-field rows seen along the gradient: a = g.A(x) and b = g.B(x), so that the signed normal flow
    is n = (1/Z) a.V + b.Omega.

    Args:
        g: (..., 2) unit gradient directions (calibrated coordinates).
        xy: (..., 2) calibrated coordinates of the same pixels.
        axis: where the 3 components go in the result: -1 gives (..., 3); 1 gives the planar (B, 3, N) layout
            the batched cheirality solver uses for (B, N, 2) inputs.
    Returns:
        (a, b), numpy arrays or torch tensors like the inputs.
    """
    gx, gy = g[..., 0], g[..., 1]
    x, y = xy[..., 0], xy[..., 1]
    a = _stack([-gx, -gy, gx * x + gy * y], axis)
    b = _stack([gx * x * y + gy * (y * y + 1), -gx * (x * x + 1) - gy * x * y, gx * y - gy * x], axis)
    return a, b


def tangent_basis(V):
    """Orthonormal tangent basis E (..., 3, 2) of the unit sphere at unit vectors V (..., 3); numpy or torch.

    The helper axis is the one along V's smallest component, so the basis is continuous away from ties.
    """
    if type(V).__module__.startswith("torch"):
        import torch

        helper = torch.zeros_like(V)
        helper.scatter_(-1, V.abs().argmin(-1, keepdim=True), 1.0)
        e1 = torch.nn.functional.normalize(torch.linalg.cross(V, helper, dim=-1), dim=-1)
        return torch.stack([e1, torch.linalg.cross(V, e1, dim=-1)], -1)
    V = np.asarray(V, np.float64)
    helper = np.zeros_like(V)
    np.put_along_axis(helper, np.abs(V).argmin(-1)[..., None], 1.0, -1)
    e1 = np.cross(V, helper)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return np.stack([e1, np.cross(V, e1)], -1)


def motion_field(xy, inv_depth, V, Omega):
    """Instantaneous image motion (..., 2), calibrated units per frame.

    Args:
        xy: (..., 2) calibrated coordinates.
        inv_depth: (...) 1/Z, 1/metres.
        V: (3,) translation, metres/frame, camera frame at t.
        Omega: (3,) rotation, rad/frame, camera frame at t.
    """
    A, B = A_matrix(xy), B_matrix(xy)
    return inv_depth[..., None] * (A @ V) + B @ Omega


def normal_flow_magnitude(g, xy, inv_depth, V, Omega):
    """Signed normal-flow magnitude n = (1/Z)(g.A)V + (g.B)Omega (...), calibrated units.

    Args:
        g: (..., 2) unit gradient directions.
        xy, inv_depth, V, Omega: as in :func:`motion_field`.
    """
    u = motion_field(xy, inv_depth, V, Omega)
    return (g * u).sum(-1)


def rotational_normal_flow(g: np.ndarray, xy: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Signed normal flow (N,) of a pure rotation, exact at any angle: n = g . (proj(R^T (x, y, 1)) - x).

    Args:
        g: (N, 2) unit gradient directions, calibrated.
        xy: (N, 2) calibrated coordinates in the first frame.
        R: (3, 3) the second camera's orientation in the first's frame (``exp(Omega)``).
    The first-order model's g.B(x) Omega is this to first order; at 5 deg/frame their difference is tens of
    percent of the translational flow a slowly moving camera sees.
    """
    q = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ np.asarray(R, np.float64)  # R^T (x, 1), row by row
    return (g * (q[:, :2] / q[:, 2:] - xy)).sum(1)


def velocity_from_discrete(T_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, Omega) of discrete relative poses T_rel (N, 4, 4): V = t (metres), Omega = log R (radians)."""
    T_rel = np.asarray(T_rel, dtype=np.float64).reshape(-1, 4, 4)
    return T_rel[:, :3, 3].copy(), so3_log(T_rel[:, :3, :3])


def discrete_from_velocity(V: np.ndarray, Omega: np.ndarray) -> np.ndarray:
    """Relative poses (N, 4, 4) with R = exp(Omega) and t = V; inverse of :func:`velocity_from_discrete`."""
    V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
    T = np.tile(np.eye(4), (len(V), 1, 1))
    T[:, :3, :3] = so3_exp(Omega)
    T[:, :3, 3] = V
    return T
