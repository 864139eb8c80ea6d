"""Step lengths of several consecutive frame pairs at once, from normal flow seen by shared patch depths.

A patch is a small image region with one inverse depth d, given in the frame it is anchored in (its 3D point
is X = B / d there: B = (x, y, 1) is the calibrated ray of its centre when it is anchored where it was first
seen, a fixed 3D point with d = 1 once that frame has left the window). Pair t (frames t -> t+1) has the unit
translation direction V_t, the rotation R_t = exp(Omega_t) and the step length s_t, in camera t's frame (x right,
y down, z forward); its relative pose is (R_t, s_t V_t) as everywhere in nfvo. The patch's depth in camera t is

    Z = e / d - sum_{k = j..t-1} s_k W[k, t],      e = [R_jt^T B]_z,   W[k, t] = [R_kt^T V_k]_z

(j: the anchor's pair position, R_kt: camera t's orientation in camera k). A pixel x of the patch in frame t is
taken at that depth (one depth per patch, as the pair solver :mod:`nfvo.pose.patchdepth` assumes), and its
normal flow is predicted exactly, without the first-order motion model:

    n = g . (proj(R_t^T ((x, 1) Z - s_t V_t)) - x).

The directions and the rotations come from the pair frontend and stay fixed; the unknowns are log s_t of the
free pairs and log d of the free patches (both positive by construction: depth positivity stays a constraint).
Fixed steps, or patches whose points are known, fix the gauge; every other step is measured against them
through the depths it shares with them.

:func:`solve_steps` minimises the robust sum of residuals in units of each pixel's expected error by
Levenberg-Marquardt on Cauchy-reweighted rows (scale :data:`CAUCHY_SCALE` expected errors; an exact sparse
Jacobian, scipy's sparse direct solver), plus linear priors on the log steps (:class:`StepPrior`: a weak
smoothness prior decides only where the flow does not; a gauge holds the mean of a group of steps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.geometry.lie import so3_exp
from nfvo.geometry.motion import gradient_rows, rotational_normal_flow

LOG_D_LIMIT = 30.0  # |log d| beyond this is a patch without depth information, not a depth
MIN_DEPTH_RATIO = 0.05  # a depth below this fraction of the anchor's e / d: the point would pass the camera
BEHIND_RESIDUAL = 10.0  # expected errors: the residual of such a row (as bad as a clear outlier)
# at most this many unknowns (a new pair's step alone, a short window): dense normal equations; the sparse
# matrices' set-up cost several times the whole solve of a single step
DENSE_UNKNOWNS = 16
# expected errors: the scale of the Cauchy loss on the rows and the step priors. 1.5-4 gave the 100-frame suite's
# KITTI, drives and TUM 5-30 % less ATE, but the 300-frame drone 4-16 % more (past the peer's) and exact flow on the
# drive 1.5-3x more: rows the flow calls ordinary carry the patch model's own errors (docs/decisions.md)
CAUCHY_SCALE = 1.0


@dataclass
class StepRows:
    """The observations of one window solve, one row per pixel (calibrated units).

    Attributes:
        patch: (R,) int index of the row's patch (0..P-1).
        pair: (R,) int window position t of the pair whose normal flow the row is.
        xy: (R, 2) calibrated coordinates of the pixel in frame t.
        g: (R, 2) unit gradient direction there (calibrated).
        n: (R,) signed normal flow n.g, calibrated units per frame.
        inv_sigma: (R,) 1 / expected error of n, calibrated units.
        B: (P, 3) each patch's B in its anchor's frame (the calibrated ray (x, y, 1) of its centre, or its
            fixed 3D point, trajectory units, with d = 1).
        anchor: (P,) int window position j of each patch's anchor (j <= every pair that observes it).
    """

    patch: np.ndarray
    pair: np.ndarray
    xy: np.ndarray
    g: np.ndarray
    n: np.ndarray
    inv_sigma: np.ndarray
    B: np.ndarray
    anchor: np.ndarray

    def __len__(self) -> int:
        return len(self.patch)


@dataclass(frozen=True)
class StepPrior:
    """A residual (sum_i weights_i log s_{pairs_i} - target) / sigma on the log steps of window positions
    ``pairs``: (k0, k1) with weights (-1, 1) and target 0 is a smoothness prior; a group's positions with
    weights 1/n and a tight sigma hold the group's mean log step (a gauge)."""

    pairs: tuple[int, ...]
    weights: tuple[float, ...]
    target: float
    sigma: float


