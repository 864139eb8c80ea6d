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
    textures: str | None = None  # real images the synthetic pairs crop textures from (None: procedural only)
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
    ds = SynthPairs(max(cfg.synth_pairs, 1), WORK_SIZE, seed=cfg.seed, data_dir=cfg.textures)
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

    from nfvo.pose.posenet import OMEGA_UNIT, NFPoseNet

    run, t0 = _start(cfg, run_dir)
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
    meta = {**cfg.meta, "config": {k: v for k, v in asdict(cfg).items() if k != "meta"}, "epochs_done": epoch,
            "examples": {"synth": int((src == "synth").sum()), "real": int((src == "real").sum())},
            "omega_unit": OMEGA_UNIT, "train_loss": loss_value}
    return _finish(run, model, meta, lines, epoch, loss_value, t0)


def _start(cfg, run_dir) -> tuple[Path, float]:
    """Seed torch, set its threads, make ``run_dir``; returns it and the start time (perf_counter s)."""
    import torch

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    return run, time.perf_counter()


def _finish(run: Path, model, meta: dict, lines: list[str], epoch: int, loss_value: float,
            t0: float) -> PoseTrainResult:
    """Write run/log.csv (``lines``) and run/posenet.pt (``model`` in eval mode, JSON-safe ``meta``)."""
    from nfvo.pose.posenet import save_posenet

    (run / "log.csv").write_text("\n".join(lines) + "\n")
    ckpt = run / "posenet.pt"
    save_posenet(model.eval(), ckpt, json.loads(json.dumps(meta, default=str)))
    return PoseTrainResult(ckpt, epoch, time.perf_counter() - t0, loss_value, run / "log.csv")


# ------------------------------------------------------------------------------------- self-supervised refinement
# The paper's refinement stage (Self-Supervised Refinement, Eq. refloss): PoseNet's coarse pose P_c = (V_c, Omega_c)
# starts the cheirality layer, whose solution P_r = (V_r, Omega_r) (a function of the frozen normal flow only) gives
# the per-pixel inverse depth  1/Z = (n - (g.B) Omega_r) / ((g.A) V_r);  the upper-level loss is the normal-flow
# residual of the coarse pose under that depth,
#
#     E = rho( (n - 1/Z (g.A) V_c - (g.B) Omega_c) / s ),   s = median |n|,
#
# in which P_c appears explicitly, so the gradient reaches PoseNet directly (P_r is treated as given: nothing
# upstream of it is trained). Robust form: only pixels with |(g.A) V_r| >= min_ga |g.A| and 1/Z > 0, 1/Z clipped
# at clip_inv_depth x its median, a Huber rho, V_c on the unit sphere (V_r has no scale) and |V_c| kept at the
# supervised network's own |V| (self-distillation: no ground truth enters the loss). Pairs the layer calls
# unreliable, or whose solution left the rotation trust region around PoseNet's Omega, are left out of the batch.


@dataclass
class RefineConfig:
    init_weights: str | None = None  # supervised checkpoint (None: shipped)
    synth_pairs: int = 500
    real: str | None = None
    textures: str | None = None  # real images the synthetic pairs crop textures from (None: procedural only)
    train_frames: tuple[int, int] = (0, 80)
    strides: tuple[int, ...] = (1, 2)
    flow: str = "dis-medium"
    pixels: int = 1000  # per pair, for the layer and the loss
    keep: float = 0.5
    epochs: int = 8
    batch: int = 32
    lr: float = 1e-4
    max_iter: int = 30
    penalty: str = "hinge2"
    max_rotation_change: float = 2.0  # deg/frame, trust region of Omega_r around Omega_c
    min_ga: float = 0.1
    clip_inv_depth: float = 10.0
    huber: float = 0.5
    scale_weight: float = 1.0
    seed: int = 0
    threads: int = 2
    max_minutes: float | None = None
    meta: dict = field(default_factory=dict)


@dataclass
class PairSet:
    """Pairs ready for PoseNet and the layer: X (M, 5, 96, 128); n (M, P), g (M, P, 2), xy (M, P, 2), w (M, P)
    (weight 0 = padding); Y (M, 6) ground truth [V, Omega] (evaluation only); src (M,) ``synth`` / ``real``."""

    X: np.ndarray
    n: np.ndarray
    g: np.ndarray
    xy: np.ndarray
    w: np.ndarray
    Y: np.ndarray
    src: np.ndarray

    def save(self, path) -> None:
        np.savez_compressed(path, **asdict(self))

    @classmethod
    def load(cls, path) -> PairSet:
        d = np.load(path)
        return cls(**{k: d[k] for k in ("X", "n", "g", "xy", "w", "Y", "src")})


