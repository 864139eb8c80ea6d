"""Normal-flow accuracy (the paper's Table 1 protocol on real frames) and speed, NFlowNet beside its peers.

PEE (projection endpoint error, pixels; docs/EVALUATION.md) against ground truth from depth + pose
(nfvo.flow.groundtruth), pixel-weighted over all consecutive pairs, on valid pixels with |grad I| in the pair's
top 30 % and on |grad I| > 10. Two sequences:

* ``tartanair`` (default): the validation pairs 80-98 of TartanAir P000;
* ``tum``: all 149 consecutive pairs of TUM RGB-D fr1_rpy (hand-held, fast rotation, Kinect depth, rolling
  shutter; never used in training).

Beside it, the sanity check of the ground truth: the photometric error of frame i+1 warped onto frame i by the
ground-truth flow against no warp (mean and median grey levels over the valid pixels), and the same error of
each method's own optical flow for scale (flow methods minimise this error, so they can beat the true flow on
it: it is context for the ground truth's figure, not an accuracy measure). Speed: median ms per
pair after a warm-up on the first 10 pairs, torch and OpenCV at ``--threads``, at the input size and at 320x240
(frames resized with INTER_AREA). For NFlowNet's confidence: AUSE of the sparsification curve (PEE of the kept
pixels when dropping 0-90 % of them, least confident first, minus the oracle that drops the truly worst first),
against forward-backward consistency of the same network's flow.

    .venv/bin/python benchmarks/nflow_pee.py [--sequence tum] [--extra NAME=CHECKPOINT] [--threads 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SEQUENCES = {  # name -> (folder, default frames [A, B))
    "tartanair": (DATA / "tartanair" / "P000", (80, 100)),
    "tum": (DATA / "tum" / "rgbd_dataset_freiburg1_rpy", (0, 150)),
}
PEERS = ["zero", "derivative", "classical", "farneback", "dis-fast", "dis-medium"]
KEEP = 1.0 - np.linspace(0.0, 0.9, 10)  # sparsification: keep all, 90 %, ..., 10 % of the pixels
TIMED_PAIRS = 10


def _estimators(extra: list[str]) -> list[tuple[str, object]]:
    """(row name, NormalFlowEstimator or None for zero flow) of every row, NFlowNet and ``extra`` last."""
    from nfvo.flow.infer import NormalFlowEstimator

    # min_gradient ~0: the protocol scores the projection wherever ground truth is valid
    rows = [(m, None if m == "zero" else NormalFlowEstimator(m, min_gradient=1e-3)) for m in PEERS]
    rows.append(("nflownet", NormalFlowEstimator("nflownet", min_gradient=1e-3)))
    for spec in extra:
        name, path = spec.split("=", 1)
        rows.append((name, NormalFlowEstimator("nflownet", weights=path, min_gradient=1e-3)))
    return rows


def _score(seq, frames: tuple[int, int], rows) -> dict:
    """PEE accumulators per row, NFlowNet's per-pixel (error, expected error, forward-backward error) on the
    evaluation mask, the photometric check and the flow statistics, one pair at a time."""
    from nfvo.flow.confidence.features import forward_backward_error
    from nfvo.flow.groundtruth import photometric_check
    from nfvo.flow.pee import PEE, projection_error
    from nfvo.geometry.warp import evaluation_mask

    acc = {name: PEE() for name, _ in rows}
    warped = {name: [] for name, est in rows if est is None or est.optical}  # photometric check of each flow
    conf: dict = {name: ([], [], []) for name, est in rows if est is not None and est.method == "nflownet"}
    photo, flow_norms, timed = [], [], []
    for i in range(frames[0], min(frames[1], len(seq)) - 1):
        g1, g2, gt = seq.gray(i), seq.gray(i + 1), seq.pair(i)
        photo.append(photometric_check(g1, g2, gt.flow, gt.valid))
        flow_norms.append(np.linalg.norm(gt.flow[gt.valid], axis=-1))
        if len(timed) < TIMED_PAIRS:
            timed.append((g1, g2))
        for name, est in rows:
            nf = None if est is None else est(g1, g2)
            acc[name].add(np.zeros_like(gt.flow) if nf is None else nf.n, gt.flow, gt.valid, gt.grad)
            if name in warped:
                warped[name].append(photometric_check(g1, g2, np.zeros_like(gt.flow) if nf is None else nf.flow,
                                                      gt.valid))
            if name in conf:
                m = evaluation_mask(gt.valid, gt.grad_mag)
                back = est(g2, g1).flow  # forward-backward consistency of the same network's flow
                for part, values in zip(conf[name], (projection_error(nf.n, gt.flow, gt.grad),
                                                     nf.expected_error, forward_backward_error(nf.flow, back)),
                                        strict=True):
                    part.append(values[m])
    return {"acc": acc, "conf": conf, "photo": photo, "warped": warped, "timed": timed,
            "mean_flow": float(np.mean(np.concatenate(flow_norms))), "pairs": len(photo)}


def _timings(est, timed) -> dict:
    """Median ms per pair of ``est`` at the input size and at 320x240, after one warm-up call each."""
    import cv2

    def small(a):
        return cv2.resize(a, (320, 240), interpolation=cv2.INTER_AREA)

    out = {}
    for label, prep in (("input", lambda a: a), ("320x240", small)):
        est(prep(timed[0][0]), prep(timed[0][1]))
        ts = []
        for g1, g2 in timed:
            a, b = prep(g1), prep(g2)
            t = time.perf_counter()
            est(a, b)
            ts.append(time.perf_counter() - t)
        out[label] = 1000 * float(np.median(ts))
    return out


def _confidence(errs, expected, fb) -> dict:
    """AUSE and PEE of the best 50 % (px) of the confidence, of forward-backward and of the oracle."""
    from nfvo.metrics.ranking import ause, sparsification

    e = np.concatenate(errs)
    out = {}
    for name, score in (("confidence", np.concatenate(expected)), ("forward-backward", np.concatenate(fb)),
                        ("oracle", e)):
        curve = sparsification(e, score, KEEP)
        out[name] = {"ause": ause(e, score, KEEP), "pee_best_50%": float(curve[5]),
                     "curve": [round(float(x), 4) for x in curve]}
    return out


def _photometric(photo) -> dict:
    """Pixel-weighted mean and median of the per-pair medians, without and with the ground-truth warp."""
    w = np.array([p.pixels for p in photo], float)
    return {"mean_before": float(np.average([p.mean_before for p in photo], weights=w)),
            "mean_after": float(np.average([p.mean_after for p in photo], weights=w)),
            "median_before": float(np.median([p.median_before for p in photo])),
            "median_after": float(np.median([p.median_after for p in photo]))}


def _print(report: dict) -> None:
    r0 = report["rows"]
    ref = next(r["pee"] for r in r0 if r["method"] == "dis-medium")
    ph = report["photometric"]
    print(f"PEE on {report['sequence']} pairs {report['frames'][0]}-{report['frames'][0] + report['pairs'] - 1} "
          f"({report['pairs']} pairs, mean ground-truth flow {report['mean_flow_px']:.1f} px), torch/OpenCV "
          f"{report['threads']} threads")
    print(f"ground-truth sanity check, |I1(x + u) - I0(x)| grey levels: mean {ph['mean_after']:.2f} with the warp vs "
          f"{ph['mean_before']:.2f} without (median of pair medians {ph['median_after']:.1f} vs "
          f"{ph['median_before']:.1f})")
    print(f"| {'method':<16} | PEE px (top 30 %) | PEE px (|grad|>10) | vs DIS-medium | warp error | "
          f"ms {report['size']:>7} | ms 320x240 | pairs/s 320x240 |")
    print("|" + "|".join("-" * n for n in (18, 19, 20, 15, 12, 12, 12, 17)) + "|")
    for r in r0:
        cells = [f"{r['ms'][k]:.1f}" if k in r["ms"] else "-" for k in ("input", "320x240")]
        rate = f"{1000 / r['ms']['320x240']:.1f}" if "320x240" in r["ms"] else "-"
        photo = "-" if r["photometric_after"] is None else f"{r['photometric_after']:.2f}"
        print(f"| {r['method']:<16} | {r['pee']:17.3f} | {r['pee_strong']:18.3f} | {r['pee'] / ref:12.2f}x | "
              f"{photo:>10} | {cells[0]:>10} | {cells[1]:>10} | {rate:>15} |")
    print("warp error: mean |I1(x + u) - I0(x)| (grey levels) of frame i+1 warped by the method's own optical flow, "
          "on the pixels of the sanity check")
    for name, a in report["confidence"].items():
        print(f"{name} confidence: AUSE {a['confidence']['ause']:.3f} px (forward-backward "
              f"{a['forward-backward']['ause']:.3f}); PEE of the best 50 %: {a['confidence']['pee_best_50%']:.3f} "
              f"(forward-backward {a['forward-backward']['pee_best_50%']:.3f}, oracle "
              f"{a['oracle']['pee_best_50%']:.3f})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", choices=sorted(SEQUENCES), default="tartanair")
    ap.add_argument("--data", default=None, help="another folder with depth + poses (default: the sequence's)")
    ap.add_argument("--frames", type=int, nargs=2, default=None, help="frames [A, B) (default: the sequence's)")
    ap.add_argument("--extra", action="append", default=[], help="NAME=CHECKPOINT, another NFlowNet row")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    folder, frames = SEQUENCES[args.sequence]
    data, frames = Path(args.data or folder), tuple(args.frames or frames)
    if not data.is_dir():
        print(f"skipped: {data} not present", file=sys.stderr)
        return 0

    import cv2
    import torch

    from nfvo.flow.groundtruth import TartanAirSequence

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    seq = TartanAirSequence(data)
    rows = _estimators(args.extra)
    s = _score(seq, frames, rows)
    results = [{"method": name, "pee": s["acc"][name].mean, "pee_strong": s["acc"][name].mean_strong,
                "photometric_after": _photometric(s["warped"][name])["mean_after"] if name in s["warped"] else None,
                "ms": {} if est is None else _timings(est, s["timed"])} for name, est in rows]
    h, w = s["timed"][0][0].shape
    report = {"sequence": data.name, "pairs": s["pairs"], "frames": list(frames), "mean_flow_px": s["mean_flow"],
              "size": f"{w}x{h}", "threads": args.threads, "photometric": _photometric(s["photo"]),
              "rows": results, "confidence": {n: _confidence(*c) for n, c in s["conf"].items()}}
    if args.json:
        print(json.dumps(report))
    else:
        _print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