@dataclass(frozen=True)
class StepOptions:
    """How :func:`solve_steps` iterates: at most ``max_iterations`` Levenberg-Marquardt steps, stopping once the
    robust cost falls by less than the fraction ``tol`` in one."""

    max_iterations: int = 6
    tol: float = 1e-3


@dataclass
class StepSolution:
    """Result of :func:`solve_steps`: log_s (K,), log_d (P,) (fixed entries as given), the mean robust cost per
    row at the start and at the solution, the residual evaluations used, whether it stopped on its tolerance,
    and the rows' residuals (R,) at the solution, in expected errors."""

    log_s: np.ndarray
    log_d: np.ndarray
    start_cost: float
    cost: float
    evaluations: int
    success: bool
    residuals: np.ndarray


def transfer_weights(R: np.ndarray, V: np.ndarray, R_kt: np.ndarray | None = None) -> np.ndarray:
    """W (K, K): W[k, t] = [R_kt^T V_k]_z for k < t (0 elsewhere), R_kt = R_k ... R_{t-1}.

    Args:
        R: (K, 3, 3) rotation of each pair (camera t+1's orientation in camera t).
        V: (K, 3) unit translation direction of each pair, camera t's frame.
        R_kt: :func:`pair_rotations` of R where already formed.
    """
    K = len(V)
    R_kt = pair_rotations(R) if R_kt is None else R_kt
    W = np.zeros((K, K))
    for k in range(K):
        for t in range(k + 1, K):
            W[k, t] = V[k] @ R_kt[k, t][:, 2]
    return W


def pair_rotations(R: np.ndarray) -> np.ndarray:
    """(K, K, 3, 3): [j, t] = R_jt = R_j ... R_{t-1} for j < t (identity on and below the diagonal)."""
    K = len(R)
    out = np.tile(np.eye(3), (K, K, 1, 1))
    for j in range(K):
        for t in range(j + 1, K):
            out[j, t] = out[j, t - 1] @ R[t - 1]
    return out


