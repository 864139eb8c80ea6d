"""The differentiable cheirality layer: relative pose from normal flow by depth positivity.

For a pixel with calibrated coordinates x = (x, y), unit image-gradient direction g and signed normal-flow
magnitude n (calibrated units per frame), the instantaneous motion model gives

    n = (1/Z) (g.A) V + (g.B) Omega,        rho(V, Omega) = ((g.A) V) (n - (g.B) Omega) = ((g.A) V)^2 / Z >= 0

at the true motion (A, B as in :mod:`nfvo.geometry.motion`). The layer finds the unit translation direction V
and the rotation Omega (rad/frame, camera frame at t) that minimise the weighted mean of a penalty R(-rho / s)
that is zero (or nearly) where rho >= 0, with s = median |n|.

Default solver (``method="lm"``): batched Levenberg-Marquardt over five parameters per pair (two tangent
coordinates of V on the unit sphere, three of Omega), with closed-form 5x5 solves, started at both (V0, Omega0)
and (-V0, Omega0) (rho is odd in V, so a local solver never crosses to the other sign). ``method="paper"``
reproduces the paper: L-BFGS with strong-Wolfe line search alternating V and Omega steps.

Backward: implicit differentiation of the stationarity condition grad_P f(P*, data) = 0 of the final objective,
dP*/d(data) = -(H + lambda I)^-1 d^2 f / dP d(data), P = (tangent V, Omega), H the exact Hessian; gradients
reach n, the per-pixel weights, g and xy. The start (V0, Omega0) only picks the basin: it gets no gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from nfvo.geometry.motion import gradient_rows, tangent_basis
from nfvo.pose.layer import METHODS, MIN_PIXELS, LayerOptions, PoseResult  # noqa: F401  (the layer's API)
from nfvo.pose.penalties import CHEIRALITY, Penalty


# ----------------------------------------------------------------------------------------------- geometry
def retract(V: torch.Tensor, E: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """V moved by tangent coordinates theta (B, 2) in basis E and normalised back onto the sphere."""
    return torch.nn.functional.normalize(V + (E @ theta.unsqueeze(-1)).squeeze(-1), dim=1)


# ----------------------------------------------------------------------------------------------- data
@dataclass
class _Data:
    """Per-pixel data of a batch, invalid pixels zeroed (their weight is 0)."""

    a: torch.Tensor  # (B, 3, N) planar
    b: torch.Tensor  # (B, 3, N) planar
    n: torch.Tensor  # (B, N)
    w: torch.Tensor  # (B, N) weights normalised to sum 1 over valid pixels (0 elsewhere)
    s: torch.Tensor  # (B, 1) scale: median |n| over valid pixels
    valid: torch.Tensor  # (B, N) bool
    count: torch.Tensor  # (B,) valid pixels


def valid_mask(n, g, xy, mask, weights) -> torch.Tensor:
    """Pixels usable by the solver: in the mask, finite inputs, weight > 0 (B, N) bool."""
    valid = torch.isfinite(n) & torch.isfinite(g).all(-1) & torch.isfinite(xy).all(-1)
    if mask is not None:
        valid &= mask.bool()
    if weights is not None:
        valid &= torch.isfinite(weights) & (weights > 0)
    return valid


def prepare(n, g, xy, weights, valid, scale_of) -> _Data:
    """Zero invalid pixels, normalise weights, compute the scale s = median of ``scale_of`` over valid pixels.

    Differentiable in n, g, xy, weights (invalid entries are replaced, so NaNs never reach a gradient).
    """
    zero = torch.zeros((), dtype=n.dtype, device=n.device)
    n = torch.where(valid, n, zero)
    g = torch.where(valid[..., None], g, zero)
    xy = torch.where(valid[..., None], xy, zero)
    w = torch.ones_like(n) if weights is None else weights
    w = torch.where(valid, w, zero)
    count = valid.sum(1)
    w = w / w.sum(1, keepdim=True).clamp(min=torch.finfo(n.dtype).tiny)
    # planar (B, 3, N): batched 3-vector products over N pixels are far faster as three fused multiply-adds
    # than as (N, 3) x (3,) matrix products on a CPU
    a, b = gradient_rows(g, xy, axis=1)
    mag = torch.where(valid, scale_of(n, g, a, b), torch.full_like(n, float("nan")))
    s = torch.nanmedian(mag, dim=1, keepdim=True).values
    s = torch.where(torch.isfinite(s), s, zero)
    return _Data(a=a, b=b, n=n, w=w, s=s, valid=valid, count=count)


# ----------------------------------------------------------------------------------------------- models
class PenaltyModel:
    """What a layer's model shares: its data, its penalty and the residual scale s (B, 1), 1 where s is 0.

    The solver's interface, which each model completes: ``z(V, Om)`` for K candidates at once, ``jac(cache)``
    the ambient Jacobian (B, 6, N) in (V, Omega), ``second(cache, coef)`` the ambient second-derivative term
    sum_n coef_n d^2 z_n / d(V, Omega)^2 (B, 6, 6), ``terms(z)`` the penalty.
    """

    sign_free = False

    def __init__(self, d: _Data, penalty: Penalty):
        self.d, self.phi = d, penalty
        self.positive = self.phi.nonnegative  # log f exists
        self.s = torch.where(d.s > 0, d.s, torch.ones_like(d.s))  # (B, 1)

    def terms(self, z):
        return self.phi.terms(z)

    def value(self, z):
        return self.phi.value(z)

    def objective(self, V, Om):
        """Weighted mean penalty (B,) at V, Om (B, 3); differentiable."""
        z, _ = self.z(V[:, None], Om[:, None])
        return (self.d.w * self.value(z[:, 0])).sum(1)

    @staticmethod
    def bilinear_second(cross):
        """The (B, 6, 6) second-derivative term of a z bilinear in (V, Omega) from its V-Omega block (B, 3, 3)
        (the V-V and Omega-Omega blocks vanish)."""
        S = torch.zeros(cross.shape[0], 6, 6, dtype=cross.dtype, device=cross.device)
        S[:, :3, 3:] = cross
        S[:, 3:, :3] = cross.transpose(1, 2)
        return S


class CheiralityModel(PenaltyModel):
    """z_i = -rho_i / s with rho = (a.V)(n - b.Omega); used by the LM solver and the implicit backward."""

    def z(self, V, Om):
        """z (B, K, N) at K candidates V, Om (B, K, 3), and intermediates (t = a.V, r = n - b.Omega)."""
        t = _dotk(self.d.a, V)
        r = self.d.n[:, None] - _dotk(self.d.b, Om)
        s = self.s[:, :, None]
        return -t * r / s, (t, r)

    def jac(self, cache):
        t, r = cache  # (B, N) at the current point
        return torch.cat([self.d.a * (-r / self.s)[:, None], self.d.b * (t / self.s)[:, None]], 1)

    def second(self, cache, coef):
        """z is bilinear: d^2 z / dV dOmega = a b^T / s."""
        return self.bilinear_second((self.d.a * (coef / self.s)[:, None]) @ self.d.b.transpose(1, 2))

    def orient(self, V, Om):
        """The sign of V is fixed by the objective itself."""
        return V

    def violations(self, V, Om):
        z, _ = self.z(V[:, None], Om[:, None])
        return (self.d.w * (z[:, 0] > 0).to(z.dtype)).sum(1)

    def translational_ratio(self, V, Om):
        """Weighted mean |n - b.Omega| / weighted mean |n|: ~0 under pure rotation."""
        _, (t, r) = self.z(V[:, None], Om[:, None])
        num = (self.d.w * r[:, 0].abs()).sum(1)
        den = (self.d.w * self.d.n.abs()).sum(1).clamp(min=torch.finfo(r.dtype).tiny)
        return num / den


def _dotk(p: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Dot products of planar rows p (B, 3, N) with K vectors v (B, K, 3): (B, K, N)."""
    return v @ p


