"""Training of NFlowNet: synthetic pairs made on the fly and real pairs with ground truth from depth + pose.

Loss per batch, on valid pixels with |grad I| >= 4 grey levels/px (the pixels where normal flow is defined):

* the paper's term, ||n_gt - n_pred|| with both normal flows along the gradient g of frame 1, which for
  n_pred = (u_pred.g) g is |e| with e = (u_pred - u_gt).g (pixels) -- exactly the per-pixel PEE;
* the Laplace negative log-likelihood of that error under the predicted scale b, |e|/b + log b, with e
  detached so the error head learns to predict the error without teaching the flow to hide from it.

Deterministic per (seed, step): the batch of step k is drawn from ``default_rng([seed, k])``, so a resumed
run sees the same data as an uninterrupted one. Library code: no printing; progress goes to a callback.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nfvo import checkpoint
from nfvo.errors import InputError
from nfvo.geometry.warp import gradient_direction, image_gradient

LOSS_MIN_GRADIENT = 4.0
RUN_STATE_FORMAT = "nfvo-nflownet-run"  # last.pt: weights, optimiser state and step of a resumable run


@dataclass
class TrainConfig:
    """Options of ``nfvo train nflow`` (see the CLI help for each)."""

    steps: int = 4000
    batch: int = 8
    lr: float = 3e-4
    cosine: bool = True  # decay the learning rate to 0 over ``steps`` (half cosine)
    crop: tuple[int, int] = (192, 256)  # (H, W) pixels
    seed: int = 0
    real: str | None = None  # TartanAir-layout folder with depth + pose
    textures: str | None = None  # real images the synthetic pairs crop textures from (None: procedural only)
    train_frames: tuple[int, int] = (0, 80)  # frames [a, b) of ``real`` used for training
    val_frames: tuple[int, int] = (80, 100)  # frames [a, b) of ``real`` used only for validation
    synth_fraction: float = 0.5
    init: str = "dis"
    base: int = 32
    nll_weight: float = 0.1
    val_every: int = 250
    checkpoint_every: int = 100
    max_minutes: float | None = None
    threads: int = 2
    meta: dict = field(default_factory=dict)


@dataclass
class Pair:
    """One training/validation pair at one scale: frames, ground-truth flow, its validity, init flow, gradient."""

    gray1: np.ndarray  # (H, W) float32 0-255
    gray2: np.ndarray
    flow: np.ndarray  # (H, W, 2) float32 pixels
    valid: np.ndarray  # (H, W) bool
    init: np.ndarray | None  # (H, W, 2) float32 pixels
    grad: np.ndarray  # (H, W, 2) image_gradient(gray1)


def _make_pair(gray1, gray2, flow, valid, init_method: str) -> Pair:
    from nfvo.flow.opencv import dis_flow

    init = dis_flow(gray1, gray2, "medium") if init_method == "dis" else None
    return Pair(gray1.astype(np.float32), gray2.astype(np.float32), flow.astype(np.float32), valid, init,
                image_gradient(gray1))


def _downscale(gray1, gray2, flow, valid):
    import cv2

    h, w = gray1.shape
    size = (w // 2, h // 2)
    g1 = cv2.resize(gray1, size, interpolation=cv2.INTER_AREA)
    g2 = cv2.resize(gray2, size, interpolation=cv2.INTER_AREA)
    f = flow[::2, ::2][: size[1], : size[0]] * 0.5
    v = valid[::2, ::2][: size[1], : size[0]]
    return g1, g2, f, v


def real_pairs(path, frames: tuple[int, int], init_method: str, scales=(1, 2)) -> list[Pair]:
    """Pairs (i, i+1), both frames inside ``frames`` = [a, b), of a TartanAir-layout folder (depth + poses),
    with ground truth from :mod:`nfvo.flow.groundtruth`, at full and (scale 2) half resolution."""
    from nfvo.flow.groundtruth import TartanAirSequence

    seq = TartanAirSequence(path)
    stop = min(frames[1], len(seq))
    if stop - frames[0] < 2:
        raise InputError(f"{path}: frames {frames[0]}..{frames[1] - 1} hold no pair ({len(seq)} frames)")
    out = []
    for i in range(frames[0], stop - 1):
        gt = seq.pair(i)
        for s in scales:
            items = (seq.gray(i), seq.gray(i + 1), gt.flow, gt.valid)
            if s == 2:
                items = _downscale(*items)
            out.append(_make_pair(*items, init_method))
    return out


_SYNTH: dict = {}


def synth_pair(index: int, seed: int, crop: tuple[int, int], init_method: str, textures: str | None = None) -> Pair:
    """Synthetic pair ``index`` of the on-the-fly generator (exact flow), at the crop size; ``textures``: a folder
    of real images to crop textures from."""
    from nfvo.synth.dataset import SynthPairs

    key = (seed, crop, textures)
    if key not in _SYNTH:
        _SYNTH.clear()
        _SYNTH[key] = SynthPairs(length=10**9, size=(crop[1], crop[0]), seed=seed, data_dir=textures)
    s = _SYNTH[key].pair(index)
    return _make_pair(s.image0, s.image1, s.flow, s.valid, init_method)


def _crop(p: Pair, rng, crop) -> tuple[np.ndarray, ...]:
    ch, cw = crop
    H, W = p.gray1.shape
    y = int(rng.integers(0, H - ch + 1))
    x = int(rng.integers(0, W - cw + 1))
    sl = (slice(y, y + ch), slice(x, x + cw))
    init = p.init[sl] if p.init is not None else np.zeros((ch, cw, 2), np.float32)
    items = [p.gray1[sl], p.gray2[sl], p.flow[sl], p.valid[sl], init, p.grad[sl]]
    if rng.random() < 0.5:  # horizontal flip: u and d/du change sign
        items = [np.ascontiguousarray(a[:, ::-1]) for a in items]
        for k in (2, 4, 5):
            items[k] = items[k] * np.array([-1.0, 1.0], np.float32)
    return tuple(items)


def _batch(real: list[Pair], step: int, cfg: TrainConfig):
    import torch

    rng = np.random.default_rng([cfg.seed, step])
    samples = []
    for j in range(cfg.batch):
        if not real or rng.random() < cfg.synth_fraction:
            p = synth_pair(step * cfg.batch + j, cfg.seed, cfg.crop, cfg.init, cfg.textures)
        else:
            p = real[int(rng.integers(len(real)))]
        samples.append(_crop(p, rng, cfg.crop))
    cols = list(zip(*samples, strict=True))
    g1 = torch.from_numpy(np.stack(cols[0]))[:, None]
    g2 = torch.from_numpy(np.stack(cols[1]))[:, None]
    flow = torch.from_numpy(np.stack(cols[2])).permute(0, 3, 1, 2)
    valid = torch.from_numpy(np.stack(cols[3]))
    init = torch.from_numpy(np.stack(cols[4])).permute(0, 3, 1, 2) if cfg.init == "dis" else None
    grad = np.stack(cols[5])
    g, mag = gradient_direction(grad)
    mask = valid & torch.from_numpy(mag >= LOSS_MIN_GRADIENT)
    return g1, g2, init, flow, torch.from_numpy(g).permute(0, 3, 1, 2), mask


def nflownet_loss(flow_pred, log_b, flow_gt, g, mask, nll_weight: float):
    """(total, pee, nll) of a batch. flow_* (B, 2, H, W) px, log_b (B, 1, H, W), g (B, 2, H, W), mask (B, H, W)."""
    import torch

    e = ((flow_pred - flow_gt) * g).sum(1)
    m = mask.float()
    count = m.sum().clamp_min(1.0)
    pee = (e.abs() * m).sum() / count
    lb = log_b[:, 0]
    nll = ((e.detach().abs() * torch.exp(-lb) + lb) * m).sum() / count
    return pee + nll_weight * nll, pee, nll


def evaluate(model, pairs: list[Pair]) -> float:
    """Pixel-weighted PEE (docs/EVALUATION.md, top-30 % gradient mask) of the model on pairs (H, W, 2 flows)."""
    from nfvo.flow.nflownet import nflownet_flow
    from nfvo.flow.pee import PEE

    acc = PEE()
    was_training = model.training
    model.eval()
    for p in pairs:
        flow, _ = nflownet_flow(model, p.gray1, p.gray2)
        acc.add(flow, p.flow, p.valid, p.grad)
    model.train(was_training)
    return acc.mean


@dataclass
class TrainResult:
    checkpoint: Path
    steps: int
    wall_s: float
    val_pee: float | None
    log: Path


def train_nflownet(cfg: TrainConfig, run_dir, *, resume: bool = False, on_progress=None) -> TrainResult:
    """Train (or resume) an NFlowNet in ``run_dir``; writes ``last.pt`` (resumable), ``log.csv``, ``nflownet.pt``.

    ``on_progress(step, total, metrics: dict)`` is called after every step (metrics: loss, pee, nll, val_pee).
    Stops after ``cfg.steps`` steps or ``cfg.max_minutes`` minutes of this invocation, whichever comes first.

    Raises:
        ModelError: ``resume`` with a ``last.pt`` that is not a readable training state.
    """
    import torch

    from nfvo.flow.nflownet import NFlowNet, NFlowNetConfig, save_checkpoint

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    last = run_dir / "last.pt"
    log_path = run_dir / "log.csv"
    model = NFlowNet(NFlowNetConfig(base=cfg.base, init=cfg.init))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step, wall_before = 0, 0.0
    if resume and last.exists():
        state = checkpoint.load(last, RUN_STATE_FORMAT, what="NFlowNet training state",
                                hint="start the run again without `resume`")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        step, wall_before = int(state["step"]), float(state["wall_s"])
    elif log_path.exists():
        log_path.unlink()
    real = real_pairs(cfg.real, cfg.train_frames, cfg.init) if cfg.real else []
    val = real_pairs(cfg.real, cfg.val_frames, cfg.init, scales=(1,)) if cfg.real else []
    new_log = not log_path.exists()
    clock = (time.monotonic(), wall_before)

    def save_state(step: int) -> None:
        checkpoint.save(last, RUN_STATE_FORMAT, {
            "model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
            "wall_s": _wall(clock), "config": _jsonable(asdict(cfg))})

    with open(log_path, "a", newline="") as log_file:
        if new_log:
            csv.writer(log_file).writerow(["step", "wall_s", "loss", "pee", "nll", "val_pee"])
        step, val_pee = _train_steps(model, opt, cfg, real, val, step, log_file, save_state, on_progress, clock)
    save_state(step)
    if val and step % cfg.val_every != 0:
        val_pee = evaluate(model, val)
    out, wall = run_dir / "nflownet.pt", _wall(clock)
    save_checkpoint(out, model, _meta(cfg, step, wall, val_pee, bool(val)))
    return TrainResult(out, step, wall, val_pee, log_path)


def _wall(clock: tuple[float, float]) -> float:
    """Seconds of training so far: those of earlier invocations plus this one's (``clock`` = (start, earlier))."""
    return clock[1] + time.monotonic() - clock[0]


