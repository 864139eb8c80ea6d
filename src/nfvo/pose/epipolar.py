"""The epipolar counterpart of the cheirality layer: relative pose from optical flow.

The instantaneous (differential) epipolar constraint: the derotated flow u - B(x) Omega is parallel to the
translational field A(x) V, so their 2-D cross product

    e(V, Omega) = (u - B Omega) x (A V)

vanishes at every pixel whatever the depth. The layer minimises the weighted mean of a penalty of e / s
(s = median |u|) over unit V and Omega with the same batched Levenberg-Marquardt solver, diagnostics and
implicit backward as :mod:`nfvo.pose.cheirality` (the paper's BiLevelOpt comparison, on optical flow).
e is even in V, so the sign of V is taken afterwards from cheirality of the flow: (A V).(u - B Omega) > 0 on
the weighted majority of pixels.
"""

from __future__ import annotations

import torch

from nfvo.pose.cheirality import (
    LayerOptions,
    PenaltyModel,
    PoseResult,
    _check_shapes,
    _Data,
    _dotk,
    solve_pose,
    valid_mask,
)
from nfvo.pose.penalties import EPIPOLAR, L2

EPIPOLAR_OPTIONS = LayerOptions(penalty=L2())  # the epipolar layer's default: least squares


def _prepare_flow(flow, xy, weights, valid) -> _Data:
    """Planar rows of A (ax, ay) and B (bx, by) at the valid pixels, flow, weights and s = median |u|.

    Stored in a :class:`_Data`: a = (ax, ay) stacked (B, 6, N), b = (bx, by) stacked (B, 6, N), n = flow
    (B, 2, N) planar.
    """
    zero = torch.zeros((), dtype=flow.dtype, device=flow.device)
    flow = torch.where(valid[..., None], flow, zero)
    xy = torch.where(valid[..., None], xy, zero)
    w = torch.ones_like(flow[..., 0]) if weights is None else weights
    w = torch.where(valid, w, zero)
    w = w / w.sum(1, keepdim=True).clamp(min=torch.finfo(flow.dtype).tiny)
    x, y = xy[..., 0], xy[..., 1]
    one, nil = torch.ones_like(x), torch.zeros_like(x)
    a = torch.stack([-one, nil, x, nil, -one, y], 1)
    b = torch.stack([x * y, -(x * x + 1), y, y * y + 1, -x * y, -x], 1)
    mag = torch.where(valid, flow.norm(dim=-1), torch.full_like(x, float("nan")))
    s = torch.nanmedian(mag, dim=1, keepdim=True).values
    s = torch.where(torch.isfinite(s), s, zero)
    return _Data(a=a, b=b, n=flow.transpose(1, 2), w=w, s=s, valid=valid, count=valid.sum(1))


class EpipolarModel(PenaltyModel):
    """z_i = e_i / s with e = (u - B Omega) x (A V); same interface as CheiralityModel."""

    sign_free = True

    def _parts(self, V, Om):
        """m = A V and d = u - B Omega, components (B, K, N) each, for K candidates V, Om (B, K, 3)."""
        a, b, u = self.d.a, self.d.b, self.d.n
        mx, my = _dotk(a[:, :3], V), _dotk(a[:, 3:], V)
        dx, dy = u[:, None, 0] - _dotk(b[:, :3], Om), u[:, None, 1] - _dotk(b[:, 3:], Om)
        return mx, my, dx, dy

    def z(self, V, Om):
        mx, my, dx, dy = self._parts(V, Om)
        return (dx * my - dy * mx) / self.s[:, :, None], (mx, my, dx, dy)

    def jac(self, cache):
        mx, my, dx, dy = (c / self.s for c in cache)
        a, b = self.d.a, self.d.b
        dV = a[:, 3:] * dx[:, None] - a[:, :3] * dy[:, None]
        dO = b[:, 3:] * mx[:, None] - b[:, :3] * my[:, None]
        return torch.cat([dV, dO], 1)

    def second(self, cache, coef):
        """d^2 e / dV dOmega = -a_y b_x^T + a_x b_y^T (e is bilinear)."""
        a, b = self.d.a, self.d.b
        c = (coef / self.s)[:, None]
        return self.bilinear_second((a[:, :3] * c) @ b[:, 3:].transpose(1, 2)
                                    - (a[:, 3:] * c) @ b[:, :3].transpose(1, 2))

    def _cheirality(self, V, Om):
        mx, my, dx, dy = self._parts(V[:, None], Om[:, None])
        return (mx * dx + my * dy)[:, 0]

    def orient(self, V, Om):
        """Flip V where the weighted majority of pixels would see negative depth."""
        vote = (self.d.w * torch.sign(self._cheirality(V, Om))).sum(1)
        return torch.where((vote < 0)[:, None], -V, V)

    def violations(self, V, Om):
        return (self.d.w * (self._cheirality(V, Om) < 0).to(V.dtype)).sum(1)

    def translational_ratio(self, V, Om):
        _, _, dx, dy = self._parts(V[:, None], Om[:, None])
        u = self.d.n
        num = (self.d.w * torch.sqrt(dx * dx + dy * dy)[:, 0]).sum(1)
        den = (self.d.w * torch.sqrt(u[:, 0] ** 2 + u[:, 1] ** 2)).sum(1).clamp(min=torch.finfo(V.dtype).tiny)
        return num / den


def epipolar_pose(flow: torch.Tensor, xy: torch.Tensor, V0: torch.Tensor, Omega0: torch.Tensor,
                  mask: torch.Tensor | None = None, weights: torch.Tensor | None = None,
                  options: LayerOptions = EPIPOLAR_OPTIONS) -> PoseResult:
    """Relative pose (unit V, Omega) from optical flow by the differential epipolar constraint.

    Args:
        flow: (B, N, 2) optical flow at the pixels, calibrated units per frame (pixels / focal length).
        xy: (B, N, 2) calibrated coordinates of the pixels in frame t.
        V0, Omega0: (B, 3) start (V any scale; Omega rad/frame), camera frame at t.
        mask, weights: (B, N) as in :func:`nfvo.pose.cheirality_pose`.
        options: :class:`nfvo.pose.cheirality.LayerOptions`; the penalty ``L2()`` (default) or ``Cauchy(tau)``
            (robust, scale ``tau`` in units of s = median |u|).

    Returns:
        :class:`nfvo.pose.cheirality.PoseResult`; differentiable (implicit backward) in flow, weights, xy.
    """
    if type(options.penalty) not in EPIPOLAR.values():
        raise ValueError(f"the epipolar layer takes a penalty of {tuple(EPIPOLAR)}, got {options.penalty!r}")
    _check_shapes(flow[..., 0], flow, xy, V0, Omega0, mask, weights, "flow")

    def build(flow_, xy_, w_, valid_):
        return EpipolarModel(_prepare_flow(flow_, xy_, w_, valid_), options.penalty)

    valid = valid_mask(flow[..., 0] + flow[..., 1], flow, xy, mask, weights)
    return solve_pose(build, (flow, xy, weights), valid, V0, Omega0, options)