# ----------------------------------------------------------------------------------------------- LM solver
def _damped_step(H, grad, lam, d):
    """LM steps -(H + lam I)^-1 grad (..., 5) in Jacobi-scaled coordinates (P / d, d = sqrt diag of the
    Gauss-Newton matrix), with the scaled H's eigenvalues clamped to >= 1e-6 of its largest: invariant to
    the units of V and Omega. Zero where the system is singular. H (..., 5, 5), grad and d (..., 5), lam (...)."""
    Hs = torch.nan_to_num(H / (d[..., :, None] * d[..., None, :]), nan=0.0, posinf=0.0, neginf=0.0).clamp(-1e8, 1e8)
    evals, evecs = torch.linalg.eigh(Hs)
    evals = evals.clamp(min=1e-6 * evals[..., -1:].clamp(min=torch.finfo(H.dtype).tiny)) + lam[..., None]
    step = -(evecs @ ((evecs.mT @ (grad / d)[..., None]) / evals[..., None]))[..., 0] / d
    return torch.where(torch.isfinite(step).all(-1, keepdim=True), step, 0 * step)


def _projector(E):
    """P (B, 6, 5) = blockdiag(E, I3): ambient (V, Omega) from tangent coordinates (theta, Omega)."""
    P = torch.zeros(E.shape[0], 6, 5, dtype=E.dtype, device=E.device)
    P[:, :3, :2] = E
    P[:, 3:, 2:] = torch.eye(3, dtype=E.dtype, device=E.device)
    return P


