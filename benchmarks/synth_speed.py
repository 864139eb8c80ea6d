"""Training-data throughput: rendered pairs per second with all ground truth (target >= 50 pairs/s at 320x240).

Each pair is two analytic renders (exact depth, face ids, mip-mapped textures), the exact flow with its
occlusion mask, the docs/EVALUATION.md gradient, normal flow, gradient and evaluation masks, and photometric
nuisances - everything ``SynthPairs.__getitem__`` returns. Peer for scale: decoding a real TartanAir pair
(two PNGs + two depth .npy) and computing its ground truth from depth + pose with nfvo.flow.groundtruth,
when ../shared/data is present.

    .venv/bin/python benchmarks/synth_speed.py [--pairs 200] [--size 320x240] [--threads 1] [--repeat 1]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def _rate(fn, n: int, repeat: int = 1) -> tuple[float, float]:
    """Items per second (wall, CPU) over items 1..n, the best of ``repeat`` passes (a shared machine's load
    only ever slows a pass down)."""
    fn(0)  # warm-up: texture bank, caches
    best_wall = best_cpu = float("inf")
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        for i in range(1, n + 1):
            fn(i)
        best_wall, best_cpu = min(best_wall, time.perf_counter() - t), min(best_cpu, time.process_time() - c)
    return n / best_wall, n / best_cpu


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--repeat", type=int, default=1, help="passes over the same pairs; the best is reported")
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (a DataLoader worker uses 1)")
    args = ap.parse_args()
    import cv2

    cv2.setNumThreads(args.threads)
    from rich.console import Console
    from rich.table import Table

    from nfvo.synth.camera_paths import PROFILES
    from nfvo.synth.dataset import SynthPairs

    w, h = (int(v) for v in args.size.lower().split("x"))
    rows = []
    for profiles in [(p,) for p in PROFILES] + [PROFILES]:
        ds = SynthPairs(10 * args.pairs, (w, h), profiles=profiles, seed=1)
        rows.append(("+".join(profiles) if len(profiles) == 1 else "mixed (training default)",
                     *_rate(lambda i, ds=ds: ds[i], args.pairs, args.repeat)))
    data = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tartanair" / "P000"
    peer = None
    if data.is_dir():
        from nfvo.flow.groundtruth import TartanAirSequence

        seq = TartanAirSequence(data)

        def real(i):
            j = i % 79  # training split pairs only
            gt = seq.pair(j)
            return gt, seq.gray(j + 1)

        peer = _rate(real, min(args.pairs, 60), args.repeat)
    table = Table(title=f"synthetic pairs with all ground truth, {w}x{h}, OpenCV threads {args.threads}, "
                        f"{os.cpu_count()} CPUs, best of {args.repeat}", title_justify="left")
    for col in ("source", "pairs/s (wall)", "pairs/s (CPU)", "ms/pair", "vs real P000 decode+GT"):
        table.add_column(col, justify="right")
    for name, wall, cpu in rows:
        ratio = f"{wall / peer[0]:.2f}x" if peer else "-"
        table.add_row(name, f"{wall:.1f}", f"{cpu:.1f}", f"{1000 / wall:.1f}", ratio)
    if peer:
        table.add_row("real P000 640x480 decode + GT (peer)", f"{peer[0]:.1f}", f"{peer[1]:.1f}",
                      f"{1000 / peer[0]:.1f}", "1.00x")
    Console().print(table)
    ok = rows[-1][1] >= 50.0
    print(f"target >= 50 pairs/s (mixed, wall): {'met' if ok else 'NOT met'} ({rows[-1][1]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
