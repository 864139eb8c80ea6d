"""Whole-process wall time of `nfvo eval` (ATE + RPE + KITTI) against evo_ape + evo_rpe on KITTI_00.

Both sides do the same work in one run each: read the 4541-pose KITTI files, Sim(3)-align, ATE and
1-frame RPE (nfvo also the KITTI devkit metric); start-up included, output to /dev/null. Median of
--runs runs (default 5), interleaved so both see the same machine load.

    .venv/bin/python benchmarks/eval_speed.py [--runs N]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "trajectories"
BIN = Path(sys.executable).parent


def _time(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    gt, est = DATA / "KITTI_00_gt.txt", DATA / "KITTI_00_ORB.txt"
    if not gt.exists():
        print(f"skipped: {gt} not present")
        return 0
    nfvo = [str(BIN / "nfvo"), "eval", str(est), str(gt), "--align", "sim3", "--kitti", "--json"]
    evo = [
        [str(BIN / "evo_ape"), "kitti", str(gt), str(est), "-as", "--no_warnings"],
        [str(BIN / "evo_rpe"), "kitti", str(gt), str(est), "-as", "-r", "trans_part", "--delta", "1", "--no_warnings"],
        [str(BIN / "evo_rpe"), "kitti", str(gt), str(est), "-as", "-r", "angle_deg", "--delta", "1", "--no_warnings"],
    ]
    _time(nfvo)  # warm the file cache and .pyc files for both
    for cmd in evo:
        _time(cmd)
    ours, theirs, ape, rpe_t, rpe_r = [], [], [], [], []
    for _ in range(args.runs):
        ours.append(_time(nfvo))
        times = [_time(cmd) for cmd in evo]
        ape.append(times[0])
        rpe_t.append(times[1])
        rpe_r.append(times[2])
        theirs.append(times[0] + times[1])
    med = statistics.median
    print(f"KITTI_00 ({sum(1 for _ in gt.open())} poses), whole-process wall time, median of {args.runs} runs")
    print(f"{'command':58s} {'seconds':>8s}")
    print(f"{'nfvo eval --align sim3 --kitti (ATE + RPE t/r + KITTI)':58s} {med(ours):8.3f}")
    print(f"{'evo_ape kitti -as':58s} {med(ape):8.3f}")
    print(f"{'evo_rpe kitti -as -r trans_part --delta 1':58s} {med(rpe_t):8.3f}")
    print(f"{'evo_rpe kitti -as -r angle_deg --delta 1':58s} {med(rpe_r):8.3f}")
    print(f"{'evo_ape + evo_rpe (trans)':58s} {med(theirs):8.3f}")
    print(f"{'ratio nfvo / (evo_ape + evo_rpe)':58s} {med(ours) / med(theirs):8.3f}   (goal <= 0.5)")
    full = [a + b + c for a, b, c in zip(ape, rpe_t, rpe_r, strict=True)]
    print(f"{'ratio nfvo / (evo_ape + both evo_rpe)':58s} {med(ours) / med(full):8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
