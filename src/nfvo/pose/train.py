"""Supervised training of the CPU-fast PoseNet on synthetic pairs and TartanAir P000 training frames (0-79).

Data: every pair goes through the normal-flow estimator used at inference (``flow``), then
:func:`nfvo.pose.posenet.nfnet_input`; targets V = t(T_rel) metres/frame and Omega = log R(T_rel) rad/frame in
the camera frame of the first image. Inputs are built once into memory (a few MB) and reused every epoch.
Validation frames (80-99) are never used here.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import inverse
from nfvo.geometry.motion import velocity_from_discrete

WORK_SIZE = (320, 240)


@dataclass
class PoseTrainConfig:
    synth_pairs: int = 2000
    real: str | None = None  # TartanAir-layout folder (P000)
    train_frames: tuple[int, int] = (0, 80)
    strides: tuple[int, ...] = (1, 2)
    flow: str = "dis-medium"
    epochs: int = 30
    batch: int = 32
    lr: float = 1e-3
    omega_weight: float = 1e4  # lambda of ||V - V~||^2 + lambda ||Omega - Omega~||^2 (Omega in rad)
    seed: int = 0
    threads: int = 2
    max_minutes: float | None = None
    meta: dict = field(default_factory=dict)


def _input(est, gray0, gray1, camera):
    from nfvo.pose.posenet import nfnet_input

    return nfnet_input(est(gray0, gray1), camera)


def build_examples(cfg: PoseTrainConfig, log: Callable[[str], None] = lambda s: None):
    """(inputs (M, 5, 96, 128) float32, targets (M, 6) float64 [V, Omega], source (M,) str)."""
    import cv2

    from nfvo.flow.infer import NormalFlowEstimator
    from nfvo.synth.dataset import SynthPairs

    est = NormalFlowEstimator(cfg.flow)
    xs, ys, src = [], [], []
    ds = SynthPairs(max(cfg.synth_pairs, 1), WORK_SIZE, seed=cfg.seed)
    t0 = time.perf_counter()
    for i in range(cfg.synth_pairs):
        d = ds[i]
        K = d["K"]
        cam = Camera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), *WORK_SIZE)
        xs.append(_input(est, d["image0"], d["image1"], cam))
        ys.append(np.concatenate([d["V"], d["Omega"]]))
        src.append("synth")
        if i % 200 == 0:
            log(f"synth {i}/{cfg.synth_pairs} ({time.perf_counter() - t0:.0f} s)")
    if cfg.real:
        from nfvo.io.sequences import open_sequence

        a, b = cfg.train_frames
        seq = open_sequence(cfg.real, start=a, stop=b, resize=WORK_SIZE[0])
        frames = list(seq.frames(depth=False))
        for s in cfg.strides:
            for f0, f1 in zip(frames[:-s], frames[s:], strict=True):
                V, Om = velocity_from_discrete((inverse(f0.gt_pose) @ f1.gt_pose)[None])
                for flip in (False, True):  # mirror augmentation: x -> -x
                    g0, g1 = f0.gray, f1.gray
                    cam = seq.camera
                    if flip:
                        g0, g1 = cv2.flip(g0, 1), cv2.flip(g1, 1)
                        cam = Camera(cam.fx, cam.fy, cam.width - 1 - cam.cx, cam.cy, cam.width, cam.height)
                    v, w = V[0].copy(), Om[0].copy()
                    if flip:
                        v[0], w[1], w[2] = -v[0], -w[1], -w[2]
                    xs.append(_input(est, g0, g1, cam))
                    ys.append(np.concatenate([v, w]))
                    src.append("real")
        log(f"real pairs: {sum(s == 'real' for s in src)}")
    return np.stack(xs).astype(np.float32), np.stack(ys), np.array(src)


@dataclass
class PoseTrainResult:
    checkpoint: Path
    epochs: int
    wall_s: float
    train_loss: float
    log: Path


def train_posenet(cfg: PoseTrainConfig, run_dir, log: Callable[[str], None] = lambda s: None) -> PoseTrainResult:
    """Train :class:`~nfvo.pose.posenet.NFPoseNet`; writes run_dir/posenet.pt and run_dir/log.csv."""
    import torch

    from nfvo.pose.posenet import OMEGA_UNIT, NFPoseNet, save_posenet

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    X, Y, src = build_examples(cfg, log)
    log(f"{len(X)} examples built in {time.perf_counter() - t0:.0f} s")
    X = torch.from_numpy(X)
    Y = torch.from_numpy(Y).float()
    model = NFPoseNet()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs)
    gen = torch.Generator().manual_seed(cfg.seed)
    lines = ["epoch,loss,v_rmse_m,omega_rmse_deg,seconds"]
    loss_value = float("nan")
    epoch = 0
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        perm = torch.randperm(len(X), generator=gen)
        tot, tv, tw, count = 0.0, 0.0, 0.0, 0
        for k in range(0, len(X), cfg.batch):
            idx = perm[k : k + cfg.batch]
            V, Om = model(X[idx])
            ev = ((V - Y[idx, :3]) ** 2).sum(1)
            ew = ((Om - Y[idx, 3:]) ** 2).sum(1)
            loss = (ev + cfg.omega_weight * ew).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
            tv += float(ev.detach().sum())
            tw += float(ew.detach().sum())
            count += len(idx)
        sched.step()
        loss_value = tot / count
        lines.append(f"{epoch},{loss_value:.6g},{np.sqrt(tv / count):.5f},"
                     f"{np.degrees(np.sqrt(tw / count)):.4f},{time.perf_counter() - t0:.0f}")
        log(lines[-1])
        if cfg.max_minutes is not None and time.perf_counter() - t0 > 60 * cfg.max_minutes:
            break
    (run / "log.csv").write_text("\n".join(lines) + "\n")
    meta = {**cfg.meta, "config": {k: v for k, v in asdict(cfg).items() if k != "meta"}, "epochs_done": epoch,
            "examples": {"synth": int((src == "synth").sum()), "real": int((src == "real").sum())},
            "omega_unit": OMEGA_UNIT, "train_loss": loss_value}
    ckpt = run / "posenet.pt"
    save_posenet(model.eval(), ckpt, json.loads(json.dumps(meta)))
    return PoseTrainResult(ckpt, epoch, time.perf_counter() - t0, loss_value, run / "log.csv")
