"""Per-pixel confidence of normal flow: a learned scorer for any optical flow, its baselines, and how to score them.

Why: the cheirality constraint breaks down between 0.3 and 0.6 px of normal-flow error, and *which* pixels it
sees matters more than the mean error (issue 9: DIS-medium's best 50 % by true error gives ~1 deg poses, all of it
~20 deg). NFlowNet has its own error head; this module gives the same to an external flow (OpenCV DIS, classical,
Farneback).

The scorer (:class:`ConfidenceNet`, ~44k parameters) sees, per pixel, frame 1, frame 2 warped back by the flow,
the signed warp residual, the residual divided by |grad I| (the linearised normal-flow correction, px), log |grad I|,
the coherence of the local structure tensor (edge vs corner vs flat), log |flow|, log of the flow's spatial
derivative (motion boundaries), whether the flow leaves the image, and the forward-backward inconsistency (its
norm and its component along the gradient; the same method's backward flow is one more flow call). It predicts log b, the Laplace scale of
the error of n.g in pixels, trained by the Laplace negative log-likelihood log b + |e| / b with e = n_hat.g - n.g
against exact ground truth (:func:`train_confidence`).

Calibration: b is then mapped by a monotone (isotonic, pool-adjacent-violators) fit on held-out pairs to the
*mean absolute normal-flow error in pixels* of pixels with that score, ``expected_error``; ``confidence =
1 / (1 + expected_error)`` as for NFlowNet (:class:`nfvo.flow.infer.NormalFlow`). So thresholding
``expected_error <= 0.3`` keeps pixels whose mean error on the calibration split was at most 0.3 px.

Baselines: forward-backward consistency (:func:`forward_backward_error`) and gradient magnitude.
Scoring a ranking: :func:`sparsification` (mean error of the kept pixels against the fraction kept) and
:func:`ause` (area between it and the oracle's curve).

Example::

    scorer = load_confidence()                               # shipped weights/confidence.pt
    nf = NormalFlowEstimator("dis-medium")(gray1, gray2)
    nf = with_confidence(nf, gray1, gray2, scorer)           # nf.confidence, nf.expected_error filled in
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfvo.errors import ModelError
from nfvo.flow.registry import compute_flow
from nfvo.geometry.warp import gradient_direction, image_gradient, warp_image

CHECKPOINT_FORMAT = "nfvo-confidence"
CHECKPOINT_VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "confidence.pt"
FEATURES = ("gray1", "warped2", "residual", "residual_over_grad", "log_grad", "coherence", "log_flow",
            "log_flow_grad", "leaves_image", "log_fb", "log_fb_along_g")
LOG_B_MIN, LOG_B_MAX = math.log(0.01), math.log(100.0)
KEEP_FRACTIONS = np.linspace(1.0, 0.05, 20)  # sparsification: fractions of pixels kept, best first


# ----------------------------------------------------------------------------------------------- features
def flow_features(gray1: np.ndarray, gray2: np.ndarray, flow: np.ndarray, flow_bw: np.ndarray) -> np.ndarray:
    """The scorer's input, (C, H, W) float32 with C = len(FEATURES), for one frame pair and its optical flow.

    Args:
        gray1, gray2: (H, W) grey levels 0-255 of frames i and i+1.
        flow: (H, W, 2) optical flow of frame i to i+1, pixels (any method).
        flow_bw: (H, W, 2) the same method's flow of frame i+1 to i, pixels (for forward-backward consistency).
    Returns:
        features in the order of ``FEATURES``, each roughly unit-scaled.
    """
    import cv2

    gray1 = np.asarray(gray1, np.float32)
    flow = np.asarray(flow, np.float32)
    h, w = gray1.shape
    warped = warp_image(gray2, flow)
    # global gain/offset match so that exposure jumps of real sequences do not read as flow error
    s1, s2 = gray1.std(), warped.std()
    warped = (warped - warped.mean()) * (s1 / s2 if s2 > 1e-6 else 1.0) + gray1.mean()
    grad = image_gradient(gray1)
    g, mag = gradient_direction(grad)
    fb = flow + warp_image(flow_bw, flow)
    res = cv2.GaussianBlur(warped, (5, 5), 1.0) - cv2.GaussianBlur(gray1, (5, 5), 1.0)
    gxx = cv2.GaussianBlur(grad[..., 0] ** 2, (0, 0), 2.0)
    gyy = cv2.GaussianBlur(grad[..., 1] ** 2, (0, 0), 2.0)
    gxy = cv2.GaussianBlur(grad[..., 0] * grad[..., 1], (0, 0), 2.0)
    tr = gxx + gyy
    disc = np.sqrt(np.maximum((gxx - gyy) ** 2 + 4 * gxy * gxy, 0.0))
    coherence = disc / np.maximum(tr, 1e-3)  # 1: one edge direction (aperture), 0: corner or flat
    fgrad = sum(np.abs(cv2.Sobel(np.ascontiguousarray(flow[..., k]), cv2.CV_32F, dx, 1 - dx, ksize=3)) / 8
                for k in range(2) for dx in (0, 1))
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    x1, y1 = u + flow[..., 0], v + flow[..., 1]
    leaves = ((x1 < -0.5) | (x1 > w - 0.5) | (y1 < -0.5) | (y1 > h - 0.5)).astype(np.float32)
    feats = [
        gray1 / 255.0 - 0.5,
        warped / 255.0 - 0.5,
        np.clip(res / 32.0, -2, 2),
        np.clip(res / (mag + 1.0), -8, 8) / 4,
        np.log1p(mag) / 3,
        coherence,
        np.log1p(np.linalg.norm(flow, axis=-1)) / 3,
        np.log1p(fgrad),
        leaves,
        np.log1p(np.linalg.norm(fb, axis=-1)),
        np.log1p(np.abs((fb * g).sum(-1))),
    ]
    return np.stack(feats).astype(np.float32)


# ----------------------------------------------------------------------------------------------- network
def _net_class():
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    class ConfidenceNet(nn.Module):
        """A three-scale U-Net (full, 1/2, 1/4 resolution): features (B, C, H, W) -> log b (B, 1, H, W)."""

        def __init__(self, channels: int = len(FEATURES), width: int = 16):
            super().__init__()
            c1, c2, c3 = width, width * 3 // 2, width * 2
            self.stem = nn.Conv2d(channels, c1, 3, 1, 1)
            self.down1 = nn.Conv2d(c1, c2, 3, 2, 1)
            self.mid1 = nn.Conv2d(c2, c2, 3, 1, 1)
            self.down2 = nn.Conv2d(c2, c3, 3, 2, 1)
            self.mid2 = nn.Conv2d(c3, c3, 3, 1, 2, dilation=2)
            self.up2 = nn.Conv2d(c2 + c3, c2, 3, 1, 1)
            self.up1 = nn.Conv2d(c1 + c2, c1, 3, 1, 1)
            self.head = nn.Conv2d(c1, 1, 1)

        def forward(self, x):
            h, w = x.shape[-2:]
            f1 = F.relu(self.stem(x))
            f2 = F.relu(self.mid1(F.relu(self.down1(f1))))
            f3 = F.relu(self.mid2(F.relu(self.down2(f2))))
            u2 = F.interpolate(f3, size=f2.shape[-2:], mode="bilinear", align_corners=False)
            u2 = F.relu(self.up2(torch.cat([f2, u2], 1)))
            u1 = F.interpolate(u2, size=(h, w), mode="bilinear", align_corners=False)
            u1 = F.relu(self.up1(torch.cat([f1, u1], 1)))
            return self.head(u1).clamp(LOG_B_MIN, LOG_B_MAX)

    return ConfidenceNet


def make_net(width: int = 16):
    """A fresh :class:`ConfidenceNet` (torch imported lazily)."""
    return _net_class()(len(FEATURES), width)


@dataclass
class Calibration:
    """Monotone map raw Laplace scale b (px) -> mean |normal-flow error| (px), piecewise linear in log b."""

    log_b: list = field(default_factory=list)
    error: list = field(default_factory=list)

    def __call__(self, b: np.ndarray) -> np.ndarray:
        if not self.log_b:
            return np.asarray(b, np.float32)
        return np.interp(np.log(np.maximum(b, 1e-6)), self.log_b, self.error).astype(np.float32)


def isotonic_calibration(b: np.ndarray, err: np.ndarray, bins: int = 64) -> Calibration:
    """Fit :class:`Calibration` on raw scales b and true absolute errors (both 1-D, px): the mean error of
    ``bins`` quantile bins of b, made non-decreasing by pool-adjacent-violators (weighted by bin size)."""
    order = np.argsort(b)
    chunks = np.array_split(order, bins)
    xs = [float(np.log(max(np.median(b[c]), 1e-6))) for c in chunks if len(c)]
    blocks = [[float(err[c].mean()), len(c), i, i] for i, c in enumerate(c for c in chunks if len(c))]
    stack: list = []
    for blk in blocks:
        stack.append(blk)
        while len(stack) > 1 and stack[-2][0] > stack[-1][0]:
            m2, n2, _, hi = stack.pop()
            m1, n1, lo, _ = stack.pop()
            stack.append([(m1 * n1 + m2 * n2) / (n1 + n2), n1 + n2, lo, hi])
    ys = np.empty(len(xs))
    for m, _, lo, hi in stack:
        ys[lo:hi + 1] = m
    return Calibration(xs, [float(y) for y in ys])


@dataclass
class ConfidenceScorer:
    """A loaded scorer: the network, its calibration, and what it was trained on (``meta``)."""

    net: object
    calibration: Calibration
    meta: dict

    def raw_scale(self, gray1: np.ndarray, gray2: np.ndarray, flow: np.ndarray, flow_bw: np.ndarray) -> np.ndarray:
        """Uncalibrated Laplace scale b (H, W) float32 px of the error of n.g of ``flow`` (H, W, 2 px), with
        ``flow_bw`` the same method's flow of frame 2 to frame 1 (H, W, 2 px)."""
        import torch

        x = torch.from_numpy(flow_features(gray1, gray2, flow, flow_bw))[None]
        with torch.inference_mode():
            return torch.exp(self.net(x))[0, 0].numpy()

    def __call__(self, gray1: np.ndarray, gray2: np.ndarray, flow: np.ndarray,
                 flow_bw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(expected_error, confidence), each (H, W) float32: calibrated mean |error of n.g| in pixels, and
        ``1 / (1 + expected_error)`` in (0, 1], for frames gray1, gray2 (H, W grey 0-255), their flow and the
        backward flow of the same method (each (H, W, 2) px)."""
        expected = self.calibration(self.raw_scale(gray1, gray2, flow, flow_bw))
        return expected, (1.0 / (1.0 + expected)).astype(np.float32)


def save_confidence(path, net, calibration: Calibration, meta: dict) -> None:
    """Write a scorer checkpoint atomically (format ``nfvo-confidence`` v1)."""
    import torch

    from nfvo.io.files import atomic_path

    state = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "width": net.stem.out_channels,
             "features": list(FEATURES), "state_dict": {k: v.half() for k, v in net.state_dict().items()},
             "calibration": dataclasses.asdict(calibration), "meta": meta}
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_confidence(path=None) -> ConfidenceScorer:
    """Load a scorer checkpoint (default: the shipped ``weights/confidence.pt``).

    Raises:
        ModelError: missing, unreadable or not a confidence checkpoint.
    """
    import torch

    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise ModelError(f"{path}: no confidence checkpoint there; train one with `nfvo train confidence`")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is the same user-facing problem
        raise ModelError(f"{path}: unreadable checkpoint ({type(exc).__name__})") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ModelError(f"{path}: not an nfvo confidence checkpoint")
    if state.get("features") != list(FEATURES):
        raise ModelError(f"{path}: trained on features {state.get('features')}, this nfvo computes {FEATURES}")
    net = make_net(state["width"])
    net.load_state_dict({k: v.float() for k, v in state["state_dict"].items()})
    net.eval()
    return ConfidenceScorer(net, Calibration(**state["calibration"]), state.get("meta", {}))


def with_confidence(nf, gray1: np.ndarray, gray2: np.ndarray, scorer: ConfidenceScorer, flow_bw=None):
    """A copy of :class:`~nfvo.flow.infer.NormalFlow` ``nf`` (which must carry its optical ``flow``) with
    ``confidence`` and ``expected_error`` (px) from ``scorer``; gray1, gray2 the (H, W) frames it came from.
    ``flow_bw`` (H, W, 2 px), the same method's flow of frame 2 to 1, is computed when not given (an external
    method only: classical, dis-*, farneback)."""
    if nf.flow is None:
        raise ValueError(f"method {nf.method} returns no optical flow to score")
    if flow_bw is None:
        flow_bw = compute_flow(nf.method, gray2, gray1)
    expected, conf = scorer(gray1, gray2, nf.flow, flow_bw)
    return dataclasses.replace(nf, confidence=conf, expected_error=expected)


# ----------------------------------------------------------------------------------------------- baselines
def forward_backward_error(flow_fw: np.ndarray, flow_bw: np.ndarray) -> np.ndarray:
    """|u_fw(x) + u_bw(x + u_fw(x))| (H, W) float32 px: forward-backward inconsistency (higher = worse).

    Args:
        flow_fw: (H, W, 2) flow of frame i to i+1, pixels. flow_bw: (H, W, 2) flow of frame i+1 to i, pixels.
    """
    back = warp_image(flow_bw, flow_fw)
    return np.linalg.norm(flow_fw + back, axis=-1).astype(np.float32)


def sparsification(err: np.ndarray, badness: np.ndarray, keep=KEEP_FRACTIONS) -> np.ndarray:
    """Mean error of the pixels kept when keeping the fraction ``keep`` with the lowest ``badness``.

    Args:
        err: (N,) true absolute errors (px). badness: (N,) score, higher = predicted worse (e.g. expected
            error, forward-backward error, -|grad I|; ``err`` itself gives the oracle).
        keep: fractions in (0, 1].
    Returns:
        (len(keep),) mean errors.
    """
    err = np.asarray(err, np.float64)
    order = np.argsort(np.asarray(badness), kind="stable")
    csum = np.cumsum(err[order])
    counts = np.maximum(1, np.rint(len(err) * np.asarray(keep)).astype(int))
    return csum[counts - 1] / counts


def ause(err: np.ndarray, badness: np.ndarray, keep=KEEP_FRACTIONS) -> float:
    """Area under the sparsification error: mean over ``keep`` of (curve of ``badness`` - oracle curve), px."""
    return float(np.mean(sparsification(err, badness, keep) - sparsification(err, err, keep)))


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` (N,) for labels ``positive`` (N,) bool (Mann-Whitney, ties half)."""
    from scipy.stats import rankdata

    score = np.asarray(score, np.float64)
    positive = np.asarray(positive, bool)
    n1, n0 = int(positive.sum()), int((~positive).sum())
    if n1 == 0 or n0 == 0:
        raise ValueError("roc_auc needs both classes")
    ranks = rankdata(score)
    return float((ranks[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


# ----------------------------------------------------------------------------------------------- training
@dataclass
class ConfidenceTrainConfig:
    """What :func:`train_confidence` does. Frames are [a, b) of ``real``; pairs need both frames inside."""

    real: str | None = None  # TartanAir-layout folder with depth + pose (ground truth from depth + pose)
    train_frames: tuple[int, int] = (0, 64)
    calib_frames: tuple[int, int] = (64, 80)  # held out of the training: the calibration (and pixel-fraction) split
    synth_pairs: int = 64  # rendered pairs (320x240, exact ground truth)
    sources: tuple[str, ...] = ("dis-medium", "dis-fast", "farneback", "classical")
    crops_per_item: int = 6
    outlier_copies: bool = True  # also train on a copy of each flow with injected outliers (see corrupt_flow)
    crop: int = 96
    steps: int = 3000
    max_minutes: float | None = 12.0
    batch: int = 8
    lr: float = 2e-3
    width: int = 16
    seed: int = 0
    threads: int = 1
    meta: dict = field(default_factory=dict)


@dataclass
class ConfidenceTrainResult:
    checkpoint: Path
    steps: int
    wall_s: float
    calibration_ause: dict  # on calib_frames, per source: learned / forward-backward / gradient AUSE (px)


def normal_flow_error(flow: np.ndarray, gt_flow: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """|n_hat.g - n.g| (H, W) float32 px: error of the normal-flow magnitude of ``flow`` against ``gt_flow``
    (both (H, W, 2) px) along the unit gradient of ``grad`` (H, W, 2)."""
    g, _ = gradient_direction(grad)
    return np.abs(((flow - gt_flow) * g).sum(-1)).astype(np.float32)


def _items(cfg: ConfidenceTrainConfig, frames: tuple[int, int] | None, synth: int):
    """(gray1, gray2, gt) of the real pairs in ``frames`` and ``synth`` rendered pairs; gt has flow, valid, grad."""
    if frames is not None and cfg.real:
        from nfvo.flow.groundtruth import TartanAirSequence

        seq = TartanAirSequence(cfg.real)
        for i in range(frames[0], min(frames[1], len(seq)) - 1):
            yield seq.gray(i), seq.gray(i + 1), seq.pair(i)
    if synth:
        from nfvo.synth.dataset import SynthPairs

        ds = SynthPairs(synth, size=(320, 240), seed=cfg.seed, pairs_per_scene=4)
        for i in range(synth):
            p = ds.pair(i)
            yield p.image0, p.image1, p


def _loss_mask(gt) -> np.ndarray:
    from nfvo.flow.infer import DEFAULT_MIN_GRADIENT

    _, mag = gradient_direction(gt.grad)
    return gt.valid & (mag >= DEFAULT_MIN_GRADIENT)


def corrupt_flow(flow: np.ndarray, rng: np.random.Generator, spike_fraction: float = 0.02, blobs: int = 6,
                 max_px: float = 10.0) -> np.ndarray:
    """A copy of ``flow`` (H, W, 2) px with outliers: isolated pixels (``spike_fraction`` of them) and ``blobs``
    discs of 2-10 px radius, each moved by 1-``max_px`` px in a random direction. Real methods err in blobs
    (DIS patches, occlusions) and in single pixels (matching noise); the scorer should see both."""
    h, w = flow.shape[:2]
    out = flow.copy()
    k = int(spike_fraction * h * w)
    idx = rng.choice(h * w, k, replace=False)
    ang = rng.uniform(0, 2 * np.pi, k)
    mag = rng.uniform(1, max_px, k)
    out.reshape(-1, 2)[idx] += np.stack([np.cos(ang), np.sin(ang)], -1) * mag[:, None]
    v, u = np.mgrid[0:h, 0:w]
    for _ in range(blobs):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(2, 10)
        a, m = rng.uniform(0, 2 * np.pi), rng.uniform(1, max_px)
        disc = (v - cy) ** 2 + (u - cx) ** 2 <= r * r
        out[disc] += np.float32([np.cos(a) * m, np.sin(a) * m])
    return out


def _training_crops(cfg: ConfidenceTrainConfig, rng: np.random.Generator):
    """Random crops of (features, error, loss mask) of every training pair x flow source, as torch tensors."""
    import torch

    X, E, M = [], [], []
    crops = _crop_sampler(X, E, M, cfg.crop, cfg.crops_per_item, rng)
    for g1, g2, gt in _items(cfg, cfg.train_frames, cfg.synth_pairs):
        mask = _loss_mask(gt)
        for src in cfg.sources:
            flow, back = compute_flow(src, g1, g2), compute_flow(src, g2, g1)
            for f in (flow, corrupt_flow(flow, rng)) if cfg.outlier_copies else (flow,):
                crops(flow_features(g1, g2, f, back), normal_flow_error(f, gt.flow, gt.grad), mask)
    return torch.from_numpy(np.stack(X)), torch.from_numpy(np.stack(E)), torch.from_numpy(np.stack(M))


def _crop_sampler(X, E, M, c, n, rng):
    """A function appending ``n`` random c x c crops of (features, error, mask) to the lists X, E, M."""

    def crops(feats, err, mask):
        h, w = err.shape
        for _ in range(n):
            y, x = int(rng.integers(0, h - c + 1)), int(rng.integers(0, w - c + 1))
            X.append(feats[:, y:y + c, x:x + c].astype(np.float16))
            E.append(err[y:y + c, x:x + c].astype(np.float16))
            M.append(mask[y:y + c, x:x + c])

    return crops


def laplace_nll(log_b, err, mask):
    """Mean Laplace negative log-likelihood log b + |e| / b over ``mask`` (tensors (B, 1, H, W), (B, H, W))."""
    import torch

    nll = log_b[:, 0] + err * torch.exp(-log_b[:, 0])
    m = mask.to(nll.dtype)
    return (nll * m).sum() / m.sum().clamp(min=1)


def _calibration_data(scorer_net, cfg: ConfidenceTrainConfig):
    """Raw scales, true errors and baselines on the held-out ``calib_frames`` pairs, per source (full frames)."""
    import torch

    out: dict = {src: {"b": [], "err": [], "fb": [], "grad": []} for src in cfg.sources}
    for g1, g2, gt in _items(cfg, cfg.calib_frames, 0):
        mask = _loss_mask(gt)
        _, mag = gradient_direction(gt.grad)
        for src in cfg.sources:
            flow, back = compute_flow(src, g1, g2), compute_flow(src, g2, g1)
            with torch.inference_mode():
                b = torch.exp(scorer_net(torch.from_numpy(flow_features(g1, g2, flow, back))[None]))[0, 0].numpy()
            d = out[src]
            d["b"].append(b[mask])
            d["err"].append(normal_flow_error(flow, gt.flow, gt.grad)[mask])
            d["fb"].append(forward_backward_error(flow, back)[mask])
            d["grad"].append(-mag[mask])
    return {src: {k: np.concatenate(v) for k, v in d.items()} for src, d in out.items() if d["b"]}


def train_confidence(cfg: ConfidenceTrainConfig, out_path, log_path=None, on_progress=None) -> ConfidenceTrainResult:
    """Train the scorer on ``cfg.sources`` flows of the training pairs, calibrate it on ``calib_frames``, save it.

    Laplace NLL on random ``crop`` x ``crop`` crops, Adam, half-cosine learning rate over ``steps``, stopping
    early after ``max_minutes``. Calibration: :func:`isotonic_calibration` over all sources' held-out pixels
    (valid ground truth, |grad I| >= 4). Deterministic for ``seed`` (single thread).

    Args:
        out_path: checkpoint to write. log_path: optional CSV of step, loss, lr.
        on_progress: optional callback(step, steps, metrics dict).
    """
    import time

    import torch

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    import cv2

    cv2.setNumThreads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    X, E, M = _training_crops(cfg, rng)
    prep_s = time.perf_counter() - t0
    net = make_net(cfg.width)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    log = open(log_path, "w") if log_path else None  # noqa: SIM115 - closed below
    if log:
        log.write("step,loss,lr,elapsed_s\n")
    step, t_train = 0, time.perf_counter()
    gen = torch.Generator().manual_seed(cfg.seed)
    while step < cfg.steps:
        if cfg.max_minutes is not None and time.perf_counter() - t_train > 60 * cfg.max_minutes:
            break
        lr = 0.5 * cfg.lr * (1 + math.cos(math.pi * step / cfg.steps))
        for group in opt.param_groups:
            group["lr"] = lr
        idx = torch.randint(0, len(X), (cfg.batch,), generator=gen)
        x, e, m = X[idx].float(), E[idx].float(), M[idx]
        if torch.rand((), generator=gen) < 0.5:  # left-right flip (every feature is a mirror-invariant scalar)
            x, e, m = x.flip(-1), e.flip(-1), m.flip(-1)
        loss = laplace_nll(net(x), e, m)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if log and (step % 25 == 0 or step == 1):
            log.write(f"{step},{loss.item():.5f},{lr:.6f},{time.perf_counter() - t0:.1f}\n")
            log.flush()
        if on_progress:
            on_progress(step, cfg.steps, {"loss": loss.item()})
    if log:
        log.close()
    net.eval()
    data = _calibration_data(net, cfg)
    if data:
        calibration = isotonic_calibration(np.concatenate([d["b"] for d in data.values()]),
                                           np.concatenate([d["err"] for d in data.values()]))
    else:
        calibration = Calibration()
    report = {src: {"learned": ause(d["err"], d["b"]), "forward-backward": ause(d["err"], d["fb"]),
                    "gradient": ause(d["err"], d["grad"]), "mean_error": float(d["err"].mean())}
              for src, d in data.items()}
    meta = {**cfg.meta, "config": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "meta"},
            "steps": step, "prep_s": round(prep_s, 1), "wall_s": round(time.perf_counter() - t0, 1),
            "calibration_ause": report, "parameters": sum(p.numel() for p in net.parameters())}
    save_confidence(out_path, net, calibration, meta)
    return ConfidenceTrainResult(Path(out_path), step, time.perf_counter() - t0, report)
