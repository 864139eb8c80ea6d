"""Smooth random camera trajectories by motion profile, with pure-rotation and near-static stretches.

Poses are camera-to-world ``T_wc`` (N, 4, 4), metres, in the scenes' camera-like world frame (x right, y down,
z forward). ``speed`` is the mean translation in metres per frame while moving; ``rot_rate`` the typical
rotation rate in degrees per frame. The path is a smooth random curve re-parameterised by arc length, so the
speed is exactly what the envelope asks for: 0 in a pure-rotation stretch, a few per cent in a near-static one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from nfvo.choices import PROFILES, SPEED_PROFILES

HANDHELD_TARGET = np.array([0.0, 0.45, 1.2])  # the handheld camera looks down at a desk about 1 m ahead


@dataclass(frozen=True)
class ProfileDefaults:
    speed: float  # metres/frame
    rot_rate: float  # degrees/frame
    fps: float
    scene: str


DEFAULTS = {
    "driving": ProfileDefaults(0.8, 0.4, 10.0, "canyon"),
    "handheld": ProfileDefaults(0.008, 0.6, 30.0, "desk"),
    "drone": ProfileDefaults(0.15, 1.0, 10.0, "clutter"),
}


@dataclass
class CameraPath:
    poses: np.ndarray  # (N, 4, 4) T_wc
    fps: float
    profile: str
    segments: list  # (start, end, kind) with kind in moving / rotation / static
    focus: np.ndarray | None = None  # a world point the camera keeps looking at (handheld), for the scene

    @property
    def timestamps(self) -> np.ndarray:
        return np.arange(len(self.poses)) / self.fps


def _smooth(rng: np.random.Generator, t: np.ndarray, periods: tuple[float, float], k: int = 4) -> np.ndarray:
    """Sum of ``k`` random sinusoids with periods in ``periods`` (same units as t), unit RMS rate of change."""
    w = 2 * np.pi / rng.uniform(*periods, k)
    a = rng.normal(size=k)
    phi = rng.uniform(0, 2 * np.pi, k)
    rate_rms = np.sqrt(np.sum((a * w) ** 2) / 2)
    return (a[None] * np.sin(w[None] * t[:, None] + phi[None])).sum(1) / rate_rms


def _envelopes(rng, n: int, stretches: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Per-frame translation and rotation scales, and a pan rate used in pure-rotation stretches."""
    trans, rot, pan = np.ones(n), np.ones(n), np.zeros(n)
    segments = []
    i = 0
    while i < n:
        kind = "moving"
        length = int(rng.integers(20, 60))
        if stretches and i > 0:
            kind = rng.choice(["moving", "moving", "rotation", "static"])
            length = int(rng.integers(8, 25)) if kind != "moving" else length
        j = min(n, i + length)
        if kind == "rotation":
            trans[i:j] = 0.0
            pan[i:j] = rng.choice([-1.0, 1.0])
        elif kind == "static":
            trans[i:j] = 0.02
            rot[i:j] = 0.02
        segments.append((i, j, str(kind)))
        i = j
    # soften the switches over a few frames so velocities stay continuous
    kernel = np.hanning(7)[1:-1]
    kernel /= kernel.sum()
    soft = [np.convolve(np.pad(e, 2, mode="edge"), kernel, mode="valid") for e in (trans, rot, pan)]
    return soft[0], soft[1], soft[2], segments