def _train_steps(model, opt, cfg: TrainConfig, real, val, step: int, log_file, save_state, on_progress, clock):
    """Optimisation steps from ``step`` to ``cfg.steps`` or the time limit: one CSV row each in ``log_file``,
    ``save_state(step)`` every ``cfg.checkpoint_every``. Returns (steps done, last validation PEE or None)."""
    import torch

    writer = csv.writer(log_file)
    val_pee = None
    model.train()
    while step < cfg.steps:
        if cfg.max_minutes is not None and time.monotonic() - clock[0] > 60.0 * cfg.max_minutes:
            break
        g1, g2, init, flow_gt, g, mask = _batch(real, step, cfg)
        flow, log_b = model(g1, g2, init)
        loss, pee, nll = nflownet_loss(flow, log_b, flow_gt, g, mask, cfg.nll_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        if cfg.cosine:
            for group in opt.param_groups:
                group["lr"] = cfg.lr * 0.5 * (1.0 + math.cos(math.pi * step / cfg.steps))
        opt.step()
        step += 1
        row_val = ""
        if val and (step % cfg.val_every == 0 or step == cfg.steps):
            val_pee = evaluate(model, val)
            row_val = f"{val_pee:.4f}"
        writer.writerow([step, f"{_wall(clock):.1f}", f"{loss.item():.4f}", f"{pee.item():.4f}",
                         f"{nll.item():.4f}", row_val])
        if step % cfg.checkpoint_every == 0:
            log_file.flush()
            save_state(step)
        if on_progress is not None:
            on_progress(step, cfg.steps, {"loss": loss.item(), "pee": pee.item(), "nll": nll.item(),
                                          "val_pee": val_pee})
    return step, val_pee


def _meta(cfg: TrainConfig, step: int, wall: float, val_pee: float | None, validated: bool) -> dict:
    """The checkpoint's metadata: the data it saw, steps, wall time (s), validation PEE (px) and the config."""
    data = {"real": f"{cfg.real} pairs in frames {list(cfg.train_frames)} at scales 1 and 1/2"} if cfg.real else {}
    if cfg.synth_fraction > 0:
        data["synthetic"] = f"nfvo.synth.dataset.SynthPairs(seed={cfg.seed}, size={cfg.crop[1]}x{cfg.crop[0]})"
    return {**cfg.meta, "data": data, "synth_fraction": cfg.synth_fraction, "steps": step, "wall_s": round(wall, 1),
            "train_config": _jsonable(asdict(cfg)),
            "val_pee": None if val_pee is None or math.isnan(val_pee) else round(val_pee, 4),
            "val_frames": list(cfg.val_frames) if validated else None}


def _jsonable(d: dict) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}
