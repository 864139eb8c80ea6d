"""PoseNet: the coarse relative pose that starts the cheirality layer and gives the metric scale.

Two architectures behind one checkpoint format:

- ``nfnet`` (default, CPU-fast): a small strided CNN on the normal flow in *calibrated* units together with the
  calibrated coordinates of every cell (so it sees the camera's intrinsics, like TartanVO's intrinsics layer,
  and one model serves any camera). Input: the dense NormalFlow averaged onto a 96 x 128 grid, 5 channels
  (calibrated normal-flow vector x2, mask, x, y). ~0.6 M parameters.
- ``paper``: the paper's design: a VGG-16-style encoder on the stacked frame pair (2 grey channels, 224 x 224)
  and two LSTM layers of 250 units, outputs V and Euler XYZ angles. Available for comparison; not shipped.

Both predict V (3,) metres/frame and Omega (3,) rad/frame in the camera frame at t (x right, y down, z forward);
the training loss is ||V - V_gt||^2 + lambda ||Omega - Omega_gt||^2 (the paper's, Omega in rad).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from nfvo import checkpoint
from nfvo.errors import ModelError

ARCHS = ("nfnet", "paper")
GRID = (96, 128)  # H, W of the nfnet input
FLOW_GAIN = 20.0  # calibrated normal flow (~0.005-0.1 per frame) -> O(1) inputs
OMEGA_UNIT = 0.01  # the nets predict Omega in units of 0.01 rad (O(1) outputs)
CHECKPOINT_FORMAT = "nfvo-posenet"
SHIPPED = checkpoint.shipped("posenet.pt")


def _conv(cin, cout, stride):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class NFPoseNet(nn.Module):
    """The CPU-fast PoseNet on calibrated normal flow. forward(x (B, 5, 96, 128)) -> (V (B, 3), Omega (B, 3))."""

    arch = "nfnet"

    def __init__(self, width: int = 32):
        super().__init__()
        c = width
        self.encoder = nn.Sequential(_conv(5, c // 2, 2), _conv(c // 2, c, 2), _conv(c, 2 * c, 2),
                                     _conv(2 * c, 3 * c, 2), _conv(3 * c, 4 * c, 2), nn.AdaptiveAvgPool2d((3, 4)))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(4 * c * 12, 256), nn.ReLU(inplace=True), nn.Linear(256, 6))

    def forward(self, x):
        out = self.head(self.encoder(x))
        return out[:, :3], out[:, 3:] * OMEGA_UNIT


class PaperPoseNet(nn.Module):
    """The paper's PoseNet: VGG-16-style encoder + 2 LSTM layers (250 units) over a sequence of frame pairs.

    forward(pairs (B, T, 2, 224, 224) grey 0-1) -> (V (B, T, 3) metres/frame, Omega (B, T, 3) rad/frame); the
    network's own output is Euler XYZ angles, converted here to a rotation vector.
    """

    arch = "paper"

    def __init__(self):
        super().__init__()
        cfg = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"]
        layers, cin = [], 2
        for v in cfg:
            if v == "M":
                layers.append(nn.MaxPool2d(2))
            else:
                layers += [nn.Conv2d(cin, v, 3, padding=1), nn.ReLU(inplace=True)]
                cin = v
        self.encoder = nn.Sequential(*layers, nn.AdaptiveAvgPool2d((1, 1)), nn.Flatten())
        self.lstm = nn.LSTM(512, 250, num_layers=2, batch_first=True)
        self.out = nn.Linear(250, 6)

    def forward(self, pairs):
        B, T = pairs.shape[:2]
        feats = self.encoder(pairs.flatten(0, 1)).view(B, T, -1)
        h, _ = self.lstm(feats)
        out = self.out(h)
        return out[..., :3], euler_xyz_to_rotvec(out[..., 3:] * OMEGA_UNIT)


def euler_xyz_to_rotvec(e: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) of intrinsic-free extrinsic XYZ Euler angles (..., 3), R = Rz Ry Rx, radians."""
    cx, cy, cz = torch.cos(e).unbind(-1)
    sx, sy, sz = torch.sin(e).unbind(-1)
    R = torch.stack([
        torch.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], -1),
        torch.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], -1),
        torch.stack([-sy, cy * sx, cy * cx], -1)], -2)
    angle = torch.arccos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7))
    axis = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return axis * (angle / (2 * torch.sin(angle).clamp(min=1e-9)))[..., None]