def solve_lm(model, V0, Om0, max_iter: int, tol: float, xtol: float):
    """Batched Levenberg-Marquardt on (tangent V, Omega) of ``model`` from (V0, Om0) (B, 3) each.

    Each iteration builds the exact Hessian (Gauss-Newton term, the bilinear cross term, the sphere's
    curvature) and tries two damped steps, evaluated together, keeping the better: Newton on f (fast far
    from the solution, where many pixels violate) and Newton on log f (near it, where f falls over many
    decades and log f behaves like a convex log-sum-exp; this step keeps moving into the feasible region
    instead of stopping on its boundary). Stops on a relative loss change <= ``tol``, a step (radians of V,
    rad/frame of Omega) <= ``xtol``, or a zero loss. Returns V (B, 3) unit, Omega (B, 3), loss (B,),
    iterations (B,), converged (B,) bool.

    The models' z is linear in V, so V . dz/dV = z: the sphere's curvature term g_V . V is sum_n w phi'(z) z.
    The loop is bound by the number of tensor operations (B and the 5x5 systems are small), hence the batched
    solves of both steps and the stacked selection of the better one.
    """
    B = V0.shape[0]
    dtype, dev = V0.dtype, V0.device
    V, Om = V0.clone(), Om0.clone()
    w = model.d.w
    z, cache = model.z(V[:, None], Om[:, None])
    state = torch.stack([z, *cache], 1)[:, :, 0]  # (B, 1 + C, N): z and the model's C intermediates, current point
    phi, dphi, curv = model.terms(state[:, 0])
    f = (w * phi).sum(1)
    active = torch.ones(B, dtype=torch.bool, device=dev)
    iters = torch.zeros(B, dtype=torch.long, device=dev)
    converged = torch.zeros(B, dtype=torch.bool, device=dev)
    f_floor = 1e-30 if dtype == torch.float64 else 1e-20
    use_log = model.positive  # log f needs f > 0
    K = 2 if use_log else 1
    lam = torch.full((B, K), 1.0, dtype=dtype, device=dev)
    sphere = torch.tensor([1.0, 1.0, 0.0, 0.0, 0.0], dtype=dtype, device=dev).diag()
    rows = torch.arange(B, device=dev)
    eps4 = 4 * torch.finfo(dtype).eps
    for _ in range(max_iter):
        E = tangent_basis(V)
        P = _projector(E)
        Pt = P.mT
        cache = state[:, 1:].unbind(1)
        J = model.jac(cache)  # (B, 6, N)
        wd = w * dphi
        HGN = Pt @ ((J * (w * curv)[:, None]) @ J.mT) @ P
        d = HGN.diagonal(dim1=1, dim2=2).clamp(min=0).sqrt()  # of the Gauss-Newton part
        curve = (wd * state[:, 0]).sum(1)  # g_V . V (z is linear in V); d^2 V / d theta^2 = -V on the sphere
        H = HGN + Pt @ model.second(cache, wd) @ P - curve[:, None, None] * sphere
        grad = (Pt @ (J @ wd[:, :, None]))[..., 0]
        dmax = d.amax(1, keepdim=True)
        d = torch.where(dmax > 0, torch.maximum(d, 1e-6 * dmax), torch.ones_like(d))
        if use_log:
            fe = (f + f_floor)[:, None]
            gl = grad / fe
            Hl = H / fe[..., None] - gl[:, :, None] * gl[:, None, :]
            steps = _damped_step(torch.stack([H, Hl], 1), torch.stack([grad, gl], 1), lam,
                                 torch.stack([d, d / fe.sqrt()], 1))  # (B, K, 5)
        else:
            steps = _damped_step(H[:, None], grad[:, None], lam, d[:, None])
        Vk = torch.nn.functional.normalize(V[:, None] + steps[..., :2] @ E.mT, dim=-1)
        Omk = Om[:, None] + steps[..., 2:]
        zk, cachek = model.z(Vk, Omk)  # (B, K, N)
        fk = (w[:, None] * model.value(zk)).sum(-1)  # (B, K)
        # a step that leaves f unchanged to rounding is still taken: f resolves the minimiser only to
        # ~sqrt(eps), the steps (and the implicit gradient) need better
        f_ok = f + eps4 * f.abs()
        lam = torch.where(fk <= f_ok[:, None], (lam / 3).clamp(min=1e-9), (lam * 10.0).clamp(max=1e12))
        k = fk.argmin(1)
        f_new = fk[rows, k]
        motion = torch.cat([Vk, Omk, steps], -1)[rows, k]  # (B, 11): V, Omega, step of the better step
        ok = active & (f_new <= f_ok)
        V = torch.where(ok[:, None], motion[:, :3], V)
        Om = torch.where(ok[:, None], motion[:, 3:6], Om)
        state = torch.where(ok[:, None, None], torch.stack([zk, *cachek], 2)[rows, k], state)
        phi, dphi, curv = model.terms(state[:, 0])
        step_norm = motion[:, 6:].norm(dim=1)
        small_gain = (f - f_new).abs() <= tol * f.abs() + f_floor
        f = torch.where(ok, f_new, f)
        iters += active.long()
        # near a minimum the gain is quadratic in the error: a small gain alone stops too early, and a
        # damped step's small gain says nothing at all
        newton = (lam[rows, k] <= 1e-2) & (step_norm <= 100 * xtol)
        done = active & ((small_gain & newton) | (step_norm <= xtol) | (f <= f_floor) | (lam.amin(1) > 1e8))
        converged |= done
        active &= ~done
        if not bool(active.any()):
            break
    return V, Om, f, iters, converged


