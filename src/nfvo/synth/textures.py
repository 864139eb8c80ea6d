"""Periodic grey texture tiles with real-image statistics, and the mip-mapped atlas the renderer samples.

Kinds: multi-scale (1/f) noise, step edges, bricks, text-like strokes, smooth shading and, when the caller
names a folder of real images, crops of real frames. Every tile is periodic (real crops are mirrored 2x2) so
surfaces can repeat them without seams. A bank is deterministic given its seed and the real images it was given
(none unless asked: nothing here looks for data on its own); ``TextureBank.sources`` records which.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfvo.errors import InputError

TILE = 256  # texels per tile side
PAD = 16  # wrapped border around each tile in the atlas: bilinear taps at mip level 4 stay inside
LEVELS = 5  # mip levels 0..4
PROCEDURAL_KINDS = ("noise", "edges", "bricks", "strokes", "shading")
TARTANAIR_TRAIN_FRAMES = 80  # frames 0-79 of P000 are the training split; 80-99 are never used here


def _fractal_noise(rng: np.random.Generator, beta: float, cutoff: float = 0.35) -> np.ndarray:
    """Periodic noise with power spectrum ~ 1/f^beta, band-limited at ``cutoff`` cycles/texel; zero mean, unit std."""
    f = np.fft.fftfreq(TILE)
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    amp = np.where(fr > 0, np.maximum(fr, 1.0 / TILE) ** (-beta / 2.0), 0.0) * (fr < cutoff)
    spec = amp * np.exp(2j * np.pi * rng.random((TILE, TILE)))
    out = np.real(np.fft.ifft2(spec))
    return (out - out.mean()) / max(out.std(), 1e-9)


def _wrapped(draw) -> None:
    """Call ``draw(dx, dy)`` for the 9 periodic copies so shapes crossing a tile border wrap around."""
    for dy in (-TILE, 0, TILE):
        for dx in (-TILE, 0, TILE):
            draw(dx, dy)


def _edges(rng: np.random.Generator) -> np.ndarray:
    import cv2

    img = np.full((TILE, TILE), rng.uniform(60, 200), np.float32)
    for _ in range(int(rng.integers(6, 18))):
        n = int(rng.integers(3, 7))
        c = rng.uniform(0, TILE, 2)
        r = rng.uniform(10, 70)
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        pts = c + r * np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(0.5, 1.0, (n, 1))
        val = float(rng.uniform(20, 235))

        def draw(dx, dy, pts=pts, val=val):
            cv2.fillPoly(img, [np.round((pts + [dx, dy]) * 16).astype(np.int32)], val, cv2.LINE_AA, 4)

        _wrapped(draw)
    return img + 6.0 * _fractal_noise(rng, 2.0).astype(np.float32)


def _bricks(rng: np.random.Generator) -> np.ndarray:
    rows = int(rng.choice([4, 8, 16]))
    cols = rows // 2 if rows > 4 else 2
    bh, bw = TILE // rows, TILE // cols
    mortar = float(rng.uniform(1.5, 4.0))
    v, u = np.mgrid[0:TILE, 0:TILE].astype(np.float32)
    row = (v // bh).astype(int)
    uu = (u + (row % 2) * bw / 2.0) % TILE
    col = (uu // bw).astype(int)
    brick_val = rng.uniform(70, 190, (rows, cols + 1)).astype(np.float32)
    img = brick_val[row, col % cols]
    dist = np.minimum(np.minimum(v % bh, bh - v % bh), np.minimum(uu % bw, bw - uu % bw))
    img = np.where(dist < mortar, float(rng.uniform(150, 230)), img)
    return img + 10.0 * _fractal_noise(rng, 1.5).astype(np.float32)


def _strokes(rng: np.random.Generator) -> np.ndarray:
    import cv2

    bg = float(rng.uniform(150, 235))
    img = np.full((TILE, TILE), bg, np.float32)
    ink = float(rng.uniform(10, 90))
    line_h = int(rng.integers(12, 28))
    for y0 in range(line_h // 2, TILE, line_h):
        x = float(rng.uniform(0, 20))
        while x < TILE:
            n = int(rng.integers(2, 5))
            pts = np.array([x, y0], np.float32) + rng.uniform([0, -line_h / 3], [line_h * 0.6, line_h / 3], (n, 2))
            thick = int(rng.integers(1, 3))

            def draw(dx, dy, pts=pts, thick=thick):
                cv2.polylines(img, [np.round((pts + [dx, dy]) * 16).astype(np.int32)], False, ink, thick,
                              cv2.LINE_AA, 4)

            _wrapped(draw)
            x += float(rng.uniform(line_h * 0.4, line_h * 1.2))
    return img + 4.0 * _fractal_noise(rng, 2.0).astype(np.float32)


def _procedural(kind: str, rng: np.random.Generator) -> np.ndarray:
    if kind == "noise":
        base = _fractal_noise(rng, float(rng.uniform(1.6, 2.6)))
        img = 128.0 + float(rng.uniform(25, 50)) * base
    elif kind == "shading":
        img = 128.0 + 45.0 * _fractal_noise(rng, 4.0, cutoff=0.05) + 3.0 * _fractal_noise(rng, 1.8)
    elif kind == "edges":
        img = _edges(rng)
    elif kind == "bricks":
        img = _bricks(rng)
    elif kind == "strokes":
        img = _strokes(rng)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    return np.asarray(img, np.float32)


def real_image_paths(data_dir: str | Path | None) -> list[Path]:
    """Real frames allowed as texture sources under ``data_dir``, sorted; [] when None.

    A folder laid out like the project's real test data gives its training frames only: TartanAir P000 frames
    0-79 (80-99 are the validation split), all KITTI ``s1`` and EuRoC ``micro`` frames. Any other folder gives
    the PNG/JPEG images directly in it.

    Raises:
        InputError: ``data_dir`` is given but holds no such image (textures asked for are never silently
            procedural).
    """
    if data_dir is None:
        return []
    root = Path(data_dir)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder to take textures from; check `textures`")
    paths = [root / "tartanair" / "P000" / "image_left" / f"{i:06d}_left.png" for i in range(TARTANAIR_TRAIN_FRAMES)]
    paths = [p for p in paths if p.is_file()]
    paths += sorted((root / "kitti" / "s1" / "image_0").glob("*.png"))
    paths += sorted((root / "euroc" / "micro" / "mav0" / "cam0" / "data").glob("*.png"))
    if not paths:
        paths = sorted(p for p in root.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg") and p.is_file())
    if not paths:
        raise InputError(f"{root}: no PNG or JPEG images to take textures from; check `textures`")
    return paths


def _real_crop(path: Path, rng: np.random.Generator) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise OSError(f"cannot read texture source {path}")
    half = TILE // 2
    scale = float(rng.uniform(0.5, 1.0))  # downsample a little: real frames are softer than our tiles need
    side = int(round(half / scale))
    h, w = img.shape
    side = min(side, h, w)
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = cv2.resize(img[y0 : y0 + side, x0 : x0 + side], (half, half), interpolation=cv2.INTER_AREA)
    crop = crop.astype(np.float32)
    top = np.concatenate([crop, crop[:, ::-1]], axis=1)
    return np.concatenate([top, top[::-1]], axis=0)


@dataclass
class TextureBank:
    """``n`` periodic tiles (n, TILE, TILE) float32 grey 0-255 and the mip pyramid of their atlas."""

    tiles: np.ndarray
    kinds: list[str]
    sources: list[str] = field(default_factory=list)  # real files used (names relative to data_dir)
    real_images: bool = False
    pyramid: list[np.ndarray] = field(default_factory=list, repr=False)
    origins: np.ndarray = field(default=None, repr=False)  # (n, 2) atlas (x, y) of each tile's texel (0, 0)
    mip: np.ndarray = field(default=None, repr=False)  # every pyramid level side by side (see mip_atlas)
    mip_x0: np.ndarray = field(default=None, repr=False)  # (LEVELS,) float32 x of level L's column 0 in ``mip``

    def __post_init__(self):
        if self.mip is None and self.pyramid:
            self.mip, self.mip_x0 = mip_atlas(self.pyramid)

    def __len__(self) -> int:
        return len(self.tiles)

    def metadata(self) -> dict:
        return {"tiles": len(self.tiles), "kinds": list(self.kinds), "real_images": self.real_images,
                "real_sources": list(self.sources)}


def _build_atlas(tiles: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    import cv2

    n = len(tiles)
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    cell = TILE + 2 * PAD
    atlas = np.zeros((rows * cell, cols * cell), np.float32)
    origins = np.zeros((n, 2), np.float64)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        atlas[r * cell : (r + 1) * cell, c * cell : (c + 1) * cell] = cv2.copyMakeBorder(
            tile, PAD, PAD, PAD, PAD, cv2.BORDER_WRAP)
        origins[k] = (c * cell + PAD, r * cell + PAD)
    pyramid = [atlas]
    for _ in range(LEVELS - 1):
        pyramid.append(cv2.resize(pyramid[-1], (pyramid[-1].shape[1] // 2, pyramid[-1].shape[0] // 2),
                                  interpolation=cv2.INTER_AREA))
    return pyramid, origins


MIP_GAP = 8  # replicated border between the levels of the side-by-side mip atlas


def mip_atlas(pyramid: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """All levels of ``pyramid`` in one image, left to right, each framed by ``MIP_GAP`` replicated pixels.

    Trilinear sampling then takes two ``cv2.remap`` calls over the whole image (levels floor(L) and
    floor(L) + 1 per pixel) instead of one per level; a bilinear tap never crosses into a neighbouring level,
    so sampling level L at x equals sampling ``pyramid[L]`` with replicated borders.
    """
    import cv2

    h = pyramid[0].shape[0] + 2 * MIP_GAP
    parts, x0, x = [], [], 0
    for level in pyramid:
        lh, lw = level.shape
        part = cv2.copyMakeBorder(level, MIP_GAP, h - lh - MIP_GAP, MIP_GAP, MIP_GAP, cv2.BORDER_REPLICATE)
        parts.append(part)
        x0.append(x + MIP_GAP)
        x += lw + 2 * MIP_GAP
    return np.ascontiguousarray(np.concatenate(parts, axis=1)), np.asarray(x0, np.float32)


def make_bank(seed: int, n: int = 24, data_dir: str | Path | None = None, real_fraction: float = 0.35) -> TextureBank:
    """A deterministic bank of ``n`` tiles; about ``real_fraction`` are real crops when ``data_dir`` has images."""
    import cv2

    rng = np.random.default_rng([seed, 0x7E7])
    real = real_image_paths(data_dir)
    tiles, kinds, sources = [], [], []
    n_real = int(round(n * real_fraction)) if real else 0
    for k in range(n):
        if k < n_real:
            path = real[int(rng.integers(len(real)))]
            tile = _real_crop(path, rng)
            kinds.append("real")
            sources.append(str(path.relative_to(Path(data_dir))))
        else:
            kind = PROCEDURAL_KINDS[(k - n_real) % len(PROCEDURAL_KINDS)]
            tile = _procedural(kind, rng)
            kinds.append(kind)
        tile = cv2.GaussianBlur(cv2.copyMakeBorder(tile, 4, 4, 4, 4, cv2.BORDER_WRAP), (0, 0), 0.6)[4:-4, 4:-4]
        tiles.append(np.clip(tile, 0.0, 255.0).astype(np.float32))
    tiles = np.stack(tiles)
    pyramid, origins = _build_atlas(tiles)
    return TextureBank(tiles, kinds, sources, bool(real), pyramid, origins)
