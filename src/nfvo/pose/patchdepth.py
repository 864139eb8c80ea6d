"""Pose from normal flow with one positive inverse depth per image patch (a refinement of the cheirality pose).

Each pixel's normal flow obeys ``n_i = rho_i (a_i . V) + b_i . Omega`` (a_i = g_i.A(x_i), b_i = g_i.B(x_i), the
rows of :func:`nfvo.pose.cheirality.gA_gB`; rho_i = |t| / Z_i > 0). The cheirality layer uses only the sign of
rho_i, and its objective is flat inside the set of motions that satisfy every sign: on TartanAir P000 that set is
a few degrees wide, so the layer stops anywhere in it. Here neighbouring pixels share their depth: every pixel of
a patch gets the same rho_P >= 0, the least-squares one for the current motion (variable projection, closed
form), and the motion minimises the robust sum of the remaining residuals, each in units of that pixel's expected
normal-flow error. Pixels of one patch with different gradient directions pin the full flow there (the aperture
problem is solved by the patch, not by correspondences), depth positivity stays a constraint (rho_P >= 0), and a
pixel's expected error weighs it. Depth edges inside a patch and wrong flow are left to the Cauchy loss.

Not differentiable (scipy's trust-region least squares, with the exact variable-projection Jacobian): it refines the pose
of the differentiable layer inside the pipeline; its basin is ~15 deg of translation direction around the truth
on P000 (a 30 deg start fails), so it needs the layer's (or PoseNet's) pose as a start.

Measured: benchmarks/pose_from_flow.py (solver ``patch``) and benchmarks/vo_accuracy.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATCH_FRACTION = 1 / 40  # patch side as a fraction of the image width: 16 px at 640, 8 px at 320


@dataclass
class PatchDepthResult:
    """Solution of :func:`patch_depth_pose`.

    Attributes:
        V: (3,) unit translation direction, camera frame t (x right, y down, z forward).
        Omega: (3,) rotation vector, radians per frame, camera frame t.
        cost: robust cost at the solution (sum over pixels of log(1 + r^2), r in expected errors).
        start_cost: the same cost at the start (V0, Omega0).
        patches: patches with at least one pixel.
        evaluations: residual evaluations used.
        converged: the solver stopped on a tolerance, not on its evaluation limit.
    """

    V: np.ndarray
    Omega: np.ndarray
    cost: float
    start_cost: float
    patches: int
    evaluations: int
    converged: bool


def grid_patches(uv: np.ndarray, size: float) -> np.ndarray:
    """Patch label (N,) int of pixels uv (N, 2) (column, row; pixels) on a grid of ``size`` x ``size`` px cells,
    labels 0..P-1 in raster order of the occupied cells."""
    if size <= 0:
        raise ValueError(f"patch size must be > 0 px, got {size}")
    cell = np.floor(np.asarray(uv, np.float64) / size).astype(np.int64)
    key = cell[:, 1] * (int(cell[:, 0].max(initial=0)) + 1) + cell[:, 0]
    return np.unique(key, return_inverse=True)[1].reshape(-1)


def _tangent(V: np.ndarray) -> np.ndarray:
    """Orthonormal tangent basis (3, 2) of the unit sphere at unit V."""
    helper = np.zeros(3)
    helper[np.argmin(np.abs(V))] = 1.0
    e1 = np.cross(V, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(V, e1)], 1)


def patch_depth_pose(
    n: np.ndarray,
    g: np.ndarray,
    xy: np.ndarray,
    patch: np.ndarray,
    V0: np.ndarray,
    Omega0: np.ndarray,
    *,
    sigma: np.ndarray | None = None,
    scale: float = 1.0,
    max_evaluations: int = 200,
) -> PatchDepthResult:
    """Refine (V, Omega) of one frame pair from normal flow, sharing a positive inverse depth per patch.

    Args:
        n: (N,) signed normal-flow magnitude, calibrated units per frame (:func:`nfvo.pose.sampling.to_calibrated`).
        g: (N, 2) unit gradient directions, calibrated coordinates, frame t.
        xy: (N, 2) calibrated coordinates of the pixels in frame t.
        patch: (N,) int labels >= 0 of the patch of each pixel (e.g. :func:`grid_patches`).
        V0: (3,) start translation direction (any norm > 0), camera frame t; its sign is kept unless the
            opposite one has the lower cost.
        Omega0: (3,) start rotation vector, radians per frame, camera frame t.
        sigma: (N,) > 0 expected |error| of n, calibrated units (None: all equal); residuals are divided by it,
            so a pixel with twice the expected error has a quarter of the weight. Zero or non-finite entries
            drop the pixel.
        scale: Cauchy scale in units of sigma (residuals beyond a few ``scale`` count little).
        max_evaluations: residual evaluations allowed per solve.
    Returns:
        :class:`PatchDepthResult`; with fewer than 6 usable pixels or a zero V0 it is the start, unchanged.
    """
    from scipy.optimize import least_squares

    n = np.asarray(n, np.float64).reshape(-1)
    g = np.asarray(g, np.float64).reshape(-1, 2)
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    patch = np.asarray(patch).reshape(-1)
    if not (len(n) == len(g) == len(xy) == len(patch)) or (sigma is not None and len(sigma) != len(n)):
        raise ValueError(f"n, g, xy, patch{', sigma' if sigma is not None else ''} must have one entry per pixel; "
                         f"got {len(n)}, {len(g)}, {len(xy)}, {len(patch)}")
    V0 = np.asarray(V0, np.float64).reshape(3)
    Omega0 = np.asarray(Omega0, np.float64).reshape(3)
    if sigma is None:
        inv = np.ones(len(n))
    else:
        sigma = np.asarray(sigma, np.float64).reshape(-1)
        inv = np.divide(1.0, sigma, out=np.zeros(len(n)), where=np.isfinite(sigma) & (sigma > 0))
    use = np.isfinite(n) & np.isfinite(g).all(1) & np.isfinite(xy).all(1) & np.isfinite(inv) & (inv > 0)
    norm0 = float(np.linalg.norm(V0))
    if use.sum() < 6 or not norm0 > 0 or not np.isfinite(Omega0).all():
        return PatchDepthResult(V0 / norm0 if norm0 > 0 else V0, Omega0.copy(), float("nan"), float("nan"),
                                0, 0, False)
    n, g, xy, inv = n[use], g[use], xy[use], inv[use]
    label = np.unique(patch[use], return_inverse=True)[1].reshape(-1)
    count = int(label.max()) + 1
    gx, gy = g[:, 0], g[:, 1]
    x, y = xy[:, 0], xy[:, 1]
    A = np.stack([-gx, -gy, gx * x + gy * y], 1)
    B = np.stack([gx * x * y + gy * (y * y + 1), -gx * (x * x + 1) - gy * x * y, gx * y - gy * x], 1)
    w = inv * inv

    tiny = np.finfo(np.float64).tiny

    def depths(V, Om):
        """a = g.A V, c = n - g.B Omega per pixel; rho (P,) >= 0 per patch; den (P,) = sum w a^2."""
        a = A @ V
        c = n - B @ Om
        den = np.bincount(label, w * a * a, count)
        rho = np.maximum(np.bincount(label, w * a * c, count) / np.maximum(den, tiny), 0.0)  # depth positivity
        return a, c, rho, den

    def residuals(V, Om):
        a, c, rho, _ = depths(V, Om)
        return inv * (c - rho[label] * a)

    def jacobian(V, Om, dV_dp):
        """d residuals / d (p, Omega) (N, 5), rho's own dependence included (variable projection, exact)."""
        a, c, rho, den = depths(V, Om)
        live = (rho > 0)[label]  # a clipped depth does not move
        per = lambda v: np.stack([np.bincount(label, w * v[:, k], count) for k in range(3)], 1)  # noqa: E731
        d = np.maximum(den, tiny)[:, None]
        drho_dV = (per(c[:, None] * A) - 2 * rho[:, None] * per(a[:, None] * A)) / d  # (P, 3)
        drho_dO = -per(a[:, None] * B) / d
        ra = np.where(live, a, 0.0)[:, None]
        jV = -(rho[label, None] * A + ra * drho_dV[label])
        jO = -(B + ra * drho_dO[label])
        return inv[:, None] * np.concatenate([jV @ dV_dp, jO], 1)

    def cost(V, Om):
        r = residuals(V, Om) / scale
        return float(np.sum(np.log1p(r * r)))

    def solve(Vs):
        E = _tangent(Vs)

        def unpack(p):
            v = Vs + E @ p[:2]
            return v / np.linalg.norm(v), p[2:]

        def jac(p):
            v = Vs + E @ p[:2]
            norm = np.linalg.norm(v)
            V = v / norm
            return jacobian(V, p[2:], (E - np.outer(V, V @ E)) / norm)

        res = least_squares(lambda p: residuals(*unpack(p)), np.r_[0.0, 0.0, Omega0], jac=jac, loss="cauchy",
                            f_scale=scale, x_scale=np.r_[0.05, 0.05, 0.005, 0.005, 0.005], max_nfev=max_evaluations)
        V, Om = unpack(res.x)
        return V, Om, cost(V, Om), res.nfev, res.status > 0

    def sign(V, Om):
        """+1 when the depths, weighted by how well each pixel sees V, are positive on the whole; else -1."""
        return 1.0 if np.sum(w * (A @ V) * (n - B @ Om)) >= 0 else -1.0

    Vs = V0 / norm0
    start_cost = cost(Vs, Omega0)
    # From the wrong sign every patch depth clips to 0 and V gets no gradient: orient the start by the majority
    # of signed depths (a cost comparison is not safe here: at a start 0.5 deg/frame off in rotation the
    # rotational residual can make the wrong sign cheaper).
    V, Om, c, evals, ok = solve(sign(Vs, Omega0) * Vs)
    if sign(V, Om) < 0:
        V2, Om2, c2, e2, ok2 = solve(-V)
        evals += e2
        if c2 < c:
            V, Om, c, ok = V2, Om2, c2, ok2
    return PatchDepthResult(V, Om, c, start_cost, count, int(evals), bool(ok))