def _where(sel, new, old):
    """Per-pair select (sel (B,) bool) between two tensors with batch first."""
    return torch.where(sel.view(-1, *[1] * (new.ndim - 1)), new, old)


# ----------------------------------------------------------------------------------------------- paper solver
def _lbfgs_block(m, V, Om, var, iters: int, clip: float) -> int:
    """Minimise m's objective over one block ``var`` (V or Om) with L-BFGS; returns iterations taken."""
    opt = torch.optim.LBFGS([var], lr=1, max_iter=iters, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-30, tolerance_change=1e-30)

    def closure():
        opt.zero_grad()
        loss = m.objective(torch.nn.functional.normalize(V, dim=1), Om).sum()
        loss.backward()
        torch.nn.utils.clip_grad_norm_([var], clip)
        return loss

    opt.step(closure)
    return int(opt.state[var].get("n_iter", 0))


def solve_paper(model, V0, Om0, max_iter: int = 300, inner_iter: int = 100, clip: float = 100.0):
    """The paper's solver, pair by pair: L-BFGS (strong Wolfe) alternating V and Omega blocks of up to
    ``inner_iter`` iterations, gradients clipped at ``clip``, stopping when the loss is in [0, 1e-20), when a
    round moves neither block, or after ``max_iter`` iterations in all (the negative-GELU loss is negative, so
    "below 1e-20" taken literally would stop it after the first block).

    V is optimised unconstrained and normalised inside the objective. Same returns as :func:`solve_lm`.
    """
    out = []
    full = model.d
    for i in range(V0.shape[0]):
        sub = _Data(**{k: getattr(full, k)[i : i + 1] for k in ("a", "b", "n", "w", "s", "valid", "count")})
        m = type(model)(sub, model.phi)
        V = V0[i : i + 1].clone().requires_grad_(True)
        Om = Om0[i : i + 1].clone().requires_grad_(True)
        total, conv = 0, False
        with torch.enable_grad():
            while total < max_iter and not conv:
                moved = 0
                for var in (V, Om):
                    k = _lbfgs_block(m, V, Om, var, min(inner_iter, max_iter - total), clip)
                    total, moved = total + k, moved + k
                    f = m.objective(torch.nn.functional.normalize(V, dim=1), Om).detach()
                    conv = 0 <= float(f) < 1e-20 or moved == 0  # GELU losses are negative: run on
                    if conv or total >= max_iter:
                        break
        out.append((torch.nn.functional.normalize(V.detach(), dim=1), Om.detach(), f.reshape(1), total, conv))
    V, Om, f, its, convs = zip(*out, strict=True)
    dev = V0.device
    return torch.cat(V), torch.cat(Om), torch.cat(f), torch.tensor(its, device=dev), torch.tensor(convs, device=dev)


