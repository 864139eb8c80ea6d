"""Pose from normal flow with one positive inverse depth per image patch (a refinement of the cheirality pose).

Each pixel's normal flow obeys ``n_i = rho_i (a_i . V) + b_i . Omega`` (a_i = g_i.A(x_i), b_i = g_i.B(x_i), the
rows of :func:`nfvo.geometry.motion.gradient_rows`; rho_i = |t| / Z_i > 0). The cheirality layer uses only the sign of
rho_i, and its objective is flat inside the set of motions that satisfy every sign: on TartanAir P000 that set is
a few degrees wide, so the layer stops anywhere in it. Here neighbouring pixels share their depth: every pixel of
a patch gets the same rho_P >= 0, the least-squares one for the current motion (variable projection, closed
form), and the motion minimises the robust sum of the remaining residuals, each in units of that pixel's expected
normal-flow error. Pixels of one patch with different gradient directions pin the full flow there (the aperture
problem is solved by the patch, not by correspondences), depth positivity stays a constraint (rho_P >= 0), and a
pixel's expected error weighs it. Depth edges inside a patch and wrong flow are left to the Cauchy loss.

The solve is scipy's trust-region least squares with the exact variable-projection Jacobian
(:func:`patch_depth_pose`, NumPy); :func:`patch_depth_layer` wraps it as a torch layer whose backward is the
implicit gradient of the solution (as for the cheirality layer). Its basin is ~15 deg of translation direction
around the truth on P000 (a 30 deg start fails), so it needs the layer's (or PoseNet's) pose as a start: in the
pipeline it refines the cheirality layer's pose.

Measured: benchmarks/pose_from_flow.py (solver ``patch``) and benchmarks/vo_accuracy.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.geometry.motion import gradient_rows, tangent_basis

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


def _is_numpy(x) -> bool:
    return isinstance(x, np.ndarray)


class PatchProblem:
    """The objective of one pair: residuals r_i = (c_i - rho_P a_i) / sigma_i and their exact Jacobian.

    a_i = g_i.A(x_i) V, c_i = n_i - g_i.B(x_i) Omega, and rho_P = max(0, sum_P w a c / sum_P w a^2) with
    w = 1 / sigma^2 the least-squares inverse depth of pixel i's patch P (variable projection). Inputs as in
    :func:`patch_depth_pose`, already filtered to usable pixels; ``inv`` = 1 / sigma. NumPy arrays (the solver)
    or torch tensors (the implicit backward of :func:`patch_depth_layer`; ``label`` then a LongTensor) — one
    formula for both, so the gradient is that of the objective the solver minimised.
    """

    def __init__(self, n, g, xy, label, inv):
        self.A, self.B = gradient_rows(g, xy)
        self.n, self.inv, self.w = n, inv, inv * inv
        self.label = label
        self.count = int(label.max()) + 1

    def _sum(self, v):
        """Weighted per-patch sums (P,) of per-pixel values (N,)."""
        if _is_numpy(v):
            return np.bincount(self.label, self.w * v, self.count)
        return v.new_zeros(self.count).index_add_(0, self.label, self.w * v)

    def depths(self, V, Om):
        """a (N,), c (N,), rho (P,) >= 0 and den = sum_P w a^2 (P,) at motion (V, Omega)."""
        a = self.A @ V
        c = self.n - self.B @ Om
        den = self._sum(a * a)
        tiny = np.finfo(np.float64).tiny
        ratio = self._sum(a * c) / (np.maximum(den, tiny) if _is_numpy(den) else den.clamp(min=tiny))
        rho = np.maximum(ratio, 0.0) if _is_numpy(ratio) else ratio.clamp(min=0.0)  # depth positivity
        return a, c, rho, den

    def residuals(self, V, Om):
        """(N,) residuals in units of sigma at V (3,) (the norm is used as given) and Omega (3,)."""
        a, c, rho, _ = self.depths(V, Om)
        return self.inv * (c - rho[self.label] * a)

    def jacobian(self, V, Om) -> np.ndarray:
        """(N, 6) d residuals / d (V, Omega) in ambient coordinates (NumPy), rho's own dependence included (exact
        where no patch depth sits at the clip rho = 0)."""
        a, c, rho, den = self.depths(V, Om)
        d = np.maximum(den, np.finfo(np.float64).tiny)[:, None]
        per = lambda v: np.stack([self._sum(v[:, k]) for k in range(3)], 1)  # noqa: E731
        drho_dV = (per(c[:, None] * self.A) - 2 * rho[:, None] * per(a[:, None] * self.A)) / d
        drho_dO = -per(a[:, None] * self.B) / d
        ra = np.where((rho > 0)[self.label], a, 0.0)[:, None]  # a clipped depth does not move
        jV = -(rho[self.label, None] * self.A + ra * drho_dV[self.label])
        jO = -(self.B + ra * drho_dO[self.label])
        return self.inv[:, None] * np.concatenate([jV, jO], 1)

    def cost(self, V, Om, scale: float):
        """Robust cost sum log(1 + (r / scale)^2) (a float, or a 0-d tensor for tensors)."""
        r = self.residuals(V, Om) / scale
        if _is_numpy(r):
            return float(np.sum(np.log1p(r * r)))
        return (r * r).log1p().sum()

    def information(self, V, Om, scale: float) -> np.ndarray:
        """(5, 5) Gauss-Newton information of the robust cost at unit V (3,) and Omega (3,) (NumPy), in the
        coordinates (p, Omega): p (2,) along the sphere's tangent basis at V (:func:`tangent_basis`), Omega
        rad/frame; Cauchy IRLS weights, residuals in expected errors (near the minimum the cost rises by about
        e^T information e, as if each pixel's error were independent: an upper bound of what the pixels tell)."""
        r = self.residuals(V, Om) / scale
        J = self.jacobian(V, Om) / scale
        J = np.concatenate([J[:, :3] @ tangent_basis(V), J[:, 3:]], 1)  # a unit V's tangent moves it by E p
        return (J * (1.0 / (1.0 + r * r))[:, None]).T @ J

    def sign(self, V, Om) -> float:
        """+1 when the depths, weighted by how well each pixel sees V, are positive on the whole; else -1."""
        return 1.0 if np.sum(self.w * (self.A @ V) * (self.n - self.B @ Om)) >= 0 else -1.0


def _usable(n, g, xy, patch, sigma):
    """(use (N,) bool, patch labels 0..P-1 of the used pixels, inv = 1 / sigma (N,), 0 where dropped)."""
    if sigma is None:
        inv = np.ones(len(n))
    else:
        sigma = np.asarray(sigma, np.float64).reshape(-1)
        inv = np.divide(1.0, sigma, out=np.zeros(len(n)), where=np.isfinite(sigma) & (sigma > 0))
    use = np.isfinite(n) & np.isfinite(g).all(1) & np.isfinite(xy).all(1) & (inv > 0)
    return use, np.unique(patch[use], return_inverse=True)[1].reshape(-1), inv


def patch_information(n, g, xy, patch, V, Omega, *, sigma=None, scale: float = 1.0) -> np.ndarray | None:
    """The (5, 5) information of :func:`patch_depth_pose`'s cost at unit V (3,) and Omega (3,) rad/frame (camera
    frame t), on the same pixels it uses (inputs as there), in the coordinates (tangent of V, Omega) of
    :meth:`PatchProblem.information`; None with fewer than 6 usable pixels."""
    n = np.asarray(n, np.float64).reshape(-1)
    g = np.asarray(g, np.float64).reshape(-1, 2)
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    use, label, inv = _usable(n, g, xy, np.asarray(patch).reshape(-1), sigma)
    if use.sum() < 6:
        return None
    prob = PatchProblem(n[use], g[use], xy[use], label, inv[use])
    return prob.information(np.asarray(V, np.float64), np.asarray(Omega, np.float64), scale)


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
    tol: float = 1e-8,
) -> PatchDepthResult:
    """Refine (V, Omega) of one frame pair from normal flow, sharing a positive inverse depth per patch.

    Args:
        n: (N,) signed normal-flow magnitude, calibrated units per frame (:func:`nfvo.pose.sampling.to_calibrated`).
        g: (N, 2) unit gradient directions, calibrated coordinates, frame t.
        xy: (N, 2) calibrated coordinates of the pixels in frame t.
        patch: (N,) int labels >= 0 of the patch of each pixel (e.g. :func:`grid_patches`).
        V0: (3,) start translation direction (any norm > 0), camera frame t; it is oriented first so that the
            depths are positive on the whole (a start of the wrong sign would leave every patch depth at 0).
        Omega0: (3,) start rotation vector, radians per frame, camera frame t.
        sigma: (N,) > 0 expected |error| of n, calibrated units (None: all equal); residuals are divided by it,
            so a pixel with twice the expected error has a quarter of the weight. Zero or non-finite entries
            drop the pixel.
        scale: Cauchy scale in units of sigma (residuals beyond a few ``scale`` count little).
        max_evaluations: residual evaluations allowed per solve.
        tol: scipy's ftol = xtol = gtol.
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
    use, label, inv = _usable(n, g, xy, patch, sigma)
    norm0 = float(np.linalg.norm(V0))
    if use.sum() < 6 or not norm0 > 0 or not np.isfinite(Omega0).all():
        return PatchDepthResult(V0 / norm0 if norm0 > 0 else V0, Omega0.copy(), float("nan"), float("nan"),
                                0, 0, False)
    prob = PatchProblem(n[use], g[use], xy[use], label, inv[use])

    def solve(Vs):
        """Trust-region least squares in tangent coordinates p of the sphere at Vs, and Omega."""
        E = tangent_basis(Vs)

        def unpack(p):
            v = Vs + E @ p[:2]
            norm = np.linalg.norm(v)
            return v / norm, p[2:], norm

        def jac(p):
            V, Om, norm = unpack(p)
            J = prob.jacobian(V, Om)
            return np.concatenate([J[:, :3] @ ((E - np.outer(V, V @ E)) / norm), J[:, 3:]], 1)

        res = least_squares(lambda p: prob.residuals(*unpack(p)[:2]), np.r_[0.0, 0.0, Omega0], jac=jac,
                            loss="cauchy", f_scale=scale, x_scale=np.r_[0.05, 0.05, 0.005, 0.005, 0.005],
                            max_nfev=max_evaluations, ftol=tol, xtol=tol, gtol=tol)
        V, Om, _ = unpack(res.x)
        return V, Om, prob.cost(V, Om, scale), res.nfev, res.status > 0

    Vs = V0 / norm0
    start_cost = prob.cost(Vs, Omega0, scale)
    # Orient by the majority of signed depths, not by comparing costs: at a start 0.5 deg/frame off in rotation
    # the rotational residual can make the wrong sign the cheaper one.
    V, Om, c, evals, ok = solve(prob.sign(Vs, Omega0) * Vs)
    if prob.sign(V, Om) < 0:
        V2, Om2, c2, e2, ok2 = solve(-V)
        evals += e2
        if c2 < c:
            V, Om, c, ok = V2, Om2, c2, ok2
    return PatchDepthResult(V, Om, c, start_cost, prob.count, int(evals), bool(ok))


def patch_depth_layer(n, g, xy, patch, V0, Omega0, *, sigma=None, scale: float = 1.0, max_evaluations: int = 200,
                      tol: float = 1e-10, damping: float = 1e-9):
    """:func:`patch_depth_pose` as a differentiable torch layer for one pair.

    The forward pass is the same solve (float64, NumPy); the backward differentiates the solution through the
    stationarity of the robust cost, grad_(p, Omega) f = 0 (implicit function theorem, the 5x5 Hessian in the
    sphere's tangent coordinates), exactly as :func:`nfvo.pose.cheirality.cheirality_pose` does.

    Args:
        n: (N,) tensor, calibrated normal flow per frame; g: (N, 2) tensor, unit calibrated gradients; xy: (N, 2)
            tensor, calibrated coordinates (frame t); sigma: (N,) tensor of expected errors or None — the inputs
            that get gradients. patch: (N,) int labels (array or tensor; no gradient). V0, Omega0: (3,) start
            (no gradient). scale, max_evaluations: as in :func:`patch_depth_pose`; tol: its tolerance (tight, so
            that the gradient is that of the minimiser); damping: relative Tikhonov damping of the Hessian.
    Returns:
        (V (3,), Omega (3,), PatchDepthResult): unit V and Omega (rad/frame, camera frame t) as tensors of n's
        dtype that carry the gradient, and the solver's diagnostics.
    """
    from types import SimpleNamespace

    import torch

    from nfvo.pose.cheirality import _ImplicitPose

    def arr(t):
        return t.detach().cpu().double().numpy() if torch.is_tensor(t) else np.asarray(t, np.float64)

    labels = patch.cpu().numpy() if torch.is_tensor(patch) else np.asarray(patch)
    res = patch_depth_pose(arr(n), arr(g), arr(xy), labels, arr(V0), arr(Omega0),
                           sigma=None if sigma is None else arr(sigma), scale=scale, max_evaluations=max_evaluations,
                           tol=tol)
    use, label, _ = _usable(arr(n), arr(g), arr(xy), labels.reshape(-1), None if sigma is None else arr(sigma))
    idx = torch.from_numpy(np.nonzero(use)[0]).to(n.device)
    lab = torch.from_numpy(label).to(n.device)
    s = torch.ones_like(n) if sigma is None else sigma

    def build(n_, g_, xy_, s_):
        prob = PatchProblem(n_[0, idx], g_[0, idx], xy_[0, idx], lab, 1.0 / s_[0, idx])
        return SimpleNamespace(objective=lambda V, Om: prob.cost(V[0], Om[0], scale)[None])

    V = torch.as_tensor(res.V, dtype=n.dtype, device=n.device)[None]
    Om = torch.as_tensor(res.Omega, dtype=n.dtype, device=n.device)[None]
    keep = torch.tensor([bool(np.isfinite(res.cost))], device=n.device)
    V, Om = _ImplicitPose.apply(V, Om, build, damping, keep, n[None], g[None], xy[None], s[None])
    return V[0], Om[0], res
