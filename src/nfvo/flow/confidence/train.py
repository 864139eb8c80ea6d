"""Training of the confidence scorer: Laplace NLL of the normal-flow error of external flows, then calibration.

The scorer (:class:`nfvo.flow.confidence.net.ConfidenceNet`) predicts log b, the Laplace scale of the error of
n.g in pixels, trained by the negative log-likelihood log b + |e| / b with e = n_hat.g - n.g against exact
ground truth (real pairs from depth + pose, rendered pairs), on the flows of every method in ``sources`` and on
copies of them with injected outliers (:func:`corrupt_flow`). b is then calibrated on held-out pairs
(:func:`nfvo.flow.confidence.calibration.isotonic_calibration`) and the rankings are scored by AUSE against
the forward-backward and gradient baselines (:mod:`nfvo.metrics.ranking`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfvo.errors import NfvoError
from nfvo.flow.confidence import ConfidenceScorer, save_confidence
from nfvo.flow.confidence.calibration import Calibration, isotonic_calibration
from nfvo.flow.confidence.features import flow_features, forward_backward_error
from nfvo.flow.pee import projection_error
from nfvo.flow.registry import compute_flow, scorable_methods
from nfvo.geometry.warp import gradient_direction
from nfvo.metrics.ranking import ause


@dataclass
class ConfidenceTrainConfig:
    """What :func:`train_confidence` does. Frames are [a, b) of ``real``; pairs need both frames inside."""

    real: str | None = None  # TartanAir-layout folder with depth + pose (ground truth from depth + pose)
    textures: str | None = None  # real images the synthetic pairs crop textures from (None: procedural only)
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


def _items(cfg: ConfidenceTrainConfig, frames: tuple[int, int] | None, synth: int):
    """(gray1, gray2, gt) of the real pairs in ``frames`` and ``synth`` rendered pairs; gt has flow, valid, grad."""
    if frames is not None and cfg.real:
        from nfvo.flow.groundtruth import TartanAirSequence

        seq = TartanAirSequence(cfg.real)
        for i in range(frames[0], min(frames[1], len(seq)) - 1):
            yield seq.gray(i), seq.gray(i + 1), seq.pair(i)
    if synth:
        from nfvo.synth.dataset import SynthPairs

        ds = SynthPairs(synth, size=(320, 240), seed=cfg.seed, pairs_per_scene=4, data_dir=cfg.textures)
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
                crops(flow_features(g1, g2, f, back), projection_error(f, gt.flow, gt.grad).astype(np.float32), mask)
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


def _calibration_data(net, cfg: ConfidenceTrainConfig):
    """Raw scales, true errors and baselines on the held-out ``calib_frames`` pairs, per source (full frames)."""
    scorer = ConfidenceScorer(net, Calibration(), {})
    out: dict = {src: {"b": [], "err": [], "fb": [], "grad": []} for src in cfg.sources}
    for g1, g2, gt in _items(cfg, cfg.calib_frames, 0):
        mask = _loss_mask(gt)
        _, mag = gradient_direction(gt.grad)
        for src in cfg.sources:
            flow, back = compute_flow(src, g1, g2), compute_flow(src, g2, g1)
            d = out[src]
            d["b"].append(scorer.raw_scale(g1, g2, flow, back)[mask])
            d["err"].append(projection_error(flow, gt.flow, gt.grad).astype(np.float32)[mask])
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
    Raises:
        NfvoError: a source that is not an external optical flow (see
            :func:`nfvo.flow.registry.scorable_methods`).
    """
    import cv2
    import torch

    from nfvo.flow.confidence.net import make_net

    unknown = [s for s in cfg.sources if s not in scorable_methods()]
    if unknown:
        raise NfvoError(f"`sources` {', '.join(unknown)}: the scorer learns {', '.join(scorable_methods())} only")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    cv2.setNumThreads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    X, E, M = _training_crops(cfg, rng)
    prep_s = time.perf_counter() - t0
    net = make_net(cfg.width)
    step = _fit(net, X, E, M, cfg, t0, log_path, on_progress)
    net.eval()
    calibration, report = _calibrate(net, cfg)
    meta = {**cfg.meta, "config": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "meta"},
            "steps": step, "prep_s": round(prep_s, 1), "wall_s": round(time.perf_counter() - t0, 1),
            "calibration_ause": report, "parameters": sum(p.numel() for p in net.parameters())}
    save_confidence(out_path, net, calibration, meta)
    return ConfidenceTrainResult(Path(out_path), step, time.perf_counter() - t0, report)


def _fit(net, X, E, M, cfg: ConfidenceTrainConfig, t0: float, log_path, on_progress) -> int:
    """Optimise ``net`` on the crops X, E, M (features, error px, mask); returns the steps taken."""
    import torch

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
    return step


def _calibrate(net, cfg: ConfidenceTrainConfig) -> tuple[Calibration, dict]:
    """The calibration of ``net`` on the held-out pairs, and per source the AUSE (px) of its ranking, of the
    forward-backward and of the gradient baselines, and the mean error."""
    data = _calibration_data(net, cfg)
    if data:
        calibration = isotonic_calibration(np.concatenate([d["b"] for d in data.values()]),
                                           np.concatenate([d["err"] for d in data.values()]))
    else:
        calibration = Calibration()
    report = {src: {"learned": ause(d["err"], d["b"]), "forward-backward": ause(d["err"], d["fb"]),
                    "gradient": ause(d["err"], d["grad"]), "mean_error": float(d["err"].mean())}
              for src, d in data.items()}
    return calibration, report
