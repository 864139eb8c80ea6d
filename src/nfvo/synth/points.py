"""Random pixel sets with exact instantaneous motion: the closed-form test problem of the pose layers.

Not a rendered scene: pixels at random calibrated positions in a 90 degree field of view, depths 1-20 m and
random unit gradient directions, moved by a random pose; optical flow from the motion field and normal flow
n = g.u exactly (``nfvo.geometry.motion``). Uses torch (imported here, not by ``nfvo.synth``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from nfvo.geometry.motion import motion_field


@dataclass
class MotionProblem:
    """B pairs of N pixels, float64. Calibrated units; poses in the camera frame at t.

    Attributes:
        xy: (B, N, 2) calibrated coordinates. g: (B, N, 2) unit gradient directions. inv_z: (B, N) 1/depth, 1/m.
        V: (B, 3) unit translation direction (the camera moves ``speed`` metres along it). Omega: (B, 3) rad/frame.
        flow: (B, N, 2) optical flow, calibrated units. n: (B, N) signed normal-flow magnitude g.flow.
        V0, Omega0: (B, 3) a start ``start_deg`` off in direction and 0.02 x start (rad) off in rotation.
    """

    xy: torch.Tensor
    g: torch.Tensor
    inv_z: torch.Tensor
    V: torch.Tensor
    Omega: torch.Tensor
    flow: torch.Tensor
    n: torch.Tensor
    V0: torch.Tensor
    Omega0: torch.Tensor


def random_motion_problem(B: int, N: int, *, start_deg: float = 5.0, noise: float = 0.0, noise_on: str = "normal",
                          speed: float = 0.5, seed: int = 0) -> MotionProblem:
    """A :class:`MotionProblem` with uniform noise U(-noise, noise) x magnitude on the normal flow
    (``noise_on="normal"``: n += e|n|) or on the optical flow along g (``"flow"``: u += e|u| g; n is then the
    exact normal flow). Omega ~ N(0, 0.02 rad) per axis; ``speed = 0`` gives a pure rotation."""
    if noise_on not in ("normal", "flow"):
        raise ValueError(f"noise_on must be 'normal' or 'flow', not {noise_on!r}")
    gen = torch.Generator().manual_seed(seed)
    f64 = dict(generator=gen, dtype=torch.float64)
    normalize = torch.nn.functional.normalize
    xy = torch.rand(B, N, 2, **f64) * 2 - 1
    g = normalize(torch.randn(B, N, 2, **f64), dim=-1)
    inv_z = 1 / (1 + 19 * torch.rand(B, N, **f64))
    V = normalize(torch.randn(B, 3, **f64), dim=1)
    Om = 0.02 * torch.randn(B, 3, **f64)
    u = torch.stack([motion_field(xy[i], inv_z[i], speed * V[i], Om[i]) for i in range(B)])
    n = (g * u).sum(-1)
    e = noise * (2 * torch.rand(B, N, **f64) - 1)
    if noise_on == "normal":
        n = n + e * n.abs()
    else:
        u = u + (e * u.norm(dim=-1))[..., None] * g
    axis = normalize(torch.linalg.cross(V, torch.randn(B, 3, **f64)), dim=1)
    a = math.radians(start_deg)
    V0 = V * math.cos(a) + torch.linalg.cross(axis, V) * math.sin(a)
    Om0 = Om + normalize(torch.randn(B, 3, **f64), dim=1) * 0.02 * a
    return MotionProblem(xy, g, inv_z, V, Om, u, n, V0, Om0)