# ----------------------------------------------------------------------------------------------- backward
class _ImplicitPose(torch.autograd.Function):
    """Identity on the solution (V*, Omega*); backward by implicit differentiation of grad_P f = 0."""

    @staticmethod
    def forward(ctx, V, Om, build, damping, keep, *data):
        ctx.build, ctx.damping = build, damping
        ctx.save_for_backward(V, Om, keep, *data)
        return V.clone(), Om.clone()

    @staticmethod
    def backward(ctx, gV, gOm):
        V, Om, keep, *data = ctx.saved_tensors
        needs = [ctx.needs_input_grad[5 + i] for i in range(len(data))]
        if not any(needs):
            return (None,) * (5 + len(data))
        with torch.enable_grad():
            data_ = [x.detach().requires_grad_(nd) for x, nd in zip(data, needs, strict=True)]
            model = ctx.build(*data_)
            E = tangent_basis(V)
            p = torch.zeros(V.shape[0], 5, dtype=V.dtype, device=V.device, requires_grad=True)
            f = model.objective(retract(V, E, p[:, :2]), Om + p[:, 2:]).sum()
            (gp,) = torch.autograd.grad(f, p, create_graph=True)
            H = torch.stack([torch.autograd.grad(gp[:, k].sum(), p, retain_graph=True)[0] for k in range(5)], 1)
            H = 0.5 * (H + H.transpose(1, 2)).detach()
            lam = ctx.damping * torch.diagonal(H, dim1=1, dim2=2).abs().mean(1).clamp(min=1e-300)
            H = H + lam[:, None, None] * torch.eye(5, dtype=H.dtype, device=H.device)
            rhs = torch.cat([(E.transpose(1, 2) @ gV.unsqueeze(-1)).squeeze(-1), gOm], 1)
            v = torch.linalg.solve(H, rhs.unsqueeze(-1)).squeeze(-1)
            v = torch.where(keep[:, None] & torch.isfinite(v), v, torch.zeros_like(v))
            inputs = [x for x, nd in zip(data_, needs, strict=True) if nd]
            grads = torch.autograd.grad(-(gp * v).sum(), inputs, allow_unused=True)
        it = iter(grads)
        out = [next(it) if nd else None for nd in needs]
        out = [None if (o is None) else torch.nan_to_num(o) for o in out]
        return (None, None, None, None, None, *out)


# ----------------------------------------------------------------------------------------------- entry
def _tolerances(dtype, o: LayerOptions):
    double = dtype == torch.float64
    return ((1e-10 if double else 1e-6) if o.tol is None else o.tol,
            (1e-12 if double else 1e-4) if o.xtol is None else o.xtol)


def _check_shapes(n, field, xy, V0, Omega0, mask, weights, field_name):
    if n.ndim != 2 or field.shape != (*n.shape, 2) or xy.shape != (*n.shape, 2):
        raise ValueError(f"expected n (B, N), {field_name} (B, N, 2), xy (B, N, 2); got "
                         f"{tuple(n.shape)}, {tuple(field.shape)}, {tuple(xy.shape)}")
    if V0.shape != (n.shape[0], 3) or Omega0.shape != (n.shape[0], 3):
        raise ValueError(f"expected V0, Omega0 (B, 3); got {tuple(V0.shape)}, {tuple(Omega0.shape)}")
    for name, t in (("mask", mask), ("weights", weights)):
        if t is not None and t.shape != n.shape:
            raise ValueError(f"expected {name} (B, N) like n; got {tuple(t.shape)}")


