"""Normal-flow accuracy (the paper's Table 1 protocol on real frames) and speed, NFlowNet beside its peers.

PEE (projection endpoint error, pixels; shared/design/EVALUATION.md) on the validation pairs 80-98 of
TartanAir P000 against ground truth from depth + pose (nfvo.flow.groundtruth), pixel-weighted over all pairs,
on valid pixels with |grad I| in the pair's top 30 % and on |grad I| > 10. Speed: median ms per pair after a
warm-up, torch and OpenCV at 2 threads, at 640x480 and at 320x240 (frames resized with INTER_AREA).
For NFlowNet's confidence: AUSE of the sparsification curve (PEE of the kept pixels when dropping the least
confident first, minus the oracle that drops the truly worst first), against forward-backward consistency.

    .venv/bin/python benchmarks/nflow_pee.py [--extra image-only=runs/nflow_zero/nflownet.pt] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
P000 = ROOT.parent / "shared" / "data" / "tartanair" / "P000"
PEERS = ["zero", "derivative", "classical", "farneback", "dis-fast", "dis-medium"]


DROP_FRACTIONS = np.linspace(0.0, 0.9, 10)


def sparsification(err: np.ndarray, score: np.ndarray, fractions=DROP_FRACTIONS) -> np.ndarray:
    """Mean error of the pixels kept after dropping the fraction f with the highest ``score`` (= worst)."""
    order = np.argsort(score)  # best first
    sorted_err = err[order]
    return np.array([sorted_err[: max(1, int(round(len(err) * (1 - f))))].mean() for f in fractions])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(P000))
    ap.add_argument("--frames", type=int, nargs=2, default=(80, 100), help="frames [A, B) (default 80 100)")
    ap.add_argument("--extra", action="append", default=[], help="NAME=CHECKPOINT, another NFlowNet row")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not Path(args.data).is_dir():
        print(f"skipped: {args.data} not present", file=sys.stderr)
        return 0

    import cv2
    import torch

    from nfvo.flow.groundtruth import TartanAirSequence
    from nfvo.flow.infer import NormalFlowEstimator
    from nfvo.flow.pee import PEE, projection_error
    from nfvo.geometry.warp import evaluation_mask

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    seq = TartanAirSequence(args.data)
    pairs = []
    for i in range(args.frames[0], min(args.frames[1], len(seq)) - 1):
        gt = seq.pair(i)
        pairs.append((seq.gray(i), seq.gray(i + 1), gt))
    # min_gradient ~0: the protocol scores the projection wherever ground truth is valid
    rows = [(m, None if m == "zero" else NormalFlowEstimator(m, min_gradient=1e-3)) for m in PEERS]
    rows.append(("nflownet", NormalFlowEstimator("nflownet", min_gradient=1e-3)))
    for spec in args.extra:
        name, path = spec.split("=", 1)
        rows.append((name, NormalFlowEstimator("nflownet", weights=path, min_gradient=1e-3)))

    def small(a):
        return cv2.resize(a, (320, 240), interpolation=cv2.INTER_AREA)

    results = []
    ause: dict = {}
    for name, est in rows:
        acc = PEE()
        errs, conf_scores, fb_scores = [], [], []
        for g1, g2, gt in pairs:
            if name == "zero":
                n = np.zeros_like(gt.flow)
            else:
                nf = est(g1, g2)
                n = nf.n
            acc.add(n, gt.flow, gt.valid, gt.grad)
            if est is not None and est.method == "nflownet":
                m = evaluation_mask(gt.valid, gt.grad_mag)
                errs.append(projection_error(n, gt.flow, gt.grad)[m])
                conf_scores.append(nf.expected_error[m])
                back = est(g2, g1).flow  # forward-backward consistency of the same network's flow
                h, w = g1.shape
                ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
                bw = cv2.remap(back, xs + nf.flow[..., 0], ys + nf.flow[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
                fb_scores.append(np.linalg.norm(nf.flow + bw, axis=-1)[m])
        timing = {}
        if name != "zero":
            for label, prep in (("640x480", lambda a: a), ("320x240", small)):
                a, b = prep(pairs[0][0]), prep(pairs[0][1])
                est(a, b)
                ts = []
                for g1, g2, _ in pairs[:10]:
                    a, b = prep(g1), prep(g2)
                    t = time.perf_counter()
                    est(a, b)
                    ts.append(time.perf_counter() - t)
                timing[label] = 1000 * float(np.median(ts))
        results.append({"method": name, "pee": acc.mean, "pee_strong": acc.mean_strong, "ms": timing})
        if errs:
            e, c, fb = np.concatenate(errs), np.concatenate(conf_scores), np.concatenate(fb_scores)
            oracle = sparsification(e, e)
            curves = {"confidence": sparsification(e, c), "forward-backward": sparsification(e, fb)}
            ause[name] = {k: {"ause": float(np.mean(v - oracle)), "pee_best_50%": float(v[5]),
                              "curve": [round(float(x), 4) for x in v]} for k, v in curves.items()}
            ause[name]["oracle"] = {"pee_best_50%": float(oracle[5]), "curve": [round(float(x), 4) for x in oracle]}

    ref = next(r["pee"] for r in results if r["method"] == "dis-medium")
    mean_flow = float(np.mean(np.concatenate([np.linalg.norm(gt.flow[gt.valid], axis=-1) for *_, gt in pairs])))
    if args.json:
        print(json.dumps({"pairs": len(pairs), "frames": list(args.frames), "mean_flow_px": mean_flow,
                          "threads": args.threads, "rows": results, "confidence": ause}))
        return 0
    print(f"PEE on TartanAir P000 pairs {args.frames[0]}-{args.frames[0] + len(pairs) - 1} "
          f"({len(pairs)} pairs, mean ground-truth flow {mean_flow:.1f} px), torch/OpenCV {args.threads} threads")
    print(f"| {'method':<16} | PEE px (top 30 %) | PEE px (|grad|>10) | vs DIS-medium | ms 640x480 | ms 320x240 |"
          " pairs/s 320x240 |")
    print("|" + "|".join("-" * n for n in (18, 19, 20, 15, 12, 12, 17)) + "|")
    for r in results:
        cells = [f"{r['ms'][k]:.1f}" if k in r["ms"] else "-" for k in ("640x480", "320x240")]
        rate = f"{1000 / r['ms']['320x240']:.1f}" if "320x240" in r["ms"] else "-"
        print(f"| {r['method']:<16} | {r['pee']:17.3f} | {r['pee_strong']:18.3f} | {r['pee'] / ref:12.2f}x | "
              f"{cells[0]:>10} | {cells[1]:>10} | {rate:>15} |")
    for name, a in ause.items():
        print(f"{name} confidence: AUSE {a['confidence']['ause']:.3f} px (forward-backward "
              f"{a['forward-backward']['ause']:.3f}); PEE of the best 50 %: {a['confidence']['pee_best_50%']:.3f} "
              f"(forward-backward {a['forward-backward']['pee_best_50%']:.3f}, oracle "
              f"{a['oracle']['pee_best_50%']:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
