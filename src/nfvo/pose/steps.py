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

The directions and the rotations come from the pair frontend and stay fixed unless some are freed; the
unknowns are log s_t of the free pairs and log d of the free patches (both positive by construction: depth
positivity stays a constraint), for freed rotations a correction R_t -> R_t exp([delta_t]x), which moves
the rows of pair t and, through R_jt and W, the depths of the points that later pairs see, and for freed
directions a step alpha_t (2,) in the tangent plane of the unit sphere at V_t, V_t -> normalise(V_t + E_t
alpha_t), which moves pair t's rows and, through W, the same depths.
Fixed steps, or patches whose points are known, fix the gauge; every other step is measured against them
through the depths it shares with them.

:func:`solve_steps` minimises the robust sum of residuals in units of each pixel's expected error by
Levenberg-Marquardt on Cauchy-reweighted rows (scale :data:`CAUCHY_SCALE` expected errors; an exact sparse
Jacobian, scipy's sparse direct solver), plus linear priors on the log steps (:class:`StepPrior`: a weak
smoothness prior decides only where the flow does not; a gauge holds the mean of a group of steps) and quadratic
priors holding each freed rotation and direction near given ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.geometry.lie import so3_between, so3_exp
from nfvo.geometry.motion import gradient_rows, rotational_normal_flow, tangent_basis

LOG_D_LIMIT = 30.0  # |log d| beyond this is a patch without depth information, not a depth
MIN_DEPTH_RATIO = 0.05  # a depth below this fraction of the anchor's e / d: the point would pass the camera
BEHIND_RESIDUAL = 10.0  # expected errors: the residual of such a row (as bad as a clear outlier)
# at most this many unknowns (a new pair's step alone, a short window): dense normal equations; the sparse
# matrices' set-up cost several times the whole solve of a single step
DENSE_UNKNOWNS = 16
# expected errors: the scale of the Cauchy loss on the rows and the step priors. 1.5-4 gave the 100-frame suite's
# KITTI, drives and TUM 5-30 % less ATE, but the 300-frame drone 4-16 % more (past the peer's) and exact flow on the
# drive 1.5-3x more: rows the flow calls ordinary carry the patch model's own errors (docs/BENCHMARKS.md)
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


@dataclass
class StepSolution:
    """Result of :func:`solve_steps`: log_s (K,), log_d (P,) (fixed entries as given), the mean robust cost per
    row at the start and at the solution, the residual evaluations used, whether it stopped on its tolerance,
    the rows' residuals (R,) at the solution, in expected errors, the rotation corrections delta (K, 3) rad
    (R_t -> R_t exp([delta_t]x); zero where the rotation was held) and the directions V (K, 3) unit, camera
    t's frame (as given where held)."""

    log_s: np.ndarray
    log_d: np.ndarray
    start_cost: float
    cost: float
    evaluations: int
    success: bool
    residuals: np.ndarray
    delta: np.ndarray
    V: np.ndarray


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


def _tangents(V: np.ndarray) -> np.ndarray:
    """(K, 3, 2) tangent bases at the directions V (K, 3) (a zero V, a pair without translation, gets one at +z:
    it is never freed)."""
    moving = np.linalg.norm(V, axis=1, keepdims=True) > 0
    return tangent_basis(np.where(moving, V, [0.0, 0.0, 1.0]))


