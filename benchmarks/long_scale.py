"""How the trajectory's scale holds over a long rendered stop-and-go drive: the median estimated / true step of
every block of 100 frames, over the first block's, for the default window and for ``scale=direct``.

The drive is rendered once (``nfvo synth``'s driving profile with the stop-and-go speed profile, cached under
benchmarks/out/suite/) on a seed no default was chosen on. Each method tracks it in this process with the
suite's TrackConfig overrides; the table gives each block's ratio, the range of the ratios, the Sim(3) ATE and the
frames/s of the run; the plot (``--plot``, default docs/long_scale.png) draws the block ratios against the frame.
A block's ratio counts its moving pairs only (true step above ``MOVING_M``): a stop has no step to measure.

    .venv/bin/python benchmarks/long_scale.py [--frames 2000] [--size 320x240] [--seed 202]
        [--methods window,direct] [--plot docs/long_scale.png]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from _suite import BAND, OUT, SUITE, plot_blocks, render, step_blocks

ROOT = Path(__file__).resolve().parents[1]
BLOCK = 100  # frames per block
MOVING_M = 0.05  # metres: a pair moving less than this (a stop, the start from rest) has no step to compare
METHODS = {"window": {}, "direct": {"scale": "direct"}}


def run(seq, sets: dict, out: Path) -> dict:
    from nfvo.io.trajectory import from_poses, read_trajectory
    from nfvo.metrics.evaluate import EvalOptions, evaluate
    from nfvo.pipeline.config import TrackConfig
    from nfvo.pipeline.track import track

    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    track(seq, out, TrackConfig(**sets))
    wall = time.perf_counter() - t0
    poses = read_trajectory(out, "tum").poses
    res = evaluate(from_poses(seq.timestamps[:len(poses)], poses), seq.ground_truth, EvalOptions())
    blocks = step_blocks(poses[:, :3, 3], seq.ground_truth.poses[:, :3, 3], BLOCK, MOVING_M, min_pairs=6)
    ratios = [r for _, r in blocks]
    return {"blocks": blocks, "min": min(ratios), "max": max(ratios), "ate": res.ate.rmse,
            "fps": len(poses) / wall, "frames": len(poses)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--seed", type=int, default=202)
    ap.add_argument("--methods", default="window,direct")
    ap.add_argument("--plot", default=str(ROOT / "docs" / "long_scale.png"))
    a = ap.parse_args()
    from nfvo.io.sequences import open_sequence

    size = tuple(int(x) for x in a.size.split("x"))
    args = {"profile": "driving", "frames": a.frames, "size": size, "seed": a.seed, "speed_profile": "stop-and-go"}
    path = SUITE / f"long_driving_seed{a.seed}_stop-and-go_{a.frames}f_{a.size}"
    if not path.is_dir():
        render(path, args)
    seq = open_sequence(path)
    results = {}
    for name in a.methods.split(","):
        results[name] = run(seq, METHODS[name], OUT / "long_scale" / f"{path.name}_{name}.txt")
        r = results[name]
        print(f"{name}: block ratios {r['min']:.3f}-{r['max']:.3f} of the first, ATE {r['ate']:.3f} m, "
              f"{r['fps']:.2f} frames/s", file=sys.stderr, flush=True)
    command = "benchmarks/long_scale.py " + " ".join(sys.argv[1:])
    print(f"`{command}` ({a.frames} frames {a.size}, seed {a.seed}; a block is {BLOCK} frames)\n")
    print("| method | block step / first block's (min-max) | in x0.8-1.25 | ATE m | frames/s |")
    print("|---|---|---|---|---|")
    for name, r in results.items():
        inside = all(BAND[0] <= x <= BAND[1] for _, x in r["blocks"])
        print(f"| {name} | {r['min']:.3f}-{r['max']:.3f} | {'yes' if inside else 'no'} | {r['ate']:.3f} | "
              f"{r['fps']:.2f} |")
    print("\nper block:", json.dumps({k: [round(x, 3) for _, x in r["blocks"]] for k, r in results.items()}))
    (OUT / "long_scale.json").write_text(json.dumps({"command": command, "results": results}, indent=1))
    curves = {f"{name} (ATE {r['ate']:.2f} m)": r["blocks"] for name, r in results.items()}
    plot_blocks(curves, Path(a.plot), f"{a.frames}-frame rendered stop-and-go drive, seed {a.seed}", BLOCK)
    return 0


if __name__ == "__main__":
    sys.exit(main())
