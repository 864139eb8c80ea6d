"""Held-out pose error of PoseNet checkpoints (before / after `nfvo train pose --stage refine`).

Held-out data (never in any training set): 150 synthetic pairs (``SynthPairs(seed=1000)``; training uses seed 0)
and TartanAir P000 frames 80-99 (19 pairs, stride 1), both through DIS-medium (or --flow) normal flow at 320x240, 1000 pixels
a pair. For each checkpoint: median translation-direction error (deg) and rotation error (deg/frame) of PoseNet
alone and of the cheirality layer started from it (2 deg/frame trust region, PoseNet's pose where the layer
fails); then the full pipeline (`nfvo track` defaults, and --flow dis-medium) on P000 80-99.

    .venv/bin/python benchmarks/posenet_refine.py [--flow nflownet] [CKPT ...]   (default: the shipped posenet.pt)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
P000 = ROOT.parent / "shared" / "data" / "tartanair" / "P000"
OUT = ROOT / "benchmarks" / "out"
sys.path.insert(0, str(ROOT / "benchmarks"))


def heldout_sets(flow: str = "dis-medium"):
    from nfvo.pose.train import PairSet, build_pairset, iter_pairs

    sets = {}
    for name, args in (("synth", (150, 1000, None, (0, 0), ())), ("P000-80-99", (0, 0, str(P000), (80, 100), (1,)))):
        path = OUT / f"posenet_heldout_{name}_{flow}.npz"
        if path.is_file():
            sets[name] = PairSet.load(path)
            continue
        sets[name] = build_pairset(iter_pairs(*args, flip=False), flow, 1000)
        OUT.mkdir(parents=True, exist_ok=True)
        sets[name].save(path)
    return sets


def pipeline(ckpt, flow: str) -> dict:
    from nfvo.io.sequences import open_sequence
    from nfvo.io.trajectory import read_trajectory
    from nfvo.pipeline.config import TrackConfig
    from nfvo.pipeline.track import track
    from vo_accuracy import pair_errors

    seq = open_sequence(P000, start=80, stop=100)
    out = OUT / "traj" / f"refine_{Path(ckpt).parent.name}_{flow}.txt"
    track(seq, out, TrackConfig(flow=flow, posenet_weights=str(ckpt)))
    ang, rot = pair_errors(read_trajectory(out, "tum").poses, seq.ground_truth.poses)
    return {"dir_med": float(np.nanmedian(ang)), "rot_med": float(np.median(rot))}


def main() -> None:
    import torch

    from nfvo.pose.posenet import SHIPPED, load_posenet
    from nfvo.pose.train import heldout_errors

    torch.set_num_threads(1)
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("ckpts", nargs="*")
    p.add_argument("--flow", default="dis-medium", help="normal flow of the held-out pairs (PoseNet input, layer)")
    a = p.parse_args()
    ckpts = a.ckpts or [str(SHIPPED)]
    sets = heldout_sets(a.flow)
    results = {}
    for ck in ckpts:
        pred = load_posenet(ck)
        r = {name: heldout_errors(pred, d)["all"] for name, d in sets.items()}
        r["pipeline P000-80-99"] = {f: pipeline(ck, f) for f in ("auto", "dis-medium")}
        results[ck] = r
        print(ck, json.dumps(r), flush=True)
    (OUT / f"posenet_refine_{a.flow}.json").write_text(json.dumps(results, indent=1))
    print("| checkpoint | set | PoseNet dir / rot | layer from PoseNet dir / rot | layer ok |")
    print("|---|---|---|---|---|")
    for ck, r in results.items():
        for name in sets:
            e = r[name]
            print(f"| {Path(ck).parent.name}/{Path(ck).name} | {name} | {e['posenet']['dir_med']:.2f} / "
                  f"{e['posenet']['rot_med']:.3f} | {e['layer']['dir_med']:.2f} / {e['layer']['rot_med']:.3f} | "
                  f"{e['layer_ok']:.2f} |")
        for f, e in r["pipeline P000-80-99"].items():
            print(f"| {Path(ck).parent.name}/{Path(ck).name} | pipeline --flow {f} P000 80-99 | | "
                  f"{e['dir_med']:.2f} / {e['rot_med']:.3f} | |")


if __name__ == "__main__":
    main()