class _Problem:
    """Residuals and exact sparse Jacobian of the rows in x = (log s of free pairs, log d of free patches,
    rotation corrections delta (3 each) of the pairs whose rotation is free: R_t -> R_t exp([delta_t]x), tangent
    steps alpha (2 each) of the pairs whose direction is free: V_t -> normalise(V_t + E_t alpha_t))."""

    def __init__(self, rows: StepRows, R, V, log_s, log_d, free_s, free_d, priors, free_r=None,
                 rotation_prior=None, rotation_sigma=1.0, free_v=None, direction_prior=None,
                 direction_sigma=1.0):
        self.r, self.R, self.V = rows, np.asarray(R, np.float64), np.asarray(V, np.float64)
        self.log_s, self.log_d = log_s.astype(np.float64).copy(), log_d.astype(np.float64).copy()
        K = len(log_s)
        self.free_s, self.free_d = np.flatnonzero(free_s), np.flatnonzero(free_d)
        self.free_r = np.flatnonzero(np.zeros(K, bool) if free_r is None else free_r)
        self.col_s = np.full(K, -1)
        self.col_s[self.free_s] = np.arange(len(self.free_s))
        self.col_d = np.full(len(log_d), -1)
        self.col_d[self.free_d] = len(self.free_s) + np.arange(len(self.free_d))
        self.col_r = np.full(K, -1)
        self.col_r[self.free_r] = self.n_fixed + 3 * np.arange(len(self.free_r))
        self.free_v = np.flatnonzero(np.zeros(K, bool) if free_v is None else free_v)
        self.col_v = np.full(K, -1)
        self.col_v[self.free_v] = self.n_fixed + 3 * len(self.free_r) + 2 * np.arange(len(self.free_v))
        self.direction_prior = self.V.copy() if direction_prior is None else np.asarray(direction_prior, np.float64)
        self.direction_sigma = float(direction_sigma)
        self.E = _tangents(self.V)
        self.rotation_prior = np.zeros((K, 3)) if rotation_prior is None else np.asarray(rotation_prior, np.float64)
        self.rotation_sigma = float(rotation_sigma)
        self.priors = list(priors)
        self.j = rows.anchor[rows.patch]
        self.ray = np.concatenate([rows.xy, np.ones((len(rows), 1))], 1)
        self.B_row = np.asarray(rows.B, np.float64)[rows.patch]
        # the chain (and with it each row's anchor depth factor e) never changes where every rotation and direction
        # is held: formed once, not at every evaluation
        self.held_chain = None if len(self.free_r) or len(self.free_v) else self.chain(self.R, self.V)
        self.held_e = None if self.held_chain is None else self.anchor_factor(self.held_chain[0])
        self._last = None  # (x, terms) of the last evaluation: the Jacobian is taken where the residuals were

    @property
    def n_fixed(self) -> int:
        """Columns before the rotation corrections: the steps' and the depths'."""
        return len(self.free_s) + len(self.free_d)

    def x0(self) -> np.ndarray:
        return np.concatenate([self.log_s[self.free_s], self.log_d[self.free_d], np.zeros(3 * len(self.free_r)),
                               np.zeros(2 * len(self.free_v))])

    def unpack(self, x):
        """(log_s (K,), log_d (P,), delta (K, 3), alpha (K, 2): zero where the rotation / direction is held)."""
        log_s, log_d = self.log_s.copy(), self.log_d.copy()
        n_s, n_d, n_r = len(self.free_s), len(self.free_d), 3 * len(self.free_r)
        log_s[self.free_s] = x[:n_s]
        log_d[self.free_d] = x[n_s:n_s + n_d]
        delta = np.zeros((len(log_s), 3))
        delta[self.free_r] = x[n_s + n_d:n_s + n_d + n_r].reshape(-1, 3)
        alpha = np.zeros((len(log_s), 2))
        alpha[self.free_v] = x[n_s + n_d + n_r:].reshape(-1, 2)
        return log_s, log_d, delta, alpha

    def fold(self, x) -> np.ndarray:
        """x with its rotation corrections moved into the pairs' rotations (and the prior's centres), so that
        the Jacobian, exact at delta = alpha = 0, stays exact at the next step; the direction prior's centre is
        a direction, so it needs no such move."""
        if len(self.free_r) or len(self.free_v):  # the pairs' motions move: what was evaluated at x no longer holds
            _, _, delta, alpha = self.unpack(x)
            self.R = self.rotations(delta)
            self.rotation_prior = self.rotation_prior - delta
            self.V = self.directions(alpha)
            self.E = _tangents(self.V)
            self._last = None
        x = x.copy()
        x[self.n_fixed:] = 0.0
        return x

    def chain(self, R, V):
        """(R_jt (K, K, 3, 3), W (K, K)) of the pairs' rotations R (K, 3, 3) and directions V (K, 3)."""
        R_jt = pair_rotations(R)
        return R_jt, transfer_weights(R, V, R_jt)

    def anchor_factor(self, Rjt: np.ndarray) -> np.ndarray:
        """(R,) e = [R_jt^T B]_z of every row: its point's depth factor in camera t (Rjt: :meth:`chain`'s)."""
        return np.einsum("ri,ri->r", self.B_row, Rjt[self.j, self.r.pair][:, :, 2])

    def rotations(self, delta: np.ndarray) -> np.ndarray:
        """(K, 3, 3) the pairs' rotations after the corrections delta (K, 3)."""
        return self.R @ so3_exp(delta) if len(self.free_r) else self.R

    def directions(self, alpha: np.ndarray) -> np.ndarray:
        """(K, 3) the pairs' unit directions after the tangent steps alpha (K, 2)."""
        if not len(self.free_v):
            return self.V
        V, f = self.V.copy(), self.free_v
        V[f] += np.einsum("kij,kj->ki", self.E[f], alpha[f])
        V[f] /= np.linalg.norm(V[f], axis=1, keepdims=True)
        return V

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
        log_s, log_d, delta, alpha = self.unpack(x)
        s, r = np.exp(log_s), self.r
        R, V = self.rotations(delta), self.directions(alpha)
        Rjt, W = self.held_chain or self.chain(R, V)
        M = s[:, None] * W  # M[k, t] = s_k W[k, t]
        S = np.flip(np.cumsum(np.flip(M, 0), 0), 0)  # S[j, t] = sum_{k >= j} M[k, t] (W is 0 unless k < t)
        d = np.exp(np.clip(log_d, -LOG_D_LIMIT, LOG_D_LIMIT))[r.patch]
        e = self.anchor_factor(Rjt) if self.held_e is None else self.held_e
        Z = e / d - S[self.j, r.pair]
        R_row = R[r.pair]
        pred, Q, Qz, behind = self.project(s[r.pair], Z, e / d, R_row, V[r.pair])
        # d pred / d P = R_t (d pred / d Q), d pred / d Q = (g_x / Qz, g_y / Qz, -(g . Q_xy) / Qz^2)
        G = np.concatenate([r.g / Qz[:, None], -((r.g * Q[:, :2]).sum(1) / Qz ** 2)[:, None]], 1)
        G = np.where(behind[:, None], 0.0, G)
        H = np.einsum("rij,rj->ri", R_row, G)
        return dict(log_s=log_s, s=s, d=d, e=e, Z=Z, pred=pred, H=H, G=G, Q=Q, R=R, Rjt=Rjt, W=W, delta=delta,
                    alpha=alpha, V=V)

    def residuals(self, x) -> np.ndarray:
        t = self._terms(x)
        data = self.r.inv_sigma * (self.r.n - t["pred"])
        prior = [(np.dot(q.weights, t["log_s"][list(q.pairs)]) - q.target) / q.sigma for q in self.priors]
        rot = ((t["delta"] - self.rotation_prior)[self.free_r] / self.rotation_sigma).ravel()
        f = self.free_v
        # the prior's direction in the tangent coordinates at the current one (first order: E^T V_prior)
        toward = np.einsum("kia,ki->ka", self.E[f], self.direction_prior[f])
        direction = ((t["alpha"][f] - toward) / self.direction_sigma).ravel()
        return np.concatenate([data, prior, rot, direction])

    def jacobian(self, x):
        from scipy.sparse import coo_matrix

        t = self._terms(x)
        s, d, H, W = t["s"], t["d"], t["H"], t["W"]
        r, n_rows = self.r, len(self.r)
        Hray = (H * self.ray).sum(1)  # d pred / d Z
        HV = (H * t["V"][r.pair]).sum(1)
        rows, cols, vals = [], [], []
        for k in self.free_s:
            own, earlier = self._rows_through(k)  # d P / d log s_t = -s_t V_t; d Z / d log s_k = -s_k W[k, t]
            v = np.concatenate([-s[k] * HV[own], -s[k] * W[k, r.pair[earlier]] * Hray[earlier]])
            idx = np.concatenate([own, earlier])
            rows.append(idx), cols.append(np.full(len(idx), self.col_s[k])), vals.append(-r.inv_sigma[idx] * v)
        free = np.flatnonzero(self.col_d[r.patch] >= 0)  # d Z / d log d = -e / d
        rows.append(free), cols.append(self.col_d[r.patch[free]])
        vals.append(r.inv_sigma[free] * (t["e"][free] / d[free]) * Hray[free])
        self._rotation_columns(t, Hray, rows, cols, vals)
        self._direction_columns(t, H, Hray, rows, cols, vals)
        n_prior = len(self.priors)
        for i, q in enumerate(self.priors):
            free = [(self.col_s[k], w) for k, w in zip(q.pairs, q.weights, strict=True) if self.col_s[k] >= 0]
            if free:
                rows.append(np.full(len(free), n_rows + i)), cols.append(np.array([c for c, _ in free]))
                vals.append(np.array([w / q.sigma for _, w in free]))
        n_rot, n_dir = 3 * len(self.free_r), 2 * len(self.free_v)
        rows.append(n_rows + n_prior + np.arange(n_rot + n_dir))
        cols.append(np.arange(self.n_fixed, self.n_fixed + n_rot + n_dir))  # the priors' rows are diagonal
        vals.append(np.r_[np.full(n_rot, 1.0 / self.rotation_sigma), np.full(n_dir, 1.0 / self.direction_sigma)])
        shape = (n_rows + n_prior + n_rot + n_dir, self.n_fixed + n_rot + n_dir)
        return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape).tocsr()

    def _rows_through(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """The rows pair m's motion moves: its own (pair m's observations) and the later pairs' rows of points
        anchored at or before m (their depth in the later camera goes through pair m's step)."""
        r = self.r
        return np.flatnonzero(r.pair == m), np.flatnonzero((self.j <= m) & (r.pair > m))

    def _direction_columns(self, t, H, Hray, rows, cols, vals) -> None:
        """d residual / d alpha_m: a pair's own rows through P = (x, 1) Z - s_m V_m, later rows through the depth
        of the points they see (d Z_u = -s_m [R_mu^T E_m alpha]_z)."""
        r, s, Rjt = self.r, t["s"], t["Rjt"]
        for m in self.free_v:
            own, later = self._rows_through(m)
            c = Rjt[m, r.pair[later]][:, :, 2]  # (rows, 3): camera u's optical axis in camera m
            dpred = np.concatenate([-s[m] * H[own] @ self.E[m], -s[m] * Hray[later, None] * (c @ self.E[m])])
            idx = np.concatenate([own, later])
            for a in range(2):
                rows.append(idx), cols.append(np.full(len(idx), self.col_v[m] + a))
                vals.append(-r.inv_sigma[idx] * dpred[:, a])

    def _rotation_columns(self, t, Hray, rows, cols, vals) -> None:
        """d residual / d delta_m: a pair's own rows through Q = (R_m exp(delta))^T P (d Q = Q x delta), later
        rows through the point's depth, which R_m turns in frame m+1 (d Z_u = (R_{m+1,u} e_z x X_{m+1}) . delta)."""
        r, s, d, Rjt = self.r, t["s"], t["d"], t["Rjt"]
        K = len(self.log_s)
        for m in self.free_r:
            own, later = self._rows_through(m)
            dpred = np.cross(t["G"][own], t["Q"][own])
            if len(later) and m + 1 < K:
                j = self.j[later]
                # X_{m+1} = R_{j,m+1}^T B / d - sum_{k=j..m} s_k R_{k,m+1}^T V_k
                moved = np.stack([Rjt[k, m + 1].T @ t["V"][k] * s[k] for k in range(m + 1)])  # (m+1, 3)
                tail = np.flip(np.cumsum(np.flip(moved, 0), 0), 0)  # tail[j] = sum_{k=j..m}
                X = np.einsum("rji,rj->ri", Rjt[j, m + 1], self.B_row[later]) / d[later, None] - tail[j]
                c = Rjt[m + 1, r.pair[later]][:, :, 2]
                dZ = np.cross(c, X)
                dpred = np.concatenate([dpred, Hray[later, None] * dZ])
                idx = np.concatenate([own, later])
            else:
                idx = own
            for a in range(3):
                rows.append(idx), cols.append(np.full(len(idx), self.col_r[m] + a))
                vals.append(-r.inv_sigma[idx] * dpred[:, a])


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
                            t["e"] / t["d"], t["R"][rows.pair], t["V"][rows.pair])
    costs = np.log1p((rows.inv_sigma * (rows.n - pred) / CAUCHY_SCALE) ** 2).sum(1)
    return float(candidates[int(np.argmin(costs))])