def _clean_starts(V0, Omega0, dtype):
    """(V0 unit, Omega0, bad_start (B,) bool) in ``dtype``, detached: a start with a non-finite entry or a zero
    V0 becomes (+z, 0) and is flagged."""
    V0, Om0 = V0.detach().to(dtype), Omega0.detach().to(dtype)
    v0norm = V0.norm(dim=1, keepdim=True)
    bad_start = ~(torch.isfinite(V0).all(1) & torch.isfinite(Om0).all(1) & (v0norm[:, 0] > 0))
    fallback_V = torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=V0.device).expand(V0.shape[0], 3)
    V0 = torch.where(bad_start[:, None], fallback_V, V0 / v0norm.clamp(min=torch.finfo(dtype).tiny))
    return V0, torch.where(bad_start[:, None], torch.zeros_like(Om0), Om0), bad_start


def solve_pose(build, inputs, valid, V0, Omega0, options: LayerOptions) -> PoseResult:
    """Shared forward of the cheirality and epipolar layers (see :func:`cheirality_pose`).

    ``build(*inputs, valid) -> model``; ``inputs`` are per-pixel tensors with batch first (None allowed),
    differentiable ones get implicit gradients.
    """
    o = options
    tol, xtol = _tolerances(inputs[0].dtype, o)
    method, max_iter, damping, sign_ratio = o.method, o.max_iter, o.damping, o.sign_ratio
    with torch.no_grad():
        model = build(*inputs, valid)
        count, scale = model.d.count, model.d.s[:, 0]
        V0, Om0, bad_start = _clean_starts(V0, Omega0, inputs[0].dtype)
        too_few = count < o.min_pixels
        no_motion = ~too_few & (scale <= o.no_motion_tol)
        trust = ~(too_few | no_motion)
        if not bool(trust.all()):
            valid = valid & trust[:, None]  # degenerate pairs: no pixels, so the solver leaves them at once
            model = build(*inputs, valid)
        if method == "lm":
            solver = lambda m, v, o: solve_lm(m, v, o, max_iter, tol, xtol)  # noqa: E731
        elif method == "paper":
            solver = solve_paper
        else:
            raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
        # rho is odd in V: pick the sign at the start; solve both only where the start cannot tell
        z_pm, _ = model.z(torch.stack([V0, -V0], 1), torch.stack([Om0, Om0], 1))
        f_pm = (model.d.w[:, None] * model.value(z_pm)).sum(-1).T  # (2, B)
        minus = (f_pm[1] < f_pm[0]) & (not model.sign_free)
        f_start = f_pm.min(0).values
        V, Om, f, iters, conv = solver(model, torch.where(minus[:, None], -V0, V0), Om0)
        ambiguous = trust & (f_pm.min(0).values > sign_ratio * f_pm.max(0).values)
        if bool(ambiguous.any()) and not model.sign_free:
            idx = ambiguous.nonzero()[:, 0]
            sub = build(*[None if x is None else x[idx] for x in inputs], valid[idx])
            Vb, Ob, fb, ib, cb = solver(sub, torch.where(minus[idx, None], V0[idx], -V0[idx]), Om0[idx])
            better = fb < f[idx]
            for full, part in ((V, Vb), (Om, Ob), (f, fb), (iters, ib + iters[idx]), (conv, cb)):
                full[idx] = _where(better, part, full[idx])
        V = model.orient(V, Om)
        sign = torch.where((V * V0).sum(1) < 0, -1, 1)
        viol = model.violations(V, Om)
        pure_rot = trust & (model.translational_ratio(V, Om) < o.pure_rotation_tol)
        finite = torch.isfinite(V).all(1) & torch.isfinite(Om).all(1) & torch.isfinite(f)
        keep = trust & finite & ~pure_rot  # pairs whose V is a solution (and that get gradients)
        V = torch.where(keep[:, None], V, V0)
        Om = torch.where((trust & finite)[:, None], Om, torch.where(no_motion[:, None], 0 * Om0, Om0))
        f = torch.where(trust & finite, f, torch.where(torch.isfinite(f_start), f_start, 0 * f_start))
        reliable = keep & ~bad_start & (viol <= o.max_violation) & (f <= f_start)
    present = [x is not None for x in inputs]
    tensors = [x for x in inputs if x is not None]
    if torch.is_grad_enabled() and any(x.requires_grad for x in tensors):
        def rebuild(*xs):
            it = iter(xs)
            return build(*[next(it) if p else None for p in present], valid)

        # degenerate pairs (V not determined by the data) get zero gradients
        V, Om = _ImplicitPose.apply(V, Om, rebuild, damping, keep, *tensors)
    return PoseResult(
        V=V, Omega=Om, loss=f, loss_start=f_start, violation_rate=viol, iterations=iters, converged=conv,
        sign=sign, valid_pixels=count, too_few_pixels=too_few, no_motion=no_motion, pure_rotation=pure_rot,
        bad_start=bad_start, reliable=reliable,
    )


