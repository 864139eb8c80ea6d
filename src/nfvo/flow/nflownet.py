"""NFlowNet: a small encoder-decoder CNN that predicts dense normal flow, with a per-pixel error head.

After the paper (DiffPoseNet, Sec. 3 and 6.1): an encoder of residual blocks with convolutions, a decoder of
residual blocks with transposed convolutions, 2 + 2 blocks, expansion factor 2 (channels c, 2c, 4c).
What the paper does not say, and nfvo adds because the real frames move 10-100 px per frame:

* The network can start from an initial optical flow (``init="dis"``: OpenCV DIS, a fast matcher) and sees the
  evidence of that flow's errors: frame 2 warped by it, the brightness residual, and three local correlation
  volumes (radius 3 at 1/2, 1/4 and 1/8 resolution, reaching 6, 12 and 24 px) of contrast-normalised images, which are insensitive to the
  exposure jumps of real sequences. It predicts a smooth correction at 1/4 resolution; the result is projected
  onto the full-resolution gradient of frame 1 (normal flow n = (u.g) g), which is what the loss supervises.
* With ``init="zero"`` the same network sees the frames alone (the paper's image-only setting).
* A second head predicts ``log b``, the log of the Laplace scale of the error of n.g (pixels): b is the
  expected absolute normal-flow error of each pixel. It is trained by the Laplace negative log-likelihood.

Input: two grayscale frames, grey levels 0-255, any size (padded internally to a multiple of 32). Output in
pixels of the input resolution. Calibration-independent (no intrinsics enter).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from nfvo import checkpoint

CHECKPOINT_FORMAT = "nfvo-nflownet"
CHECKPOINT_VERSION = 1
PAD_MULTIPLE = 32
FLOW_SCALE = 16.0  # pixels; init flow enters the network divided by this
LOG_B_MIN, LOG_B_MAX = math.log(0.01), math.log(200.0)


@dataclass(frozen=True)
class NFlowNetConfig:
    """Architecture of an NFlowNet. ``init`` is "dis" (refine an OpenCV DIS flow) or "zero" (images only)."""

    base: int = 32
    radius: int = 3
    init: str = "dis"
    dis_preset: str = "medium"


class ResBlock(nn.Module):
    """Two 3x3 convolutions with a 1x1 shortcut; the first convolution has stride ``stride``."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1)
        self.skip = nn.Conv2d(cin, cout, 1, stride)

    def forward(self, x):
        return F.relu(self.skip(x) + self.conv2(F.relu(self.conv1(x))), inplace=True)


class TransposedResBlock(nn.Module):
    """A 4x4 stride-2 transposed convolution and a 3x3 convolution, with an upsampling 1x1 shortcut."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.up = nn.ConvTranspose2d(cin, cout, 4, 2, 1)
        self.conv = nn.Conv2d(cout, cout, 3, 1, 1)
        self.skip = nn.Conv2d(cin, cout, 1)

    def forward(self, x):
        skip = F.interpolate(self.skip(x), scale_factor=2.0, mode="nearest")
        return F.relu(skip + self.conv(F.relu(self.up(x))), inplace=True)


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    """k x k mean with replicated borders, per channel: sums of shifted slices, rows then columns (a depthwise
    convolution took 2-6x as long, avg_pool2d longer still)."""
    H, W = x.shape[-2:]
    p = F.pad(x, (k // 2,) * 4, mode="replicate")
    rows = p[..., 0:H, :] + p[..., 1 : H + 1, :]
    for i in range(2, k):
        rows += p[..., i : i + H, :]
    out = rows[..., 0:W] + rows[..., 1 : W + 1]
    for i in range(2, k):
        out += rows[..., i : i + W]
    return out.mul_(1.0 / (k * k))


def contrast_normalise(x: torch.Tensor, k: int = 7, eps: float = 2.0) -> torch.Tensor:
    """Local zero-mean, unit-contrast image (B, 1, H, W): invariant to gain and offset of the brightness."""
    d = x - _box(x, k)
    return d / torch.sqrt(_box(d * d, k) + eps * eps)


def correlation(a: torch.Tensor, b: torch.Tensor, radius: int) -> torch.Tensor:
    """Local correlation volume (B, (2r+1)^2, H, W): mean over 3x3 of a(x) b(x + d) for |d|_inf <= r.

    Formed one row of displacements at a time (channel order dy-major): the whole volume of a large frame leaves
    the cache (KITTI's half-resolution 49-channel volume is 7 MB), and the box filter is per channel.
    """
    H, W = a.shape[-2:]
    k = 2 * radius + 1
    bp = F.pad(b, (radius,) * 4, mode="replicate")
    out = a.new_empty(a.shape[0], k * k, H, W)
    for dy in range(k):
        row = torch.cat([a * bp[..., dy : dy + H, dx : dx + W] for dx in range(k)], dim=1)
        out[:, dy * k : (dy + 1) * k] = _box(row, 3)
    return out


def warp(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Sample ``image`` (B, C, H, W) at x + flow(x); flow (B, 2, H, W) pixels (u, v); border replicate."""
    B, _, H, W = image.shape
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=flow.dtype, device=flow.device),
        torch.arange(W, dtype=flow.dtype, device=flow.device),
        indexing="ij",
    )
    gx = (xs + flow[:, 0]) * (2.0 / max(W - 1, 1)) - 1.0
    gy = (ys + flow[:, 1]) * (2.0 / max(H - 1, 1)) - 1.0
    grid = torch.stack([gx, gy], dim=-1)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)