def nfnet_input(nf, camera) -> np.ndarray:
    """(5, 96, 128) float32 input of :class:`NFPoseNet` from a NormalFlow (pixels) and its camera.

    Channels: calibrated normal-flow vector n_cal g_cal (x2, times FLOW_GAIN, averaged over valid pixels of each
    cell), fraction of valid pixels, calibrated x and y of the cell centre (the camera's intrinsics).
    """
    import cv2

    from nfvo.pose.sampling import to_calibrated

    mask = nf.mask & np.isfinite(nf.magnitude)
    n_cal, g_cal = to_calibrated(np.where(mask, nf.magnitude, 0.0), nf.g, camera)
    vec = (n_cal[..., None] * g_cal * FLOW_GAIN).astype(np.float32)
    H, W = GRID
    m = cv2.resize(mask.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    v = cv2.resize(vec, (W, H), interpolation=cv2.INTER_AREA) / np.maximum(m, 1e-3)[..., None]
    u = (np.arange(W) + 0.5) * camera.width / W - 0.5
    r = (np.arange(H) + 0.5) * camera.height / H - 0.5
    xy = camera.to_calibrated(np.stack(np.meshgrid(u, r), -1)).astype(np.float32)
    return np.concatenate([v, m[..., None], xy], -1).transpose(2, 0, 1).copy()


def build(arch: str, **kwargs) -> nn.Module:
    if arch == "nfnet":
        return NFPoseNet(**kwargs)
    if arch == "paper":
        return PaperPoseNet()
    raise ValueError(f"unknown PoseNet architecture {arch!r}; choose one of {ARCHS}")


class PoseNetPredictor:
    """A loaded PoseNet: ``predict(nf, camera) -> (V (3,) metres/frame, Omega (3,) rad/frame)``, float64."""

    def __init__(self, model: nn.Module, meta: dict, device: str = "cpu"):
        self.model, self.meta, self.device = model.eval().to(device), meta, device

    def predict(self, nf, camera) -> tuple[np.ndarray, np.ndarray]:
        if self.model.arch != "nfnet":
            raise ModelError("only the nfnet PoseNet runs inside the tracker")
        x = torch.from_numpy(nfnet_input(nf, camera))[None].to(self.device)
        with torch.inference_mode():
            V, Om = self.model(x)
        return V[0].double().cpu().numpy(), Om[0].double().cpu().numpy()


def save_posenet(model: nn.Module, path, meta: dict) -> None:
    """Checkpoint {arch, state (float16), meta} written atomically (float16 halves the shipped size)."""
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    checkpoint.save(path, CHECKPOINT_FORMAT, {"arch": model.arch, "state": state, "meta": meta})


def load_posenet(path=None, device: str = "cpu") -> PoseNetPredictor:
    """Load a PoseNet checkpoint (default: the shipped one) onto ``device``.

    Raises:
        ModelError: the file is missing, unreadable, not a PoseNet checkpoint or does not fit the network.
    """
    path = Path(path) if path is not None else SHIPPED
    hint = ("train one with `nfvo train pose`, or track without PoseNet (the default settings)" if path == SHIPPED
            else "check the posenet_weights setting")
    ckpt = checkpoint.load(path, CHECKPOINT_FORMAT, what="PoseNet", hint=hint)

    def make():
        model = build(ckpt["arch"], **ckpt["meta"].get("arch_kwargs", {}))
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in ckpt["state"].items()})
        return model

    return PoseNetPredictor(checkpoint.restore(path, "PoseNet", make), ckpt["meta"], device)
