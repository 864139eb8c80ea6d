"""Procedural 3-D scenes made of textured rectangles (planes and box faces), in a camera-like world frame.

World axes: x right, y down, z forward (the first camera's axes), metres; the ground is ``y = +height``.
Every scene is closed (a room, a corridor, or a sky box far away), so every ray hits a surface and depth is
finite everywhere. Objects are placed away from the camera path (``clearance``) so the camera never flies
through a surface.

Scene kinds: ``room``, ``corridor``, ``canyon`` (street between buildings, KITTI-like driving), ``clutter``
(boxes and free-floating planes, TartanAir/drone-like), ``desk`` (close objects on a table, TUM-like handheld).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nfvo.choices import SCENE_KINDS


@dataclass
class Scene:
    """F textured rectangles. Face k covers ``p0 + a e1 + b e2`` for a in [0, size[k,0]], b in [0, size[k,1]].

    normal = e1 x e2. One-sided faces (box sides) are skipped when the camera is behind them.
    Texture: texel (u, v) = (a, b) / texel[k] + offset[k] of tile ``tile[k]``; ``shade`` scales brightness.
    """

    kind: str
    p0: np.ndarray  # (F, 3)
    e1: np.ndarray  # (F, 3) unit
    e2: np.ndarray  # (F, 3) unit, orthogonal to e1
    size: np.ndarray  # (F, 2) metres
    one_sided: np.ndarray  # (F,) bool
    tile: np.ndarray  # (F,) int
    texel: np.ndarray  # (F,) metres per texel
    offset: np.ndarray  # (F, 2) texels
    shade: np.ndarray  # (F,) brightness factor
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.p0)

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.e1, self.e2)

    def corners(self) -> np.ndarray:
        """(F, 4, 3) corners in order p0, p0+a, p0+a+b, p0+b."""
        a = self.e1 * self.size[:, :1]
        b = self.e2 * self.size[:, 1:]
        return np.stack([self.p0, self.p0 + a, self.p0 + a + b, self.p0 + b], axis=1)


class _Builder:
    def __init__(self, rng: np.random.Generator, n_tiles: int):
        self.rng = rng
        self.n_tiles = n_tiles
        self.faces: list[tuple] = []

    def rect(self, p0, e1, e2, size, *, one_sided=False, tile=None, texel=None, shade=None):
        rng = self.rng
        tile = int(rng.integers(self.n_tiles)) if tile is None else tile
        texel = float(rng.uniform(0.004, 0.02)) if texel is None else texel
        shade = float(rng.uniform(0.6, 1.1)) if shade is None else shade
        self.faces.append((np.asarray(p0, float), np.asarray(e1, float), np.asarray(e2, float),
                           np.asarray(size, float), one_sided, tile, texel, rng.uniform(0, 256, 2), shade))

    def box(self, center, half, yaw=0.0, *, inward=False, texel=None, tile=None, shade_range=(0.55, 1.05)):
        """Six faces of a box rotated by ``yaw`` about the world y axis; outward normals unless ``inward``."""
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        center, half = np.asarray(center, float), np.asarray(half, float)
        tile = int(self.rng.integers(self.n_tiles)) if tile is None else tile
        for axis in range(3):
            for sign in (-1.0, 1.0):
                i, j = [a for a in range(3) if a != axis]
                e1, e2 = R[:, i], R[:, j]
                if np.dot(np.cross(e1, e2), sign * R[:, axis]) < 0:  # make e1 x e2 point outwards
                    i, j, e1, e2 = j, i, e2, e1
                if inward:
                    i, j, e1, e2 = j, i, e2, e1
                p0 = center + sign * half[axis] * R[:, axis] - half[i] * e1 - half[j] * e2
                shade = float(self.rng.uniform(*shade_range))
                self.rect(p0, e1, e2, (2 * half[i], 2 * half[j]), one_sided=True, tile=tile, texel=texel,
                          shade=shade)

    def scene(self, kind: str, **meta) -> Scene:
        cols = list(zip(*self.faces, strict=True))
        return Scene(kind, np.stack(cols[0]), np.stack(cols[1]), np.stack(cols[2]), np.stack(cols[3]),
                     np.array(cols[4], bool), np.array(cols[5], int), np.array(cols[6], float),
                     np.stack(cols[7]), np.array(cols[8], float), meta)


def _far_from_path(center, half, path: np.ndarray, clearance: float) -> bool:
    """True when the axis-aligned box (grown by ``clearance``) contains none of the path points (N, 3)."""
    d = np.abs(path - np.asarray(center)) - np.asarray(half)
    return bool((np.max(d, axis=1) > clearance).all())


def _place_boxes(b: _Builder, n: int, lo, hi, half_lo, half_hi, path, clearance, ground=None, tries=40):
    rng = b.rng
    for _ in range(n):
        for _ in range(tries):
            half = rng.uniform(half_lo, half_hi)
            center = rng.uniform(lo, hi)
            if ground is not None:
                center[1] = ground - half[1]
            yaw = float(rng.uniform(-0.6, 0.6))
            if _far_from_path(center, half * 1.5, path, clearance):
                b.box(center, half, yaw)
                break


def _room(b: _Builder, rng: np.random.Generator, path: np.ndarray, kind: str, focus) -> None:
    """A closed room with posters and doors on its walls and boxes on its floor; ``desk``: with a table of
    small objects under the path too."""
    lo, hi = path.min(0), path.max(0)
    mid = (lo + hi) / 2
    margin = rng.uniform([1.5, 0.0, 1.5], [3.5, 0.0, 3.5])
    floor = hi[1] + rng.uniform(1.0, 1.6) + (0.3 if kind == "desk" else 0.0)
    ceil = lo[1] - rng.uniform(0.8, 1.4)
    rlo = np.array([lo[0] - margin[0], ceil, lo[2] - margin[2]])
    rhi = np.array([hi[0] + margin[0], floor, hi[2] + margin[2]])
    b.box((rlo + rhi) / 2, (rhi - rlo) / 2, inward=True, texel=float(rng.uniform(0.005, 0.02)),
          shade_range=(0.7, 1.0))
    for _ in range(int(rng.integers(3, 8))):  # posters and doors flat on the walls
        wall = int(rng.integers(4))
        w, h = rng.uniform(0.4, 1.5), rng.uniform(0.4, 1.8)
        y = rng.uniform(ceil + 0.1, floor - h - 0.05)
        if wall < 2:
            x = rlo[0] + 0.01 if wall == 0 else rhi[0] - 0.01
            z = rng.uniform(rlo[2] + 0.1, rhi[2] - w - 0.1)
            b.rect((x, y, z), (0, 0, 1), (0, 1, 0), (w, h))
        else:
            z = rlo[2] + 0.01 if wall == 2 else rhi[2] - 0.01
            x = rng.uniform(rlo[0] + 0.1, rhi[0] - w - 0.1)
            b.rect((x, y, z), (1, 0, 0), (0, 1, 0), (w, h))
    if kind == "desk":
        # a table under the middle of the path with small close objects on it
        if focus is None:
            focus = np.array([mid[0], hi[1] + 0.45, hi[2] + 0.9])
        top = float(focus[1])
        thalf = np.array([rng.uniform(0.5, 0.9), 0.02, rng.uniform(0.4, 0.6)])
        tcenter = np.array([focus[0], top + 0.02, max(focus[2], hi[2] + thalf[2] + 0.1)])
        b.box(tcenter, thalf, tile=None, texel=0.002)
        for _ in range(int(rng.integers(5, 11))):
            half = rng.uniform([0.03, 0.02, 0.03], [0.15, 0.15, 0.12])
            c = tcenter + rng.uniform(-thalf * 0.85, thalf * 0.85)
            c[1] = top - half[1]
            if _far_from_path(c, half, path, 0.2):
                b.box(c, half, float(rng.uniform(-1, 1)), texel=float(rng.uniform(0.0008, 0.002)))
        _place_boxes(b, 4, rlo + 0.3, rhi - 0.3, [0.2, 0.3, 0.2], [0.6, 0.8, 0.6], path, 0.8, ground=floor)
    else:
        _place_boxes(b, int(rng.integers(3, 9)), rlo + 0.3, rhi - 0.3, [0.2, 0.2, 0.2], [0.8, 1.0, 0.8],
                     path, 0.6, ground=floor)


def _corridor(b: _Builder, rng: np.random.Generator, path: np.ndarray, kind: str, focus) -> None:
    """A long corridor with doors and boards on both walls."""
    lo, hi = path.min(0), path.max(0)
    mid = (lo + hi) / 2
    width, height = rng.uniform(1.8, 3.2), rng.uniform(2.4, 3.2)
    floor = hi[1] + rng.uniform(1.0, 1.5)
    rlo = np.array([min(lo[0], mid[0] - width / 2) - 0.3, floor - height, lo[2] - 3.0])
    rhi = np.array([max(hi[0], mid[0] + width / 2) + 0.3, floor, hi[2] + rng.uniform(3.0, 12.0)])
    rlo[1] = min(rlo[1], lo[1] - 0.5)
    b.box((rlo + rhi) / 2, (rhi - rlo) / 2, inward=True, texel=float(rng.uniform(0.005, 0.015)))
    z = rlo[2] + rng.uniform(0.5, 2.0)
    while z < rhi[2] - 1.5:  # doors and boards alternating on both walls
        side = int(rng.integers(2))
        w, h = rng.uniform(0.8, 1.2), rng.uniform(1.6, 2.1)
        x = rlo[0] + 0.01 if side == 0 else rhi[0] - 0.01
        b.rect((x, floor - h, z), (0, 0, 1), (0, 1, 0), (w, h))
        z += w + rng.uniform(0.8, 3.0)
    _place_boxes(b, int(rng.integers(2, 6)), rlo + 0.2, rhi - 0.2, [0.15, 0.2, 0.15], [0.4, 0.6, 0.4],
                 path, 0.5, ground=floor)


def _canyon(b: _Builder, rng: np.random.Generator, path: np.ndarray, kind: str, focus) -> None:
    """A street between buildings with parked cars by the kerbs, under a far sky box (KITTI-like driving)."""
    lo, hi = path.min(0), path.max(0)
    mid = (lo + hi) / 2
    ground = hi[1] + rng.uniform(1.4, 1.8)
    z0, z1 = lo[2] - 20.0, hi[2] + 120.0
    road = rng.uniform(4.0, 7.0)
    b.rect((mid[0] - 60.0, ground, z0), (1, 0, 0), (0, 0, 1), (120.0, z1 - z0), texel=0.02)
    for side in (-1.0, 1.0):
        z = z0
        while z < z1:
            depth = rng.uniform(6.0, 25.0)
            half = np.array([rng.uniform(3.0, 8.0), rng.uniform(4.0, 20.0), depth / 2])
            x = mid[0] + side * (road + rng.uniform(1.0, 4.0) + half[0])
            b.box((x, ground - half[1], z + half[2]), half, texel=float(rng.uniform(0.01, 0.04)))
            z += depth + rng.uniform(0.0, 4.0)
        z = z0 + rng.uniform(0, 10)
        while z < z1:  # parked cars by the kerb
            half = np.array([0.9, 0.75, 2.2])
            x = mid[0] + side * (road - 1.0)
            if _far_from_path((x, ground - half[1], z), half, path, 1.0):
                b.box((x, ground - half[1], z), half, float(rng.uniform(-0.1, 0.1)), texel=0.005)
            z += rng.uniform(6.0, 20.0)
    sky = np.array([300.0, 150.0, 300.0])
    b.box((mid[0], ground - sky[1] + 0.5, (z0 + z1) / 2), sky + [0, 0, (z1 - z0) / 2], inward=True,
          texel=0.8, shade_range=(0.9, 1.1))


def _clutter(b: _Builder, rng: np.random.Generator, path: np.ndarray, kind: str, focus) -> None:
    """A hangar full of boxes and slanted boards."""
    lo, hi = path.min(0), path.max(0)
    margin = rng.uniform(4.0, 10.0, 3)
    floor = hi[1] + rng.uniform(1.5, 4.0)
    rlo = np.array([lo[0] - margin[0], lo[1] - margin[1], lo[2] - margin[2]])
    rhi = np.array([hi[0] + margin[0], floor, hi[2] + margin[2]])
    b.box((rlo + rhi) / 2, (rhi - rlo) / 2, inward=True, texel=float(rng.uniform(0.01, 0.04)))
    vol = np.prod(rhi - rlo)
    n_boxes = int(np.clip(vol / 40.0, 8, 40))
    _place_boxes(b, n_boxes, rlo, rhi, [0.3, 0.3, 0.3], [2.0, 2.5, 2.0], path, 1.0, ground=None)
    _place_boxes(b, n_boxes // 2, rlo, rhi, [0.3, 0.5, 0.3], [1.5, 2.0, 1.5], path, 1.0, ground=floor)
    for _ in range(n_boxes // 2):
        for _ in range(20):
            c = rng.uniform(rlo, rhi)
            axes = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            size = rng.uniform(0.5, 3.0, 2)
            p0 = c - axes[:, 0] * size[0] / 2 - axes[:, 1] * size[1] / 2
            if np.min(np.linalg.norm(path - c, axis=1)) > 1.2 + size.max():
                b.rect(p0, axes[:, 0], axes[:, 1], size)
                break


_KINDS = {"room": _room, "desk": _room, "corridor": _corridor, "canyon": _canyon, "clutter": _clutter}


def make_scene(kind: str, path: np.ndarray, rng: np.random.Generator, n_tiles: int,
               focus: np.ndarray | None = None) -> Scene:
    """A scene of ``kind`` around the camera positions ``path`` (N, 3), world frame, metres.

    ``focus``: a point the camera looks at (the desk goes there); default below and ahead of the path.
    """
    if kind not in SCENE_KINDS:
        raise ValueError(f"unknown scene kind {kind!r}; choose from {', '.join(SCENE_KINDS)}")
    b = _Builder(rng, n_tiles)
    _KINDS[kind](b, rng, path, kind, focus)
    return b.scene(kind)