def stop_and_go(rng, n: int) -> np.ndarray:
    """A per-frame speed factor (n,) that drives, stops and changes speed tenfold: smooth steps between random
    targets in [0.1, 1] of 12-30 frames each, always including a full stop, the slowest (0.1) and the fastest
    (1.0) speed after the first few frames."""
    targets = [1.0, 0.1, 0.0]
    while len(targets) < max(4, n // 15):
        targets.append(float(rng.uniform(0.1, 1.0)))
    order = [0, *(1 + rng.permutation(len(targets) - 1))]
    factor = np.zeros(n)
    i = 0
    for k in order * (1 + n // (12 * len(targets))):
        length = int(rng.integers(12, 31))
        factor[i : i + length] = targets[k]
        i += length
        if i >= n:
            break
    kernel = np.hanning(11)[1:-1]  # accelerations over ~8 frames
    return np.convolve(np.pad(factor, 4, mode="edge"), kernel / kernel.sum(), mode="valid")[:n]


def _curve(profile: str, rng, sigma: np.ndarray) -> np.ndarray:
    """A smooth curve (M, 3) sampled at parameter ``sigma`` (roughly metres)."""
    if profile == "driving":
        x = 1.2 * np.tanh(0.05 * _smooth(rng, sigma, (60, 200)))
        y = 0.02 * np.tanh(_smooth(rng, sigma, (5, 20)))
        return np.stack([x, y, sigma], 1)
    if profile == "handheld":
        return np.stack([0.3 * np.tanh(3.0 * _smooth(rng, sigma, (1.0, 3.0))),
                         0.15 * np.tanh(3.0 * _smooth(rng, sigma, (1.0, 3.0))),
                         0.2 * np.tanh(3.0 * _smooth(rng, sigma, (1.0, 3.0)))], 1)
    # drone: a wandering 3-D curve, mostly forward
    return np.stack([4.0 * np.tanh(_smooth(rng, sigma, (10, 40)) * 0.2),
                     1.0 * np.tanh(_smooth(rng, sigma, (10, 40)) * 0.2),
                     sigma + 3.0 * np.tanh(_smooth(rng, sigma, (10, 40)) * 0.2)], 1)


def make_path(profile: str, n_frames: int, seed: int | np.random.Generator, *, speed: float | None = None,
              rot_rate: float | None = None, stretches: bool = True, speed_profile: str = "constant") -> CameraPath:
    """A random smooth trajectory of ``n_frames`` camera-to-world poses for ``profile``.

    Args:
        profile: ``driving`` (forward along +z, yaw following the road), ``handheld`` (small wobbles, looking at a
            point ~1 m ahead), ``drone`` (3-D wandering, heading along the velocity).
        speed: metres/frame while moving (profile default if None).
        rot_rate: degrees/frame of the rotational jitter (profile default if None).
        stretches: include pure-rotation and near-static stretches.
        speed_profile: ``constant`` (the speed of the profile while moving) or ``stop-and-go`` (the moving
            speed scaled by :func:`stop_and_go`: stops, and changes of 10x within the sequence).
    """
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; choose from {', '.join(PROFILES)}")
    if speed_profile not in SPEED_PROFILES:
        raise ValueError(f"unknown speed profile {speed_profile!r}; choose from {', '.join(SPEED_PROFILES)}")
    d = DEFAULTS[profile]
    speed = d.speed if speed is None else float(speed)
    rot_rate = np.radians(d.rot_rate if rot_rate is None else float(rot_rate))
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng([int(seed), 0xCA])
    n = int(n_frames)
    trans, rot, pan, segments = _envelopes(rng, n, stretches)
    if speed_profile == "stop-and-go":
        trans = trans * stop_and_go(np.random.default_rng([int(rng.integers(2**62)), 0x5A]), n)
    # arc length travelled at each frame, then the curve re-parameterised by arc length
    s = np.concatenate([[0.0], np.cumsum(speed * trans[:-1])])
    curve_seed = int(rng.integers(2**63))
    extent = max(s[-1], speed) * 1.5 + 1.0
    while True:  # a curve parameter range long enough to hold the whole arc length
        sigma = np.linspace(0.0, extent, 4096 if extent < 200 else int(extent * 20))
        curve = _curve(profile, np.random.default_rng(curve_seed), sigma)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
        if arc[-1] >= s[-1] * 1.05:
            break
        extent *= 2.0
    pos = np.stack([np.interp(s, arc, curve[:, k]) for k in range(3)], 1)
    pos -= pos[0]
    tangent = np.stack([np.interp(s, arc, np.gradient(curve[:, k], sigma)) for k in range(3)], 1)
    # rotational jitter as a function of accumulated "rotation time", so the rate follows the envelope
    rho = np.concatenate([[0.0], np.cumsum(rot[:-1])])
    amp = {"driving": (0.4, 0.15, 0.1), "handheld": (1.0, 1.0, 0.5), "drone": (1.0, 0.6, 0.4)}[profile]
    jitter = np.stack([a * _smooth(rng, rho, (15, 60)) for a in amp], 1) * rot_rate / 2.0
    pan_angle = np.concatenate([[0.0], np.cumsum(pan[:-1])]) * rot_rate * 1.5
    if profile == "handheld":
        fwd = HANDHELD_TARGET[None] - pos
    else:
        fwd = tangent.copy()
        fwd[:, 1] *= 0.3  # keep the horizon roughly level
    yaw = np.arctan2(fwd[:, 0], fwd[:, 2]) + pan_angle
    pitch = -np.arctan2(fwd[:, 1], np.hypot(fwd[:, 0], fwd[:, 2]))
    yaw = np.unwrap(yaw)
    # camera axes: yaw about world y (down), pitch about camera x, roll about camera z
    R = (Rotation.from_euler("y", (yaw + jitter[:, 0])[:, None]) * Rotation.from_euler("x", (pitch + jitter[:, 1])[:, None])
         * Rotation.from_euler("z", jitter[:, 2:3])).as_matrix()
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = pos
    return CameraPath(poses, d.fps, profile, segments, HANDHELD_TARGET if profile == "handheld" else None)
