"""Speed of the cheirality layer: ms per pair at N pixels, B = 1 and batched, against the paper's literal layer.

Synthetic normal flow, exact by construction (random pixels in a 90 degree field of view, depths 1-20 m, random
unit gradients, a random pose per pair), optionally with uniform noise; the start is the truth perturbed by
--start-deg (a good PoseNet-like prior). Reported: median wall time and median process CPU time per pair
over --repeats runs after a warm-up (CPU time is the steadier figure on a shared machine), mean LM
iterations, accuracy, and the ratio to the peer: the paper's layer (negative GELU, alternating L-BFGS with
strong Wolfe, 300 iterations), measured on --peer-pairs pairs in the same run.

    .venv/bin/python benchmarks/cheirality_speed.py [--pixels 10000] [--batch 16] [--threads 2]
        [--start-deg 1] [--noise 0] [--repeats 5] [--peer-pairs 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time


def scene(B, N, start_deg, noise, seed, device):
    from nfvo.synth.points import random_motion_problem

    p = random_motion_problem(B, N, start_deg=start_deg, noise=noise, seed=seed)
    return [t.float().to(device) for t in (p.n, p.g, p.xy, p.V0, p.Omega0)], p.V, p.Omega


def timed(fn, repeats):
    """Median wall and CPU seconds of fn() over ``repeats`` runs after one warm-up, and its last result."""
    import torch

    res = fn()
    walls, cpus = [], []
    for _ in range(repeats):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t, c = time.perf_counter(), time.process_time()
        res = fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus), res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pixels", type=int, default=10_000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--start-deg", type=float, default=1.0)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--peer-pairs", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()

    import os

    import torch
    from rich.console import Console
    from rich.table import Table

    from nfvo.pose import cheirality_pose
    from nfvo.pose.cheirality import LayerOptions
    from nfvo.pose.penalties import Gelu

    torch.set_num_threads(args.threads)
    console = Console(width=140)
    B, N = args.batch, args.pixels
    (n, g, xy, V0, Om0), V, Om = scene(B, N, args.start_deg, args.noise, 0, args.device)

    def err(res, idx):
        Ve = res.V.double().cpu()
        te = torch.rad2deg(torch.arccos((Ve * V[idx]).sum(1).clamp(-1, 1)))
        re = torch.rad2deg((res.Omega.double().cpu() - Om[idx]).norm(dim=1))
        return float(te.median()), float(re.median())

    rows = []
    # ours, one pair at a time: median over pairs of the per-pair medians
    per = [timed(lambda i=i: cheirality_pose(n[i:i + 1], g[i:i + 1], xy[i:i + 1], V0[i:i + 1], Om0[i:i + 1]),
                 args.repeats) for i in range(B)]
    wall1 = statistics.median(p[0] for p in per) * 1000
    cpu1 = statistics.median(p[1] for p in per) * 1000
    its1 = statistics.mean(float(p[2].iterations[0]) for p in per)
    te = statistics.median(err(p[2], [i])[0] for i, p in enumerate(per))
    re = statistics.median(err(p[2], [i])[1] for i, p in enumerate(per))
    rows.append(("ours (LM, hinge2)", 1, wall1, cpu1, its1, te, re))
    wallB, cpuB, resB = timed(lambda: cheirality_pose(n, g, xy, V0, Om0), args.repeats)
    rows.append(("ours (LM, hinge2)", B, wallB * 1000 / B, cpuB * 1000 / B, float(resB.iterations.float().mean()),
                 *err(resB, slice(None))))
    k = max(1, min(args.peer_pairs, B))
    sl = slice(0, k)
    paper = LayerOptions(Gelu(), method="paper")
    wallP, cpuP, resP = timed(lambda: cheirality_pose(n[sl], g[sl], xy[sl], V0[sl], Om0[sl], options=paper), 1)
    rows.append(("paper (GELU, L-BFGS)", k, wallP * 1000 / k, cpuP * 1000 / k,
                 float(resP.iterations.float().mean()), *err(resP, sl)))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    table = Table(title=f"Cheirality layer, N = {N} px, start {args.start_deg:g} deg off, noise {args.noise:.0%}, "
                        f"{args.device}, torch threads {args.threads}, load average {load:.1f}")
    for col in ("solver", "B", "wall ms/pair", "CPU ms/pair", "iterations", "t-dir err (deg)", "rot err (deg/frame)",
                "wall ratio vs paper"):
        table.add_column(col, justify="right")
    peer = rows[-1][2]
    for name, b, wall, cpu, its, te, re in rows:
        table.add_row(name, str(b), f"{wall:.1f}", f"{cpu:.1f}", f"{its:.1f}", f"{te:.3f}", f"{re:.4f}",
                      f"{peer / wall:.0f}x faster" if wall < peer else "1x")
    console.print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