def host_inverse_depth(n: np.ndarray, g: np.ndarray, xy: np.ndarray, inv_sigma: np.ndarray, patch: np.ndarray,
                       count: int, V: np.ndarray, Omega: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Inverse depths (count,) (1 / trajectory units) of patches from their host pair alone (a start for
    :func:`solve_steps`), and each patch's parallax (count,): the RMS of its translational normal flow in units
    of the expected error (below ~1 its depth is noise).

    Each patch's least-squares rho = s / Z of the first-order model n = rho (a.V) + b.Omega (the model the
    layer fitted Omega with: measured on KITTI, the exact rotational flow here cost 5 % of ATE), clipped to be
    positive, whose depth after the step, Z - s V_z = s / rho, gives d = 1 / Z. Rows as in :class:`StepRows`;
    V (3,) unit, Omega (3,) rad/frame.
    """
    a, b = gradient_rows(g, xy)
    alpha, c = a @ V, n - b @ Omega
    w = inv_sigma * inv_sigma
    num = np.bincount(patch, w * alpha * c, count)
    den = np.bincount(patch, w * alpha * alpha, count)
    rho = np.maximum(num / np.maximum(den, np.finfo(float).tiny), 1e-6)
    parallax = rho * np.sqrt(den / np.maximum(np.bincount(patch, minlength=count), 1))
    return 1.0 / (step * np.maximum(1.0 / rho + V[2], 1e-3)), parallax


TURN_EVIDENCE = 2.0  # translation_evidence below which a pair only turns (or stands): chosen on the suite (1, 2, 4)


def translation_evidence(n: np.ndarray, g: np.ndarray, xy: np.ndarray, inv_sigma: np.ndarray, patch: np.ndarray,
                         count: int, V: np.ndarray, Omega: np.ndarray) -> float:
    """How much a translation along V explains of a pair's normal flow beyond a pure rotation: the drop of the
    sum of squared residuals (in expected errors, each capped at 3) per observed patch when every patch gets
    its own inverse depth, both models with a small rotation correction of their own.

    A pure rotation leaves below 1 (each patch's depth fits a little noise); a moving camera tens (measured on
    the validation suite: 2-50 on moving pairs, -1 to 1.5 on turns on the spot and stops).
    Both models start from the exact rotational flow of Omega, so a fast turn's second-order flow is not taken
    for parallax. Rows as in :func:`host_inverse_depth` (patch ids 0..count-1); V (3,) unit, Omega (3,) rad/frame.
    """
    a, b = gradient_rows(g, xy)
    c = (n - rotational_normal_flow(g, xy, so3_exp(np.asarray(Omega)[None])[0])) * inv_sigma
    B = b * inv_sigma[:, None]
    alone = np.linalg.lstsq(B, c, rcond=None)[0]
    # with a depth per patch: each patch's column touches its rows only, so the depths are projected out patch by
    # patch (the normal equations' Schur complement) and the rotation correction solved on what is left
    d = (a @ V) * inv_sigma
    dd = np.maximum(np.bincount(patch, d * d, count), np.finfo(float).tiny)

    def project(col):
        return col - d * (np.bincount(patch, d * col, count) / dd)[patch]

    delta = np.linalg.lstsq(np.stack([project(B[:, k]) for k in range(3)], 1), project(c), rcond=None)[0]
    left = c - B @ delta
    rho = np.maximum(np.bincount(patch, d * left, count) / dd, 0.0)  # depths are positive
    costs = [np.minimum((c - B @ alone) ** 2, 9.0).sum(), np.minimum((left - d * rho[patch]) ** 2, 9.0).sum()]
    return float((costs[0] - costs[1]) / max(np.count_nonzero(np.bincount(patch, minlength=count)), 1))


class _Problem:
    """Residuals and exact sparse Jacobian of the rows in x = (log s of free pairs, log d of free patches)."""

    def __init__(self, rows: StepRows, R, V, log_s, log_d, free_s, free_d, priors):
        self.r, self.R, self.V = rows, np.asarray(R, np.float64), np.asarray(V, np.float64)
        self.log_s, self.log_d = log_s.astype(np.float64).copy(), log_d.astype(np.float64).copy()
        K = len(log_s)
        self.free_s, self.free_d = np.flatnonzero(free_s), np.flatnonzero(free_d)
        self.col_s = np.full(K, -1)
        self.col_s[self.free_s] = np.arange(len(self.free_s))
        self.col_d = np.full(len(log_d), -1)
        self.col_d[self.free_d] = len(self.free_s) + np.arange(len(self.free_d))
        self.priors = list(priors)
        self.j = rows.anchor[rows.patch]
        self.ray = np.concatenate([rows.xy, np.ones((len(rows), 1))], 1)
        self.B_row = np.asarray(rows.B, np.float64)[rows.patch]
        # rotations and directions are held: the chain (and each row's anchor depth factor e) is formed once
        self.Rjt = pair_rotations(self.R)
        self.W = transfer_weights(self.R, self.V, self.Rjt)
        self.e = np.einsum("ri,ri->r", self.B_row, self.Rjt[self.j, rows.pair][:, :, 2])  # e = [R_jt^T B]_z
        self._last = None  # (x, terms) of the last evaluation: the Jacobian is taken where the residuals were

    def x0(self) -> np.ndarray:
        return np.concatenate([self.log_s[self.free_s], self.log_d[self.free_d]])

    def unpack(self, x):
        """(log_s (K,), log_d (P,)) with the free entries taken from x."""
        log_s, log_d = self.log_s.copy(), self.log_d.copy()
        log_s[self.free_s] = x[: len(self.free_s)]
        log_d[self.free_d] = x[len(self.free_s):]
        return log_s, log_d

    def project(self, s_row, Z, anchor_z, R_row, V_row):
        """(pred, Q, Qz, behind) of every row: its point, at depth Z along the row's ray before pair t's step
        s_row V_row and rotation R_row, seen from camera t+1. s_row may carry a leading axis of candidates
        (C, R); anchor_z: (R,) the point's depth in its anchor's frame (e / d)."""
        r, s_row = self.r, np.asarray(s_row)
        if s_row.ndim == 1:
            Q = np.einsum("ri,rij->rj", self.ray * Z[:, None] - s_row[:, None] * V_row, R_row)  # R_t^T P, row by row
        else:  # Q is affine in the step: two products for all candidates instead of one per candidate
            Q = np.einsum("ri,rij->rj", self.ray * Z[:, None], R_row) - s_row[..., None] * np.einsum(
                "ri,rij->rj", V_row, R_row)
        # a point that would pass (nearly) behind the camera is a row the model cannot explain: a fixed bad
        # residual with no gradient, so that no step can improve the cost by pushing rows there
        behind = (Z < MIN_DEPTH_RATIO * anchor_z) | (Q[..., 2] < MIN_DEPTH_RATIO * np.abs(Z))
        Qz = np.where(behind, 1.0, Q[..., 2])
        pred = np.where(behind, r.n - BEHIND_RESIDUAL / r.inv_sigma,
                        (r.g * (Q[..., :2] / Qz[..., None] - r.xy)).sum(-1))
        return pred, Q, Qz, behind

    def _terms(self, x):
        """Everything the residuals and the Jacobian share at x (the last evaluation's where x is the same)."""
        if self._last is not None and np.array_equal(self._last[0], x):
            return self._last[1]
        t = self._evaluate(x)
        self._last = (np.array(x, np.float64), t)
        return t

    def _evaluate(self, x):
        log_s, log_d = self.unpack(x)
        s, r = np.exp(log_s), self.r
        M = s[:, None] * self.W  # M[k, t] = s_k W[k, t]
        S = np.flip(np.cumsum(np.flip(M, 0), 0), 0)  # S[j, t] = sum_{k >= j} M[k, t] (W is 0 unless k < t)
        d = np.exp(np.clip(log_d, -LOG_D_LIMIT, LOG_D_LIMIT))[r.patch]
        Z = self.e / d - S[self.j, r.pair]
        R_row = self.R[r.pair]
        pred, Q, Qz, behind = self.project(s[r.pair], Z, self.e / d, R_row, self.V[r.pair])
        # d pred / d P = R_t (d pred / d Q), d pred / d Q = (g_x / Qz, g_y / Qz, -(g . Q_xy) / Qz^2)
        G = np.concatenate([r.g / Qz[:, None], -((r.g * Q[:, :2]).sum(1) / Qz ** 2)[:, None]], 1)
        G = np.where(behind[:, None], 0.0, G)
        H = np.einsum("rij,rj->ri", R_row, G)
        return dict(log_s=log_s, s=s, d=d, Z=Z, pred=pred, H=H)

    def residuals(self, x) -> np.ndarray:
        t = self._terms(x)
        data = self.r.inv_sigma * (self.r.n - t["pred"])
        prior = [(np.dot(q.weights, t["log_s"][list(q.pairs)]) - q.target) / q.sigma for q in self.priors]
        return np.concatenate([data, prior])

    def jacobian(self, x):
        from scipy.sparse import coo_matrix

        t = self._terms(x)
        s, d, H, W = t["s"], t["d"], t["H"], self.W
        r, n_rows = self.r, len(self.r)
        Hray = (H * self.ray).sum(1)  # d pred / d Z
        HV = (H * self.V[r.pair]).sum(1)
        rows, cols, vals = [], [], []
        for k in self.free_s:
            own, earlier = self._rows_through(k)  # d P / d log s_t = -s_t V_t; d Z / d log s_k = -s_k W[k, t]
            v = np.concatenate([-s[k] * HV[own], -s[k] * W[k, r.pair[earlier]] * Hray[earlier]])
            idx = np.concatenate([own, earlier])
            rows.append(idx), cols.append(np.full(len(idx), self.col_s[k])), vals.append(-r.inv_sigma[idx] * v)
        free = np.flatnonzero(self.col_d[r.patch] >= 0)  # d Z / d log d = -e / d
        rows.append(free), cols.append(self.col_d[r.patch[free]])
        vals.append(r.inv_sigma[free] * (self.e[free] / d[free]) * Hray[free])
        for i, q in enumerate(self.priors):
            free = [(self.col_s[k], w) for k, w in zip(q.pairs, q.weights, strict=True) if self.col_s[k] >= 0]
            if free:
                rows.append(np.full(len(free), n_rows + i)), cols.append(np.array([c for c, _ in free]))
                vals.append(np.array([w / q.sigma for _, w in free]))
        shape = (n_rows + len(self.priors), len(self.free_s) + len(self.free_d))
        return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape).tocsr()

    def _rows_through(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """The rows pair m's motion moves: its own (pair m's observations) and the later pairs' rows of points
        anchored at or before m (their depth in the later camera goes through pair m's step)."""
        r = self.r
        return np.flatnonzero(r.pair == m), np.flatnonzero((self.j <= m) & (r.pair > m))


def scan_step(rows: StepRows, R: np.ndarray, V: np.ndarray, log_s: np.ndarray, log_d: np.ndarray, k: int,
              candidates: np.ndarray) -> float:
    """The log step of pair k among ``candidates`` (log values) whose rows cost least (Cauchy), every other
    step and every depth held: a global start for :func:`solve_steps` where a step may have changed by orders
    of magnitude (a car stopping). ``rows``: pair k's own rows (the points they see do not depend on its
    step, so every candidate is scored at once); other arguments as in :func:`solve_steps`."""
    if not np.all(rows.pair == k):
        raise ValueError("scan_step takes the rows of pair k only")
    free_s = np.zeros(len(log_s), bool)
    free_s[k] = True
    prob = _Problem(rows, R, V, log_s, log_d, free_s, np.zeros(len(log_d), bool), ())
    t = prob._terms(np.array([log_s[k]]))
    pred, *_ = prob.project(np.exp(np.asarray(candidates, np.float64))[:, None], t["Z"],
                            prob.e / t["d"], prob.R[rows.pair], prob.V[rows.pair])
    costs = np.log1p((rows.inv_sigma * (rows.n - pred) / CAUCHY_SCALE) ** 2).sum(1)
    return float(candidates[int(np.argmin(costs))])


def solve_steps(rows: StepRows, R: np.ndarray, V: np.ndarray, log_s: np.ndarray, log_d: np.ndarray,
                free_s: np.ndarray, free_d: np.ndarray, *, priors=(),
                options: StepOptions = StepOptions()) -> StepSolution:
    """Step lengths and patch depths of a window that explain its rows best (see the module docstring).

    Levenberg-Marquardt on the normal equations of the window (a few hundred unknowns: the patches' depths
    and the steps; each row sees one depth, so they are sparse and scipy's sparse direct solver takes them),
    Cauchy-robust through iteratively reweighted rows. scipy's trust-region solver with its iterative (LSMR)
    inner solves needed 30+ evaluations for the robust loss on this problem where this needs ~10.

    Args:
        rows: the observations (:class:`StepRows`).
        R: (K, 3, 3) rotations and V: (K, 3) unit directions of the window's pairs (camera t's frame).
        log_s: (K,) log step lengths (trajectory units per frame); the start for free pairs, the value of the
            others. log_d: (P,) log inverse depths of the patches (1 / trajectory units), likewise.
        free_s: (K,) bool, pairs whose step is solved. free_d: (P,) bool, patches whose depth is solved.
        priors: :class:`StepPrior` residuals on the log steps.
        options: :class:`StepOptions` (iterations, tolerance).
    Returns:
        :class:`StepSolution`; the start unchanged when nothing is free or there are no rows.
    """
    from scipy.sparse import diags
    from scipy.sparse.linalg import spsolve

    prob = _Problem(rows, R, V, log_s, log_d, free_s, free_d, priors)
    x = prob.x0()
    if len(x) == 0 or len(rows) == 0:
        return StepSolution(prob.log_s, prob.log_d, float("nan"), float("nan"), 0, False, np.zeros(len(rows)))

    def robust_cost(f):  # every residual, the rows' and the step priors', is Cauchy
        c2 = CAUCHY_SCALE ** 2  # c^2 log(1 + f^2 / c^2): f^2 near zero
        return float(c2 * np.sum(np.log1p(f ** 2 / c2)))

    f = prob.residuals(x)
    cost = start = robust_cost(f)
    lam, evaluations, converged = 1e-4, 1, False
    dense = len(x) <= DENSE_UNKNOWNS
    for _ in range(options.max_iterations):
        J = prob.jacobian(x)
        w = 1.0 / (1.0 + (f / CAUCHY_SCALE) ** 2)  # Cauchy weights (residuals in expected errors)
        if dense:
            J = J.toarray()
            H = J.T @ (w[:, None] * J)
        else:
            H = (J.T @ J.multiply(w[:, None]).tocsr()).tocsc()  # an arrow: each row sees one depth and a few steps
        grad = J.T @ (w * f)
        diag = H.diagonal()
        damp = np.maximum(diag, 1e-9 * max(float(diag.max()), 1e-300))
        while True:
            if dense:
                step = np.linalg.solve(H + lam * np.diag(damp), -grad)
            else:
                step = spsolve((H + lam * diags(damp)).tocsc(), -grad)
            f_new = prob.residuals(x + step)
            cost_new = robust_cost(f_new)
            evaluations += 1
            if cost_new < cost or lam > 1e8:
                break
            lam *= 4.0
        if not cost_new < cost:
            converged = True  # no step lowers the cost: a minimum
            break
        decrease = (cost - cost_new) / max(cost, 1e-300)
        x, f, cost, lam = x + step, f_new, cost_new, max(lam / 3.0, 1e-7)
        if decrease < options.tol:
            converged = True
            break
    log_s_new, log_d_new = prob.unpack(x)
    n = len(f)
    return StepSolution(log_s_new, log_d_new, start / n, cost / n, evaluations, converged, f[: len(rows)])