def iter_pairs(synth_pairs: int, synth_seed: int, real: str | None, frames: tuple[int, int],
               strides: tuple[int, ...], flip: bool = True, textures: str | None = None):
    """(gray0, gray1, camera, V (3,), Omega (3,), source) of synthetic pairs (textures cropped from the real
    images in ``textures``, procedural only when None) and a TartanAir-layout sequence."""
    import cv2

    if synth_pairs:
        from nfvo.synth.dataset import SynthPairs

        ds = SynthPairs(max(synth_pairs, 1), WORK_SIZE, seed=synth_seed, data_dir=textures)
        for i in range(synth_pairs):
            d = ds[i]
            K = d["K"]
            cam = Camera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), *WORK_SIZE)
            yield d["image0"], d["image1"], cam, np.asarray(d["V"], np.float64), np.asarray(d["Omega"]), "synth"
    if real:
        from nfvo.io.sequences import open_sequence

        a, b = frames
        seq = open_sequence(real, start=a, stop=b, resize=WORK_SIZE[0])
        fr = list(seq.frames(depth=False))
        for s in strides:
            for f0, f1 in zip(fr[:-s], fr[s:], strict=True):
                V, Om = velocity_from_discrete((inverse(f0.gt_pose) @ f1.gt_pose)[None])
                for mirror in (False, True) if flip else (False,):
                    g0, g1, cam = f0.gray, f1.gray, seq.camera
                    v, w = V[0].copy(), Om[0].copy()
                    if mirror:
                        g0, g1 = cv2.flip(g0, 1), cv2.flip(g1, 1)
                        cam = Camera(cam.fx, cam.fy, cam.width - 1 - cam.cx, cam.cy, cam.width, cam.height)
                        v[0], w[1], w[2] = -v[0], -w[1], -w[2]
                    yield g0, g1, cam, v, w, "real"


def build_pairset(pairs, flow: str = "dis-medium", pixels: int = 1000, keep: float = 0.5, score: str = "gradient",
                  log: Callable[[str], None] = lambda s: None) -> PairSet:
    """A :class:`PairSet` from :func:`iter_pairs` through one normal-flow method."""
    from nfvo.flow.infer import NormalFlowEstimator
    from nfvo.pose.posenet import nfnet_input
    from nfvo.pose.sampling import sample_pixels

    est = NormalFlowEstimator(flow)
    X, N, G, XY, W, Y, S = [], [], [], [], [], [], []
    t0 = time.perf_counter()
    for i, (g0, g1, cam, V, Om, src) in enumerate(pairs):
        nf = est(g0, g1)
        X.append(nfnet_input(nf, cam))
        smp = sample_pixels(nf, cam, max_pixels=pixels, keep=keep, score=score, seed=i)
        k = len(smp)
        pad = pixels - k
        N.append(np.pad(smp.n, (0, pad)))
        G.append(np.pad(smp.g, ((0, pad), (0, 0)), constant_values=0.6))  # any unit-ish vector: weight 0
        XY.append(np.pad(smp.xy, ((0, pad), (0, 0))))
        W.append(np.pad(np.ones(k, np.float32), (0, pad)))
        Y.append(np.concatenate([V, Om]))
        S.append(src)
        if i % 200 == 0:
            log(f"pairs {i} ({time.perf_counter() - t0:.0f} s)")
    return PairSet(np.stack(X).astype(np.float32), np.stack(N).astype(np.float32), np.stack(G).astype(np.float32),
                   np.stack(XY).astype(np.float32), np.stack(W).astype(np.float32), np.stack(Y), np.array(S))


def _rows_torch(g, xy):
    gx, gy, x, y = g[..., 0], g[..., 1], xy[..., 0], xy[..., 1]
    a = torch_stack([-gx, -gy, gx * x + gy * y])
    b = torch_stack([gx * x * y + gy * (y * y + 1), -gx * (x * x + 1) - gy * x * y, gx * y - gy * x])
    return a, b


def torch_stack(parts):
    import torch

    return torch.stack(parts, -1)


