"""Analytic ray casting of textured-rectangle scenes, and exact per-pair ground truth.

A pinhole pixel's ray hits a plane n.X = d (camera frame) at inverse depth 1/Z = n.(x, y, 1)/d, an affine
function of the calibrated coordinates, so each face costs a few vectorised numpy operations over the pixels
of its projected bounding box; a z-buffer on inverse depth keeps the nearest hit. Depth is exact at every
pixel centre. Textures are sampled once for the whole image from a mip-mapped atlas with ``cv2.remap``.

Ground truth of a pair (i, i+1): flow from frame i's exact depth and ``T_rel = T_wc(i)^{-1} T_wc(i+1)``
(:func:`nfvo.geometry.warp.flow_from_depth`); a pixel is valid when its surface point lands inside frame i+1
in front of the camera and frame i+1 sees the *same face* at the nearest pixel (a planar face cannot hide
itself, so this is an exact occlusion test up to half a pixel at face borders). Normal flow follows the
paper's definition n = (u.g) g with g the unit gradient of the (observed) first frame, by the
protocol of docs/EVALUATION.md.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import inverse
from nfvo.geometry.motion import motion_field, velocity_from_discrete
from nfvo.geometry.warp import (
    evaluation_mask,
    flow_from_depth,
    image_gradient,
    normal_flow_from_flow,
)
from nfvo.synth.scenes import Scene
from nfvo.synth.textures import LEVELS, MIP_GAP, TILE, TextureBank

NEAR = 1e-3  # metres: hits closer than this are ignored
PSF_SIGMA = 0.5  # pixels: the lens blur applied to every render (anti-aliases face borders)
MIN_GRADIENT = 10.0  # grey levels/px: the gradient mask of docs/EVALUATION.md's second figure


@dataclass
class View:
    """One rendered frame: ``image`` (H, W) float32 grey 0-255 (before quantisation), ``depth`` (H, W) float32
    z-depth in metres (inf where nothing was hit), ``face`` (H, W) int32 face index (-1: none)."""

    image: np.ndarray
    depth: np.ndarray
    face: np.ndarray


def _clip_near(P: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (k, 3) against z >= NEAR."""
    out = []
    for k in range(len(P)):
        a, b = P[k], P[(k + 1) % len(P)]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            s = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out)


def _face_frames(scene: Scene, T_wc: np.ndarray):
    """Face planes in camera coordinates: p0, e1, e2, normal (F, 3) and plane offsets ``dist`` (n.X = dist)."""
    R, c = T_wc[:3, :3], T_wc[:3, 3]
    p0 = (scene.p0 - c) @ R  # row-vector form of X_c = R^T (X_w - c)
    e1, e2 = scene.e1 @ R, scene.e2 @ R
    nrm = np.cross(e1, e2)
    return p0, e1, e2, nrm, np.einsum("ij,ij->i", nrm, p0)