class NFlowNet(nn.Module):
    """Normal-flow network. ``forward`` returns the refined optical flow and ``log b`` at input resolution.

    The normal flow itself is ``(flow . g) g`` on the gradient direction g of frame 1 (see
    :func:`nfvo.flow.infer.estimate_normal_flow`), so the network is supervised on exactly that projection.
    """

    def __init__(self, config: NFlowNetConfig | None = None):
        super().__init__()
        self.config = config or NFlowNetConfig()
        c, r = self.config.base, self.config.radius
        ncorr = (2 * r + 1) ** 2
        cin = 4 + 2 + ncorr  # n1, n2w, n1-n2w, |residual|; init flow; correlation at 1/2
        self.stem = nn.Sequential(nn.Conv2d(cin, c, 3, 2, 1), nn.ReLU(inplace=True))  # -> 1/4
        self.enc1 = ResBlock(c + ncorr, 2 * c, stride=2)  # -> 1/8 (correlation at 1/4 joins here)
        self.enc2 = ResBlock(2 * c + ncorr, 4 * c, stride=2)  # -> 1/16 (correlation at 1/8 joins here)
        self.dec1 = TransposedResBlock(4 * c, 2 * c)  # -> 1/8
        self.dec2 = TransposedResBlock(4 * c, c)  # -> 1/4 (after the skip from enc1)
        self.head = nn.Sequential(
            nn.Conv2d(2 * c + ncorr, c, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(c, 3, 3, 1, 1)
        )
        nn.init.zeros_(self.head[-1].weight)
        nn.init.constant_(self.head[-1].bias, 0.0)

    def forward(self, img1: torch.Tensor, img2: torch.Tensor, init_flow: torch.Tensor | None = None):
        """Refined flow of frame 1 to frame 2 and the log error scale.

        Args:
            img1, img2: (B, 1, H, W) grey levels 0-255.
            init_flow: (B, 2, H, W) initial optical flow, pixels (u, v); zeros when None.
        Returns:
            flow (B, 2, H, W) pixels and log_b (B, 1, H, W), log of the Laplace scale of the error of n.g in
            pixels.
        """
        B, _, H, W = img1.shape
        if init_flow is None:
            init_flow = img1.new_zeros(B, 2, H, W)
        ph, pw = (-H) % PAD_MULTIPLE, (-W) % PAD_MULTIPLE
        pad = (0, pw, 0, ph)
        i1 = F.pad(img1, pad, mode="replicate")
        i2 = F.pad(img2, pad, mode="replicate")
        f0 = F.pad(init_flow, pad, mode="replicate")
        # half resolution: images, flow (in half-res pixels), warped frame 2
        i1h, i2h = F.avg_pool2d(i1, 2), F.avg_pool2d(i2, 2)
        f0h = F.avg_pool2d(f0, 2) * 0.5
        i2w = warp(i2h, f0h)
        n1, n2 = contrast_normalise(i1h), contrast_normalise(i2w)
        r = self.config.radius
        x = torch.cat(
            [n1, n2, n1 - n2, (i1h - i2w).abs() / 32.0, f0h / (FLOW_SCALE / 2), correlation(n1, n2, r)], dim=1
        )
        s = self.stem(x)
        # coarser correlations of the coarser images (normalised after pooling, so structure survives):
        # radius r at 1/4 and 1/8 of the input reaches 4r and 8r input pixels around the initial flow
        i1q, i2q = F.avg_pool2d(i1h, 2), F.avg_pool2d(i2w, 2)
        corr4 = correlation(contrast_normalise(i1q), contrast_normalise(i2q), r)
        i1e, i2e = F.avg_pool2d(i1q, 2), F.avg_pool2d(i2q, 2)
        corr8 = correlation(contrast_normalise(i1e, 5), contrast_normalise(i2e, 5), r)
        e1 = self.enc1(torch.cat([s, corr4], dim=1))
        e2 = self.enc2(torch.cat([e1, corr8], dim=1))
        d1 = self.dec1(e2)
        d2 = self.dec2(torch.cat([d1, e1], dim=1))
        out = self.head(torch.cat([d2, s, corr4], dim=1))
        out = F.interpolate(out, scale_factor=4.0, mode="bilinear", align_corners=False)[..., :H, :W]
        flow = init_flow + out[:, :2] * FLOW_SCALE
        log_b = out[:, 2:3].clamp(LOG_B_MIN, LOG_B_MAX)
        return flow, log_b


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def save_checkpoint(path, model: NFlowNet, meta: dict | None = None) -> None:
    """Write an NFlowNet checkpoint atomically: its config, weights and metadata (data, steps, wall time, PEE)."""
    state_dict = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    checkpoint.save(path, CHECKPOINT_FORMAT, {"config": asdict(model.config), "state_dict": state_dict,
                                              "meta": dict(meta or {})}, CHECKPOINT_VERSION)


def read_checkpoint(path, hint: str = "check `weights`") -> dict:
    """The raw checkpoint dict of an NFlowNet file; ModelError (ending in ``hint``) if it is missing, corrupt,
    of another kind or newer than this nfvo."""
    return checkpoint.load(path, CHECKPOINT_FORMAT, what="NFlowNet", hint=hint, version=CHECKPOINT_VERSION)


def load_nflownet(path=None) -> tuple[NFlowNet, dict]:
    """The NFlowNet in ``path`` (default: the checkpoint shipped in nfvo/weights) in eval mode, and its meta."""
    if path is None:
        path, hint = default_weights_path(), "the shipped weights are missing: reinstall nfvo or pass `weights`"
    else:
        path, hint = Path(path), "check `weights`"
    state = read_checkpoint(path, hint)

    def build():
        model = NFlowNet(NFlowNetConfig(**state["config"]))
        model.load_state_dict(state["state_dict"])
        return model.eval()

    return checkpoint.restore(path, "NFlowNet", build), dict(state.get("meta", {}))


def default_weights_path() -> Path:
    """The NFlowNet checkpoint shipped inside the package."""
    return checkpoint.shipped("nflownet.pt")


def nflownet_flow(model: NFlowNet, gray1, gray2):
    """NFlowNet's refined optical flow (H, W, 2) float32 px of frame 1 -> 2 and its expected |error of n.g| (H, W)
    float32 px, for one pair of (H, W) float32 grey images 0-255 (numpy arrays in and out)."""
    init = None
    if model.config.init == "dis":
        from nfvo.flow.opencv import dis_flow

        init = torch.from_numpy(dis_flow(gray1, gray2, model.config.dis_preset)).permute(2, 0, 1)[None]
    with torch.inference_mode():
        flow, log_b = model(torch.from_numpy(gray1)[None, None], torch.from_numpy(gray2)[None, None], init)
    return flow[0].permute(1, 2, 0).numpy(), torch.exp(log_b[0, 0]).numpy()