def solve_layer(n, g, xy, w, V0, Om0, *, max_iter: int = 30, penalty: str = "hinge2", limit_deg: float | None = 2.0):
    """The cheirality layer from (V0, Omega0) on a batch (no grad): (V_r (B, 3) unit, Omega_r (B, 3), ok (B,) bool)
    with ok = reliable, not degenerate, finite and (limit_deg) within the rotation trust region around Omega0."""
    import torch

    from nfvo.pose.cheirality import LayerOptions, cheirality_pose
    from nfvo.pose.penalties import get_penalty

    with torch.no_grad():
        res = cheirality_pose(n, g, xy, V0, Om0, weights=w,
                              options=LayerOptions(get_penalty(penalty), max_iter=max_iter))
    ok = res.reliable & ~res.degenerate & torch.isfinite(res.V).all(1) & torch.isfinite(res.Omega).all(1)
    if limit_deg is not None:
        ok &= torch.linalg.norm(res.Omega - Om0, dim=1) <= np.radians(limit_deg)
    return res.V.float(), res.Omega.float(), ok


def refine_loss(V, Om, Vr, Omr, n, g, xy, w, *, min_ga: float = 0.1, clip_inv_depth: float = 10.0,
                huber: float = 0.5):
    """Per-pair upper-level loss (B,) of the coarse pose (V, Om) given the layer's (Vr unit, Omr); see above."""
    import torch

    a, b = _rows_torch(g, xy)
    aVr = (a * Vr[:, None]).sum(-1)
    derot = n - (b * Omr[:, None]).sum(-1)
    sel = (w > 0) & (aVr.abs() >= min_ga * a.norm(dim=-1)) & (derot * aVr > 0)
    inv_z = torch.where(sel, derot / torch.where(sel, aVr, torch.ones_like(aVr)), torch.zeros_like(aVr))
    nan = torch.full_like(inv_z, float("nan"))
    med = torch.nan_to_num(torch.nanmedian(torch.where(sel, inv_z, nan), dim=1).values, nan=1.0)
    inv_z = torch.minimum(inv_z, clip_inv_depth * med[:, None])
    Vc = V / V.norm(dim=1, keepdim=True).clamp(min=1e-9)
    nhat = inv_z * (a * Vc[:, None]).sum(-1) + (b * Om[:, None]).sum(-1)
    s = torch.nan_to_num(torch.nanmedian(torch.where(w > 0, n.abs(), nan), dim=1).values, nan=1.0)
    r = (n - nhat) / s.clamp(min=1e-9)[:, None]
    rho = torch.nn.functional.huber_loss(r, torch.zeros_like(r), reduction="none", delta=huber)
    selw = sel.float()
    return (rho * selw).sum(1) / selw.sum(1).clamp(min=1.0), sel.float().mean(1)