def cast(scene: Scene, camera: Camera, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast every pixel centre of ``camera`` at pose ``T_wc`` (4, 4, camera-to-world).

    A ray r = (x, y, 1) hits face k at inverse depth w = n.r / dist; its face coordinate a = (e1.r)/w - e1.p0
    lies in [0, size] iff |(e1 - (e1.p0 + size/2) n / dist).r| <= (size/2) w, an affine test with no division.
    Faces are visited nearest first and skipped when their nearest possible hit is behind everything already
    drawn in their bounding box.

    Returns:
        inv_depth (H, W) float32 1/Z (0 where nothing was hit; float32 rounding, relative error ~1e-7) and
        face (H, W) int32 (-1: none).
    """
    H, W = camera.height, camera.width
    xs = ((np.arange(W) - camera.cx) / camera.fx).astype(np.float32)
    ys = ((np.arange(H) - camera.cy) / camera.fy).astype(np.float32)
    wbuf = np.zeros((H, W), np.float32)
    face = np.full((H, W), -1, np.int32)
    p0, e1, e2, nrm, dist = _face_frames(scene, T_wc)
    corners = (scene.corners() - T_wc[:3, 3]) @ T_wc[:3, :3]  # (F, 4, 3) camera frame
    z = corners[..., 2]
    keep = (np.abs(dist) >= NEAR) & ~(scene.one_sided & (dist > 0)) & (z.max(1) >= NEAR)
    K = camera.K
    # projected bounding boxes: vectorised for faces wholly in front, clipped one by one where they cross z = NEAR
    front = keep & (z.min(1) >= NEAR)
    uv = (corners @ K.T)[..., :2] / np.where(front[:, None], z, 1.0)[..., None]
    lo, hi = np.floor(uv.min(1)), np.ceil(uv.max(1)) + 1
    zmin = np.where(front, z.min(1), np.inf)
    for k in np.flatnonzero(keep & ~front):
        poly = _clip_near(corners[k])
        if len(poly) < 3:
            keep[k] = False
            continue
        puv = (poly @ K.T)[:, :2] / poly[:, 2:3]
        lo[k], hi[k] = np.floor(puv.min(0)), np.ceil(puv.max(0)) + 1
        zmin[k] = poly[:, 2].min()
    lo = np.where(keep[:, None], lo, 0.0)
    hi = np.where(keep[:, None], hi, 0.0)
    boxes = np.stack([np.clip(lo[:, 0], 0, W), np.clip(hi[:, 0], 0, W), np.clip(lo[:, 1], 0, H),
                      np.clip(hi[:, 1], 0, H)], 1).astype(np.int64)
    keep &= (boxes[:, 0] < boxes[:, 1]) & (boxes[:, 2] < boxes[:, 3])
    order = np.flatnonzero(keep)
    order = order[np.argsort(zmin[order], kind="stable")]
    # affine coefficients (cx, cy, c1) of w, alpha/h_a, beta/h_b over r = (x, y, 1)
    n_over_d = nrm / dist[:, None]
    half = scene.size / 2.0
    ka = (np.einsum("ij,ij->i", e1, p0) + half[:, 0]) / dist
    kb = (np.einsum("ij,ij->i", e2, p0) + half[:, 1]) / dist
    alpha = (e1 - ka[:, None] * nrm) / half[:, :1]
    beta = (e2 - kb[:, None] * nrm) / half[:, 1:]
    coef = np.stack([n_over_d, alpha, beta], 1).astype(np.float32)  # (F, 3, 3)
    # the affine forms' column terms c0 x + c2 (F, 3, W) and row terms c1 y (F, 3, H), for every face at once
    cols = coef[:, :, :1] * xs + coef[:, :, 2:]
    rows = coef[:, :, 1:2] * ys
    wmin = np.where(zmin > 0, 1.0 / np.where(zmin > 0, zmin, 1.0), np.inf).tolist()  # nearest possible hit
    for k, (u0, u1, v0, v1) in zip(order.tolist(), boxes[order].tolist(), strict=True):
        wv = wbuf[v0:v1, u0:u1]
        if wmin[k] < wv.min():
            continue  # hidden behind nearer faces everywhere in its box
        cx, ry = cols[k, :, u0:u1], rows[k, :, v0:v1, None]
        w = cx[0] + ry[0]
        hit = w > wv
        hit &= np.abs(cx[1] + ry[1]) <= w
        hit &= np.abs(cx[2] + ry[2]) <= w
        np.copyto(wv, w, where=hit)
        np.copyto(face[v0:v1, u0:u1], k, where=hit)
    return wbuf, face


@functools.lru_cache(maxsize=8)
def _grid(camera: Camera) -> np.ndarray:
    """Cached (H, W, 2) float64 calibrated grid of a camera (read-only)."""
    grid = camera.calibrated_grid()
    grid.setflags(write=False)
    return grid


@functools.lru_cache(maxsize=8)
def _rays(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Calibrated x, y (H, W) float32 of every pixel centre and log2 of the ray length |(x, y, 1)|."""
    grid = _grid(camera)
    log_len = 0.5 * np.log2(1.0 + (grid**2).sum(-1))
    return grid[..., 0].astype(np.float32), grid[..., 1].astype(np.float32), log_len.astype(np.float32)


def render(scene: Scene, bank: TextureBank, camera: Camera, T_wc: np.ndarray, psf: float = PSF_SIGMA) -> View:
    """Render ``scene`` at pose ``T_wc`` (4, 4, camera-to-world): grey image, exact z-depth, face index.

    Texture coordinates of a hit: (a, b)/texel + offset with a = (e1.r) Z - e1.p0 (camera frame); the mip
    level is log2 of the pixel footprint in texels, Z |r| / (f texel sqrt(cos theta)) with cos theta = w dist / |r|.
    """
    import cv2

    inv, face = cast(scene, camera, T_wc)
    hit = face >= 0
    f = np.where(hit, face, 0)
    p0, e1, e2, _, dist = _face_frames(scene, T_wc)
    texel = scene.texel[:, None]
    table = np.concatenate([
        e1 / texel, (scene.offset[:, :1] - np.einsum("ij,ij->i", e1, p0)[:, None] / texel),
        e2 / texel, (scene.offset[:, 1:] - np.einsum("ij,ij->i", e2, p0)[:, None] / texel),
        bank.origins[scene.tile], scene.shade[:, None],
        -np.log2(np.sqrt(camera.fx * camera.fy) * scene.texel)[:, None]
        - 0.5 * np.log2(np.maximum(np.abs(dist), NEAR))[:, None],
    ], 1).T.astype(np.float32).take(f, axis=1)  # (12, H, W): per-pixel coefficients of the hit face
    x, y, log_len = _rays(camera)
    with np.errstate(divide="ignore"):
        depth = (1.0 / inv).astype(np.float32)  # inf where nothing was hit (inv = 0)
    z = np.where(hit, depth, np.float32(1.0))
    tu = (table[0] * x + table[1] * y + table[2]) * z + table[3]
    tv = (table[4] * x + table[5] * y + table[6]) * z + table[7]
    inv_tile = np.float32(1.0 / TILE)  # wrap into the tile (np.mod is slow on float32)
    tu = tu - np.floor(tu * inv_tile) * TILE + table[8]
    tv = tv - np.floor(tv * inv_tile) * TILE + table[9]
    level = np.clip(1.5 * (log_len + np.log2(z)) + table[11], 0.0, LEVELS - 1.0)
    # trilinear mip-mapping: levels L0 = floor(level) and L0 + 1 of the side-by-side atlas, two remaps in all
    L0 = np.minimum(np.floor(level), np.float32(LEVELS - 2))
    frac = level - L0
    idx = L0.astype(np.intp)
    s = np.exp2(-L0)  # texel centres of level L: (t + 0.5) / 2^L - 0.5
    mx = tu * s + (s * np.float32(0.5) - np.float32(0.5))
    my = tv * s + (s * np.float32(0.5) - np.float32(0.5))
    x0 = bank.mip_x0
    gap = np.float32(MIP_GAP)
    img = cv2.remap(bank.mip, mx + x0.take(idx), my + gap, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mx *= np.float32(0.5)
    mx += x0.take(idx + 1) - np.float32(0.25)
    my *= np.float32(0.5)
    my += gap - np.float32(0.25)
    img1 = cv2.remap(bank.mip, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    img1 -= img
    img1 *= frac
    img += img1
    img *= table[10]
    img[~hit] = 0.0
    if psf > 0:
        img = cv2.GaussianBlur(img, (0, 0), psf)
    return View(np.clip(img, 0.0, 255.0), depth, face)


@functools.lru_cache(maxsize=4)
def _radius2(h: int, w: int) -> np.ndarray:
    """(H, W) float32 squared distance from the image centre, 1 at the corners."""
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    return r2.astype(np.float32)


def _gaussian(rng: np.random.Generator, shape: tuple[int, ...], std: float) -> np.ndarray:
    """float32 Gaussian noise of ``std`` by Box-Muller on float32 uniforms (3x faster than numpy's float32
    ziggurat here; tails are cut near 5.8 std by the uniforms' 2^-24 resolution)."""
    n = int(np.prod(shape))
    m = (n + 1) // 2
    u = rng.random(2 * m, dtype=np.float32)
    r = np.log1p(-u[:m])  # 1 - u in (0, 1]: finite
    r *= np.float32(-2.0 * std * std)
    np.sqrt(r, out=r)
    t = u[m:] * np.float32(2.0 * np.pi)
    out = np.empty(2 * m, np.float32)
    np.multiply(r, np.cos(t), out=out[:m])
    np.multiply(r, np.sin(t), out=out[m:])
    return out[:n].reshape(shape)


@dataclass
class Nuisance:
    """Photometric nuisances applied after rendering; zeros mean none.

    noise: Gaussian noise std, grey levels. blur: extra Gaussian blur sigma, pixels. gain/bias: exposure change
    of frame i+1 (I1 <- gain I1 + bias). vignette: relative darkening at the image corners.
    """

    noise: float = 0.0
    blur: float = 0.0
    gain: float = 1.0
    bias: float = 0.0
    vignette: float = 0.0

    @classmethod
    def random(cls, rng: np.random.Generator, strength: float = 1.0) -> Nuisance:
        return cls(noise=float(rng.uniform(0, 3) * strength), blur=float(rng.uniform(0, 1.0) * strength),
                   gain=float(np.exp(rng.normal(0, 0.08 * strength))), bias=float(rng.normal(0, 4 * strength)),
                   vignette=float(rng.uniform(0, 0.4) * strength))

    def apply(self, image: np.ndarray, rng: np.random.Generator, second: bool) -> np.ndarray:
        import cv2

        img = image.astype(np.float32)  # a copy: the operations below work in place
        if self.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur)
        if self.vignette > 0:
            img *= 1.0 - self.vignette * _radius2(*img.shape)
        if second:
            img *= self.gain
            img += self.bias
        if self.noise > 0:
            img += _gaussian(rng, img.shape, self.noise)
        return np.clip(img, 0.0, 255.0, out=img)


@dataclass
class Pair:
    """A frame pair with exact ground truth. Images (H, W) float32 grey 0-255, depth float32 metres,
    flow/normal_flow (H, W, 2) float32 pixels, grad (H, W, 2) float32 grey levels/px of image0, masks bool.
    T_rel (4, 4) pose of camera i+1 in camera i; V (3,) metres/frame and Omega (3,) rad/frame its first-order
    velocities (camera frame at i)."""

    image0: np.ndarray
    image1: np.ndarray
    depth0: np.ndarray
    depth1: np.ndarray
    flow: np.ndarray
    valid: np.ndarray
    grad: np.ndarray
    normal_flow: np.ndarray
    grad_mask: np.ndarray
    eval_mask: np.ndarray
    T_rel: np.ndarray
    V: np.ndarray
    Omega: np.ndarray
    camera: Camera
    meta: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """numpy arrays only (for a training DataLoader); K is the 3x3 intrinsic matrix."""
        out = {k: getattr(self, k) for k in ("image0", "image1", "depth0", "depth1", "flow", "valid", "grad",
                                             "normal_flow", "grad_mask", "eval_mask")}
        out.update(T_rel=self.T_rel.astype(np.float32), V=self.V.astype(np.float32),
                   Omega=self.Omega.astype(np.float32), K=self.camera.K.astype(np.float32))
        return out


@dataclass
class NormalFlowTruth:
    """Gradient (H, W, 2) grey levels/px of frame i, |grad| (H, W), normal flow (H, W, 2) pixels, and masks:
    grad_mask = valid & |grad| >= min_gradient, eval_mask = valid & |grad| in the pair's top 30 %."""

    grad: np.ndarray
    grad_mag: np.ndarray
    normal_flow: np.ndarray
    grad_mask: np.ndarray
    eval_mask: np.ndarray


def normal_flow_truth(gray0: np.ndarray, flow: np.ndarray, valid: np.ndarray,
                      min_gradient: float = MIN_GRADIENT) -> NormalFlowTruth:
    """Normal flow n = (u.g) g of a flow (H, W, 2, pixels) on frame i's gradient (docs/EVALUATION.md protocol).

    Args:
        gray0: (H, W) grey levels 0-255 of frame i as observed.
        flow: (H, W, 2) optical flow i -> i+1, pixels.
        valid: (H, W) bool, where the flow is defined; normal flow is zeroed elsewhere.
    """
    import cv2

    grad = image_gradient(gray0)
    mag = cv2.magnitude(np.ascontiguousarray(grad[..., 0]), np.ascontiguousarray(grad[..., 1]))
    n = normal_flow_from_flow(flow, grad)
    n[~valid] = 0.0
    return NormalFlowTruth(grad, mag, n, valid & (mag >= min_gradient), evaluation_mask(valid, mag))


def pair_flow(view0: View, view1: View, T_rel: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Exact flow (H, W, 2) float32 pixels of frame i and its validity (in view, in front, same face seen)."""
    flow, valid = flow_from_depth(view0.depth, T_rel, camera)
    u, v = _pixel_axes(camera)
    W = camera.width
    ui = np.clip(np.rint(u + flow[..., 0]), 0, W - 1).astype(np.intp)
    vi = np.clip(np.rint(v + flow[..., 1]), 0, camera.height - 1).astype(np.intp)
    vi *= W
    vi += ui
    valid &= view1.face.ravel().take(vi) == view0.face
    flow[~valid] = 0.0
    return flow, valid


@functools.lru_cache(maxsize=8)
def _pixel_axes(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates u (1, W) and v (H, 1), float32."""
    return (np.arange(camera.width, dtype=np.float32)[None, :],
            np.arange(camera.height, dtype=np.float32)[:, None])


def instantaneous_flow(depth: np.ndarray, V: np.ndarray, Omega: np.ndarray, camera: Camera) -> np.ndarray:
    """The paper's instantaneous motion field in pixels (H, W, 2): u = (1/Z) A V + B Omega scaled by fx, fy.

    Args:
        depth: (H, W) z-depth of frame i, metres. V: (3,) metres/frame, Omega: (3,) rad/frame, camera frame at i.
    """
    xy = camera.calibrated_grid()
    inv = np.where(np.isfinite(depth) & (depth > 0), 1.0 / np.asarray(depth, np.float64), 0.0)
    u = motion_field(xy, inv, np.asarray(V, np.float64), np.asarray(Omega, np.float64))
    return np.stack([u[..., 0] * camera.fx, u[..., 1] * camera.fy], -1).astype(np.float32)


def render_pair(scene: Scene, bank: TextureBank, camera: Camera, T0: np.ndarray, T1: np.ndarray, *,
                nuisance: Nuisance | None = None, rng: np.random.Generator | None = None,
                model: str = "discrete", min_gradient: float = MIN_GRADIENT) -> Pair:
    """Render frames at ``T0`` and ``T1`` (camera-to-world) with all ground truth.

    Args:
        model: ``discrete`` (the exact flow between the two renders) or ``instantaneous`` (the paper's motion
            field u = (1/Z)A V + B Omega with V = t(T_rel), Omega = log R(T_rel): exact for the normal-flow
            formula, first-order for the images; valid wherever frame i has depth).
    """
    v0 = render(scene, bank, camera, T0)
    v1 = render(scene, bank, camera, T1)
    T_rel = inverse(T0) @ T1
    V, Om = (a[0] for a in velocity_from_discrete(T_rel))
    if model == "discrete":
        flow, valid = pair_flow(v0, v1, T_rel, camera)
    elif model == "instantaneous":
        valid = np.isfinite(v0.depth)
        flow = np.where(valid[..., None], instantaneous_flow(v0.depth, V, Om, camera), 0.0).astype(np.float32)
    else:
        raise ValueError(f"unknown flow model {model!r}")
    im0, im1 = v0.image, v1.image
    if nuisance is not None:
        rng = rng if rng is not None else np.random.default_rng(0)
        im0, im1 = nuisance.apply(im0, rng, False), nuisance.apply(im1, rng, True)
    truth = normal_flow_truth(im0, flow, valid, min_gradient)
    return Pair(im0, im1, v0.depth, v1.depth, flow, valid, truth.grad, truth.normal_flow, truth.grad_mask,
                truth.eval_mask, T_rel, V, Om, camera, {"scene": scene.kind, "model": model})
