"""Robustness of pose to noisy motion fields (the paper's Fig. "robustness"), on a rendered synthetic drive.

A driving path (nfvo.synth: canyon scene, smooth random trajectory with its pure-rotation stretches) is
rendered pair by pair with the instantaneous motion field (``model="instantaneous"``), so that at noise 0 the
normal flow is exactly the paper's formula. At N gradient pixels per pair (grad_mask, random subset) additive
uniform noise is injected along the gradient direction only, eps in {0, 5, 10, 15, 20} %:

  (a) cheirality on normal flow        n' = n + U(-eps, eps) |n|
  (b) cheirality on optical flow       u' = u + U(-eps, eps) |u| g, then n' = u'.g   ("Cheirality-OF")
  (c) epipolar on that optical flow    u'                                            ("BiLevelOpt")
  (d) the paper's layer taken literally on (a)'s input: negative GELU, alternating L-BFGS (every k-th pair)

The start of every pair is the truth perturbed (V rotated by --start-deg, Omega off by 0.02 x start in a
random direction), like a PoseNet prior. Per-pair errors (docs/EVALUATION.md): translation-direction angle (deg,
pairs moving > 1 cm) and rotation angle of R_est^-1 R_gt (deg/frame), medians. Whole drive: the estimated
increments (Omega, V scaled by the true |t|, i.e. the metric scale is given) are chained and scored with the
KITTI devkit metric on segments of 10-80 m (the drive is too short for 100-800 m): t_rel (%), r_rel (deg/100 m).

    .venv/bin/python benchmarks/robustness.py [--frames 100] [--pixels 10000] [--size 640x480]
        [--paper-every 5] [--out benchmarks/out/robustness.png] [--threads 2]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

NOISE = (0.0, 0.05, 0.10, 0.15, 0.20)
METHODS = ("cheirality-NF", "cheirality-OF", "epipolar-OF", "paper-NF")


def render_drive(frames: int, size: tuple[int, int], pixels: int, seed: int):
    """Pixels (xy calibrated, g, n, u calibrated) and the truth of each pair of a rendered drive."""
    from nfvo.geometry.camera import Camera
    from nfvo.synth.camera_paths import make_path
    from nfvo.synth.render import render_pair
    from nfvo.synth.scenes import make_scene
    from nfvo.synth.textures import make_bank

    rng = np.random.default_rng(seed)
    path = make_path("driving", frames + 1, rng)
    bank = make_bank(seed, 24, data_dir=None)
    scene = make_scene("canyon", path.poses[:, :3, 3], rng, len(bank), path.focus)
    cam = Camera.from_fov(80.0, *size)
    grid = cam.calibrated_grid()
    pairs = []
    for k in range(frames):
        p = render_pair(scene, bank, cam, path.poses[k], path.poses[k + 1], model="instantaneous")
        idx = np.flatnonzero(p.grad_mask.ravel())
        idx = rng.choice(idx, size=min(pixels, len(idx)), replace=False)
        g = p.grad.reshape(-1, 2)[idx].astype(np.float64)
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        u = p.flow.reshape(-1, 2)[idx].astype(np.float64) / np.array([cam.fx, cam.fy])
        pairs.append(dict(xy=grid.reshape(-1, 2)[idx], g=g, u=u, n=(u * g).sum(1), T_rel=p.T_rel,
                          V=p.V.astype(np.float64), Omega=p.Omega.astype(np.float64)))
    return pairs, path


def stack(pairs, key, count):
    """(B, count, ...) array of ``key``, pairs with fewer pixels padded (and masked)."""
    out = np.zeros((len(pairs), count, *pairs[0][key].shape[1:]))
    for i, p in enumerate(pairs):
        out[i, : len(p[key])] = p[key]
    return out


def starts(pairs, start_deg: float, seed: int):
    rng = np.random.default_rng(seed)
    V0, Om0 = [], []
    a = math.radians(start_deg)
    for p in pairs:
        speed = np.linalg.norm(p["V"])
        V = p["V"] / speed if speed > 1e-9 else np.array([0.0, 0.0, 1.0])  # pure rotation: any direction
        axis = np.cross(V, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        V0.append(V * math.cos(a) + np.cross(axis, V) * math.sin(a))
        d = rng.normal(size=3)
        Om0.append(p["Omega"] + d / np.linalg.norm(d) * 0.02 * a)
    return np.array(V0), np.array(Om0)


def pair_errors(V, Om, pairs):
    """Translation-direction error (deg; NaN where the truth moves < 1 cm) and rotation error (deg/frame)."""
    from nfvo.geometry.lie import so3_exp

    te, re = [], []
    for v, o, p in zip(V, Om, pairs, strict=True):
        t = p["V"]
        moving = np.linalg.norm(t) > 0.01
        c = float(np.dot(v, t) / (np.linalg.norm(v) * np.linalg.norm(t) + 1e-300))
        te.append(math.degrees(math.acos(min(1.0, max(-1.0, c)))) if moving else math.nan)
        R = so3_exp(o[None])[0].T @ p["T_rel"][:3, :3]
        re.append(math.degrees(math.acos(min(1.0, max(-1.0, (np.trace(R) - 1) / 2)))))
    return np.array(te), np.array(re)


def drive_metric(V, Om, pairs, path):
    """KITTI t_rel (%) / r_rel (deg/100 m) of the chained estimate, metric scale from the truth."""
    from nfvo.geometry.motion import discrete_from_velocity
    from nfvo.metrics.kitti import kitti_metric

    T = [np.eye(4)]
    for v, o, p in zip(V, Om, pairs, strict=True):
        step = discrete_from_velocity((v / max(np.linalg.norm(v), 1e-12) * np.linalg.norm(p["T_rel"][:3, 3]))[None],
                                      o[None])[0]
        T.append(T[-1] @ step)
    gt = path.poses[: len(T)]
    res = kitti_metric(np.array(T), gt, step=5, lengths=(10, 20, 40, 80))
    return res.t_rel, res.r_rel


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--pixels", type=int, default=10_000)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--start-deg", type=float, default=5.0)
    ap.add_argument("--paper-every", type=int, default=5, help="run the (slow) literal paper layer on every k-th pair")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/out/robustness.png")
    args = ap.parse_args()

    import torch
    from rich.console import Console
    from rich.table import Table

    from nfvo.pose import cheirality_pose, epipolar_pose
    from nfvo.pose.cheirality import LayerOptions
    from nfvo.pose.penalties import Gelu

    torch.set_num_threads(args.threads)
    console = Console(width=150)
    w, h = (int(s) for s in args.size.split("x"))
    t0 = time.perf_counter()
    pairs, path = render_drive(args.frames, (w, h), args.pixels, args.seed)
    console.print(f"rendered {len(pairs)} pairs at {w}x{h} in {time.perf_counter() - t0:.1f} s; "
                  f"pixels/pair {min(len(p['n']) for p in pairs)}-{max(len(p['n']) for p in pairs)}")
    N = max(len(p["n"]) for p in pairs)
    mask = torch.from_numpy(stack([dict(m=np.ones(len(p["n"]))) for p in pairs], "m", N) > 0)
    xy, g = (torch.from_numpy(stack(pairs, k, N)).float() for k in ("xy", "g"))
    n_true, u_true = (torch.from_numpy(stack(pairs, k, N)) for k in ("n", "u"))
    V0, Om0 = (torch.from_numpy(a).float() for a in starts(pairs, args.start_deg, args.seed + 1))
    noise_rng = torch.Generator().manual_seed(args.seed + 2)
    sub = list(range(0, len(pairs), max(1, args.paper_every)))

    rows = {}  # (method, eps) -> (median te, median re, t_rel, r_rel, ms/pair)
    for eps in NOISE:
        unif = lambda: 2 * torch.rand(n_true.shape, generator=noise_rng, dtype=torch.float64) - 1  # noqa: E731
        n_nf = (n_true + eps * unif() * n_true.abs()).float()
        u_of = u_true + (eps * unif() * u_true.norm(dim=-1))[..., None] * g.double()
        n_of = (u_of * g.double()).sum(-1).float()
        runs = {
            "cheirality-NF": lambda: cheirality_pose(n_nf, g, xy, V0, Om0, mask=mask),  # noqa: B023
            "cheirality-OF": lambda: cheirality_pose(n_of, g, xy, V0, Om0, mask=mask),  # noqa: B023
            "epipolar-OF": lambda: epipolar_pose(u_of.float(), xy, V0, Om0, mask=mask),  # noqa: B023
            "paper-NF": lambda: cheirality_pose(n_nf[sub], g[sub], xy[sub], V0[sub], Om0[sub], mask=mask[sub],  # noqa: B023
                                                options=LayerOptions(Gelu(), method="paper")),
        }
        for name, run in runs.items():
            t = time.perf_counter()
            res = run()
            ms = (time.perf_counter() - t) * 1000 / len(res.V)
            which = [pairs[i] for i in sub] if name == "paper-NF" else pairs
            Ve, Oe = res.V.double().numpy(), res.Omega.double().numpy()
            te, re = pair_errors(Ve, Oe, which)
            tr = drive_metric(Ve, Oe, pairs, path) if name != "paper-NF" else (math.nan, math.nan)
            rows[name, eps] = (np.nanmedian(te), np.median(re), *tr, ms, float(res.reliable.float().mean()))
            console.print(f"eps {eps:.0%} {name:14s} te {rows[name, eps][0]:6.2f} deg  re {rows[name, eps][1]:.4f} "
                          f"deg/frame  {ms:.0f} ms/pair", highlight=False)

    table = Table(title=f"Pose vs noise on a synthetic drive ({len(pairs)} pairs, {N} px/pair, start "
                        f"{args.start_deg:g} deg off; medians)")
    for col in ("method", "noise", "t-dir err (deg)", "rot err (deg/frame)", "t_rel (%)", "r_rel (deg/100m)",
                "reliable", "ms/pair"):
        table.add_column(col, justify="right")
    for name in METHODS:
        for eps in NOISE:
            te, re, trel, rrel, ms, rel = rows[name, eps]
            table.add_row(name, f"{eps:.0%}", f"{te:.2f}", f"{re:.4f}", f"{trel:.2f}", f"{rrel:.2f}",
                          f"{rel:.0%}", f"{ms:.0f}")
    console.print(table)
    console.print(f"(paper-NF on every {args.paper_every}th pair; no drive metric)" if args.paper_every > 1 else "")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    x = [100 * e for e in NOISE]
    for name in METHODS:
        for ax, k in zip(axes, range(4), strict=True):
            ax.plot(x, [rows[name, e][k] for e in NOISE], "o-", label=name)
    for ax, lab in zip(axes, ("translation direction error (deg)", "rotation error (deg/frame)", "t_rel (%)",
                              "r_rel (deg/100 m)"), strict=True):
        ax.set_xlabel("noise eps (% of magnitude)")
        ax.set_title(lab, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from nfvo.io.files import atomic_path

    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    console.print(f"plot: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