def refine_posenet(cfg: RefineConfig, run_dir, log: Callable[[str], None] = lambda s: None,
                   data: PairSet | None = None) -> PoseTrainResult:
    """Self-supervised refinement of a supervised PoseNet; writes run_dir/posenet.pt and run_dir/log.csv."""
    import torch

    from nfvo.pose.posenet import OMEGA_UNIT, load_posenet

    run, t0 = _start(cfg, run_dir)
    pred = load_posenet(cfg.init_weights)
    model = pred.model
    if data is None:
        pairs = iter_pairs(cfg.synth_pairs, cfg.seed, cfg.real, cfg.train_frames, cfg.strides,
                           textures=cfg.textures)
        data = build_pairset(pairs, cfg.flow, cfg.pixels, cfg.keep, log=log)
    log(f"{len(data.X)} pairs built in {time.perf_counter() - t0:.0f} s")
    X = torch.from_numpy(data.X)
    n, g, xy, w = (torch.from_numpy(a) for a in (data.n, data.g, data.xy, data.w))
    model.eval()  # BatchNorm statistics stay those of the supervised stage
    with torch.no_grad():
        speed0 = torch.cat([model(X[k : k + 128])[0].norm(dim=1) for k in range(0, len(X), 128)])
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    lines = ["epoch,loss,used_pairs,used_pixels,seconds"]
    loss_value, epoch = float("nan"), 0
    for epoch in range(1, cfg.epochs + 1):
        perm = torch.randperm(len(X), generator=gen)
        tot, used, pix, count = 0.0, 0, 0.0, 0
        for k in range(0, len(X), cfg.batch):
            idx = perm[k : k + cfg.batch]
            V, Om = model(X[idx])
            Vr, Omr, ok = solve_layer(n[idx], g[idx], xy[idx], w[idx], V.detach(), Om.detach(),
                                      max_iter=cfg.max_iter, penalty=cfg.penalty, limit_deg=cfg.max_rotation_change)
            if not bool(ok.any()):
                continue
            e, frac = refine_loss(V[ok], Om[ok], Vr[ok], Omr[ok], n[idx][ok], g[idx][ok], xy[idx][ok], w[idx][ok],
                                  min_ga=cfg.min_ga, clip_inv_depth=cfg.clip_inv_depth, huber=cfg.huber)
            es = (V[ok].norm(dim=1) - speed0[idx][ok]) ** 2
            loss = (e + cfg.scale_weight * es).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(e.detach().sum())
            used += int(ok.sum())
            pix += float(frac.sum())
            count += len(idx)
            if cfg.max_minutes is not None and time.perf_counter() - t0 > 60 * cfg.max_minutes:
                break
        loss_value = tot / max(used, 1)
        lines.append(f"{epoch},{loss_value:.6g},{used / max(count, 1):.3f},{pix / max(used, 1):.3f},"
                     f"{time.perf_counter() - t0:.0f}")
        log(lines[-1])
        if cfg.max_minutes is not None and time.perf_counter() - t0 > 60 * cfg.max_minutes:
            break
    meta = {**pred.meta, **cfg.meta, "stage": "refine",
            "refine_config": {k: v for k, v in asdict(cfg).items() if k != "meta"}, "refine_epochs_done": epoch,
            "refine_examples": {"synth": int((data.src == "synth").sum()), "real": int((data.src == "real").sum())},
            "omega_unit": OMEGA_UNIT, "refine_loss": loss_value}
    return _finish(run, model, meta, lines, epoch, loss_value, t0)


def heldout_errors(predictor, data: PairSet, *, max_iter: int = 40, limit_deg: float = 2.0) -> dict:
    """Median translation-direction error (deg; pairs moving >= 1 cm) and rotation error (deg/frame, |dOmega|) of
    PoseNet alone and of the layer started from it (trust region ``limit_deg``, PoseNet's pose where it fails),
    per source and overall."""
    import torch

    X = torch.from_numpy(data.X).to(predictor.device)
    with torch.inference_mode():
        outs = [predictor.model(X[k : k + 128]) for k in range(0, len(X), 128)]
    V = torch.cat([o[0] for o in outs]).double().cpu()
    Om = torch.cat([o[1] for o in outs]).double().cpu()
    n, g, xy, w = (torch.from_numpy(a) for a in (data.n, data.g, data.xy, data.w))
    Vr, Omr, ok = [], [], []
    for k in range(0, len(X), 64):
        a, b, c = solve_layer(n[k : k + 64], g[k : k + 64], xy[k : k + 64], w[k : k + 64], V[k : k + 64].float(),
                              Om[k : k + 64].float(), max_iter=max_iter, limit_deg=limit_deg)
        Vr.append(a.double()), Omr.append(b.double()), ok.append(c)
    Vr, Omr, ok = torch.cat(Vr), torch.cat(Omr), torch.cat(ok)
    Vl = torch.where(ok[:, None], Vr, V)
    Oml = torch.where(ok[:, None], Omr, Om)
    Y = torch.from_numpy(data.Y)

    def errs(Ve, Oe, sel):
        moving = sel & (Y[:, :3].norm(dim=1) >= 0.01)
        cos = torch.nn.functional.cosine_similarity(Ve[moving], Y[moving, :3], dim=1).clamp(-1, 1)
        d = torch.rad2deg(torch.arccos(cos))
        r = torch.rad2deg(torch.linalg.norm(Oe[sel] - Y[sel, 3:], dim=1))
        return {"dir_med": float(d.median()) if len(d) else float("nan"),
                "rot_med": float(r.median()) if len(r) else float("nan"), "pairs": int(sel.sum())}

    out = {}
    for name in ("all", *sorted(set(data.src.tolist()))):
        sel = torch.ones(len(X), dtype=torch.bool) if name == "all" else torch.from_numpy(data.src == name)
        out[name] = {"posenet": errs(V, Om, sel), "layer": errs(Vl, Oml, sel),
                     "layer_ok": float(ok[sel].float().mean())}
    return out