def _abs_n(n, g, a, b):
    return n.abs()


CHEIRALITY_OPTIONS = LayerOptions()  # the layer's defaults: the hinge, Levenberg-Marquardt


def cheirality_pose(n: torch.Tensor, g: torch.Tensor, xy: torch.Tensor, V0: torch.Tensor, Omega0: torch.Tensor,
                    mask: torch.Tensor | None = None, weights: torch.Tensor | None = None,
                    options: LayerOptions = CHEIRALITY_OPTIONS) -> PoseResult:
    """Relative pose (unit V, Omega) from normal flow by the cheirality constraint, batched and differentiable.

    Args:
        n: (B, N) signed normal-flow magnitudes n = u.g, calibrated units per frame (pixels / focal length).
        g: (B, N, 2) unit image-gradient directions (of frame t).
        xy: (B, N, 2) calibrated coordinates ((u - cx) / fx, (v - cy) / fy) of the pixels in frame t.
        V0: (B, 3) start translation (any scale; only its direction is used), camera frame at t.
        Omega0: (B, 3) start rotation, rad/frame, camera frame at t.
        mask: (B, N) bool, pixels to use (for variable N per pair); non-finite pixels are dropped anyway.
        weights: (B, N) >= 0 per-pixel weights of the penalty terms; weight 0 leaves the solution unchanged.
        options: :class:`LayerOptions` (penalty, solver, tolerances, degeneracy thresholds).

    Returns:
        :class:`PoseResult`; ``V`` and ``Omega`` carry implicit gradients to n, weights, g and xy when those
        require grad.

    Examples:
        >>> import torch
        >>> from nfvo.geometry.motion import normal_flow_magnitude
        >>> gen = torch.Generator().manual_seed(0)
        >>> xy = torch.rand(1, 4000, 2, generator=gen, dtype=torch.float64) * 2 - 1
        >>> g = torch.nn.functional.normalize(torch.randn(1, 4000, 2, generator=gen, dtype=torch.float64), dim=-1)
        >>> inv_z = 1 / (1 + 19 * torch.rand(1, 4000, generator=gen, dtype=torch.float64))
        >>> V, Om = torch.tensor([0.1, 0.0, 1.0], dtype=torch.float64), torch.tensor([0.0, 0.01, 0.0], dtype=torch.float64)
        >>> n = normal_flow_magnitude(g, xy, inv_z, V, Om)
        >>> res = cheirality_pose(n, g, xy, torch.tensor([[0.0, 0.0, 1.0]]), torch.zeros(1, 3))
        >>> angle = torch.rad2deg(torch.arccos((res.V[0] @ V / V.norm()).clamp(max=1)))
        >>> bool(angle < 2.0), bool(res.reliable[0])
        (True, True)
    """
    if type(options.penalty) not in CHEIRALITY.values():
        raise ValueError(f"the cheirality layer takes a penalty of {tuple(CHEIRALITY)}, got {options.penalty!r}")
    _check_shapes(n, g, xy, V0, Omega0, mask, weights, "g")

    def build(n_, g_, xy_, w_, valid_):
        return CheiralityModel(prepare(n_, g_, xy_, w_, valid_, _abs_n), options.penalty)

    return solve_pose(build, (n, g, xy, weights), valid_mask(n, g, xy, mask, weights), V0, Omega0, options)