def solve_steps(rows: StepRows, R: np.ndarray, V: np.ndarray, log_s: np.ndarray, log_d: np.ndarray,
                free_s: np.ndarray, free_d: np.ndarray, *, priors=(), free_r: np.ndarray | None = None,
                rotation_prior: np.ndarray | None = None, rotation_sigma: float = 1.0,
                free_v: np.ndarray | None = None, direction_prior: np.ndarray | None = None,
                direction_sigma: float = 1.0, max_iterations: int = 6, tol: float = 1e-3) -> StepSolution:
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
        free_r: (K,) bool, pairs whose rotation gets a correction delta (R_t -> R_t exp([delta]x), rad), held
            near ``rotation_prior`` (K, 3) rad (default 0) by a residual (delta - prior) / ``rotation_sigma``
            per component (None: every rotation fixed).
        free_v: (K,) bool, pairs whose direction is solved (on the unit sphere), held near ``direction_prior``
            (K, 3) unit (default: V) by a residual of the tangent-plane offset / ``direction_sigma`` (rad) per
            component (None: every direction fixed).
        max_iterations: LM iterations; tol: relative decrease of the robust cost at which it stops.
    Returns:
        :class:`StepSolution`; the start unchanged when nothing is free or there are no rows.
    """
    from scipy.sparse import diags
    from scipy.sparse.linalg import spsolve

    prob = _Problem(rows, R, V, log_s, log_d, free_s, free_d, priors, free_r, rotation_prior, rotation_sigma,
                    free_v, direction_prior, direction_sigma)
    x = prob.x0()
    if len(x) == 0 or len(rows) == 0:
        return StepSolution(prob.log_s, prob.log_d, float("nan"), float("nan"), 0, False, np.zeros(len(rows)),
                            np.zeros((len(log_s), 3)), prob.V.copy())
    robust = len(rows) + len(priors)  # the rows and the step priors are Cauchy; the pose priors quadratic

    def robust_cost(f):
        c2 = CAUCHY_SCALE ** 2  # c^2 log(1 + f^2 / c^2): f^2 near zero, like the quadratic priors
        return float(c2 * np.sum(np.log1p(f[:robust] ** 2 / c2)) + np.sum(f[robust:] ** 2))

    f = prob.residuals(x)
    cost = start = robust_cost(f)
    lam, evaluations, converged = 1e-4, 1, False
    dense = len(x) <= DENSE_UNKNOWNS
    for _ in range(max_iterations):
        J = prob.jacobian(x)
        w = np.ones(len(f))
        w[:robust] = 1.0 / (1.0 + (f[:robust] / CAUCHY_SCALE) ** 2)  # Cauchy weights (residuals in expected errors)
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
        x, f, cost, lam = prob.fold(x + step), f_new, cost_new, max(lam / 3.0, 1e-7)
        if decrease < tol:
            converged = True
            break
    log_s_new, log_d_new, _, _ = prob.unpack(x)
    delta = so3_between(R, prob.R) if len(prob.free_r) else np.zeros((len(log_s), 3))  # folded in along the way
    n = len(f)
    return StepSolution(log_s_new, log_d_new, start / n, cost / n, evaluations, converged, f[: len(rows)], delta,
                        prob.V.copy())
