"""Cheirality pose from each normal-flow source x pixel ranking x kept fraction, and the rankings' sparsification.

Sources: ground truth (depth + pose), OpenCV DIS-medium, nfvo classical, NFlowNet. Rankings of a pair's pixels
(best first): none (a seeded random order: the same pixel count, no information), gradient magnitude,
forward-backward consistency of the same method, learned confidence (NFlowNet: its own error head; DIS and
classical: the scorer of nfvo.flow.confidence, weights/confidence.pt), "learned+w" (the same kept pixels, each
also weighted by 1 / (0.1 px + expected error)), "scorer" (NFlowNet's flow ranked by the external-flow scorer
instead of its own head), oracle (the true |n.g error|).

Protocol: per pair the 20 000 strongest-gradient pixels of the docs/EVALUATION.md top-30 % mask (valid
ground truth, |grad I| in the pair's top 30 %); the ranking keeps its best 100 / 50 / 25 %; the cheirality layer
(LM, squared hinge unless --penalty; the benchmark compares penalties) starts from the ground-truth relative motion perturbed by 5 deg in
translation direction (random axis) and 0.5 deg/frame in rotation (random axis), seeded per pair, the same start
for every row. Per-pair errors: translation-direction angle (pairs moving > 1 cm) and rotation angle of
R_est^-1 R_gt, medians. Sparsification: mean |n.g error| of the kept pixels against the fraction kept, pixel-
weighted over the pairs of the set; AUSE = mean gap to the oracle's curve (px).

Sets: TartanAir P000 validation pairs 80-98 (--frames), and --synth-pairs evenly spaced pairs of each of the two
synthetic 200-frame drives of benchmarks/vo_accuracy.py (seeds 7 and 8, made when missing).

    .venv/bin/python benchmarks/pose_from_flow.py [--frames 80 100] [--synth-pairs 10] [--json]
    .venv/bin/python benchmarks/pose_from_flow.py --frames 64 80 --synth-pairs 0 --keep 1 0.5 0.25 0.1  # selection

The kept fraction of the learned ranking (25 %) and the penalty (squared hinge) were chosen on held-out training
frames 64-79 (the second command); the P000 80-98 figures are held out.

Prints the table and writes benchmarks/out/pose_from_flow.png (sparsification curves) and pose_from_flow.json.
Flows (and their scores) are cached per pair under benchmarks/out/pose_from_flow_cache/.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
OUT = ROOT / "benchmarks" / "out"
SOURCES = ("groundtruth", "dis-medium", "classical", "nflownet")
RANKINGS = ("none", "gradient", "forward-backward", "learned", "learned+w", "scorer", "oracle")
WEIGHT_FLOOR = 0.1  # px: "learned+w" also weights each kept pixel by 1 / (WEIGHT_FLOOR + expected error)
PIXELS = 20_000
START_DIR_DEG, START_ROT_DEG = 5.0, 0.5


def datasets(frames, synth_pairs: int):
    """(name, TartanAirSequence, pair indices) of every set present."""
    from nfvo.flow.groundtruth import TartanAirSequence

    sets = []
    p000 = DATA / "tartanair" / "P000"
    if p000.is_dir():
        seq = TartanAirSequence(p000)
        sets.append((f"P000 {frames[0]}-{frames[1] - 1}", seq, list(range(frames[0], min(frames[1], len(seq)) - 1))))
    for seed in (7, 8) if synth_pairs else ():
        path = OUT / "synth" / f"drive{seed}_200"
        if not path.is_dir():
            from nfvo.synth.layouts import synthesize

            synthesize(path, "tartanair", profile="driving", frames=200, seed=seed)
        seq = TartanAirSequence(path)
        idx = np.linspace(0, len(seq) - 2, synth_pairs).round().astype(int)
        sets.append((f"synth drive seed {seed}", seq, sorted(set(idx.tolist()))))
    return sets


class Sources:
    """Flows of every source for one pair, with the backward flow and the learned expected error."""

    def __init__(self):
        from nfvo.flow.confidence import DEFAULT_WEIGHTS, load_confidence
        from nfvo.flow.infer import NormalFlowEstimator
        from nfvo.flow.nflownet import default_weights_path

        self.nflownet = NormalFlowEstimator("nflownet", min_gradient=1e-3)
        self.scorer = load_confidence() if DEFAULT_WEIGHTS.is_file() else None
        stamp = lambda p: f"{p.stat().st_size}-{int(p.stat().st_mtime)}" if p.is_file() else "none"  # noqa: E731
        # a source's cached arrays are stale when the weights it depends on change
        self.key = {"groundtruth": "gt", "nflownet": "nf" + stamp(default_weights_path()),
                    "dis-medium": "cf" + stamp(DEFAULT_WEIGHTS), "classical": "cf" + stamp(DEFAULT_WEIGHTS)}

    def __call__(self, source, g1, g2, gt):
        """(flow, backward flow or None, {ranking: expected error}), each (H, W, 2) / (H, W) px."""
        from nfvo.flow.registry import compute_flow

        if source == "groundtruth":
            return gt.flow, None, {}
        if source == "nflownet":
            nf = self.nflownet(g1, g2)
            flow, back, scores = nf.flow, self.nflownet(g2, g1).flow, {"learned": nf.expected_error}
            if self.scorer is not None:  # the external-flow scorer applied to NFlowNet's flow, for comparison
                scores["scorer"] = self.scorer(g1, g2, flow, back)[0]
            return flow, back, scores
        flow, back = compute_flow(source, g1, g2), compute_flow(source, g2, g1)
        return flow, back, {} if self.scorer is None else {"learned": self.scorer(g1, g2, flow, back)[0]}


def pair_data(name, seq, i, sources: Sources, cache: Path):
    """Per-pixel arrays of the pair's candidate pixels for every source (cached on disk)."""
    from nfvo.flow.confidence.features import forward_backward_error
    from nfvo.geometry.warp import gradient_direction

    stem = f"{name.replace(' ', '_')}_{i:06d}"
    files = {s: cache / f"{stem}_{s}_{sources.key[s]}.npz" for s in SOURCES}
    base = cache / f"{stem}_base.npz"
    if base.is_file() and all(f.is_file() for f in files.values()):
        out = {}
        for f in (base, *files.values()):
            z = np.load(f)
            out.update({k: z[k] for k in z.files})
        return out
    g1, g2, gt = seq.gray(i), seq.gray(i + 1), seq.pair(i)
    g, mag = gradient_direction(gt.grad)
    rows, cols = np.nonzero(gt.eval_mask)
    if len(rows) > PIXELS:
        top = np.argsort(-mag[rows, cols], kind="stable")[:PIXELS]
        rows, cols = rows[top], cols[top]
    gp = g[rows, cols]
    truth = (gt.flow[rows, cols] * gp).sum(-1)
    out = {"uv": np.stack([cols, rows], -1), "g": gp, "grad": mag[rows, cols], "T_rel": gt.T_rel,
           "K": np.array([seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy])}
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(base, **out)
    for s in SOURCES:
        if files[s].is_file():
            z = np.load(files[s])
            out.update({k: z[k] for k in z.files})
            continue
        flow, back, scores = sources(s, g1, g2, gt)
        m = (flow[rows, cols] * gp).sum(-1)
        part = {f"{s}:n": m, f"{s}:err": np.abs(m - truth)}
        part.update({f"{s}:{k}": v[rows, cols] for k, v in scores.items()})
        if back is not None:
            part[f"{s}:forward-backward"] = forward_backward_error(flow, back)[rows, cols]
        np.savez(files[s], **part)
        out.update(part)
    return out


def badness(d, source, ranking, pair_seed):
    """(N,) score of each candidate pixel, higher = worse, or None where the ranking is not available."""
    if ranking == "none":
        return np.random.default_rng(pair_seed).permutation(len(d["grad"])).astype(np.float64)
    if ranking == "gradient":
        return -d["grad"]
    if ranking == "oracle":
        return d[f"{source}:err"]
    return d.get(f"{source}:{ranking.removesuffix('+w')}")


def start(T_rel, rng):
    """Ground-truth (V, Omega) perturbed: V rotated by START_DIR_DEG, Omega moved by START_ROT_DEG, random axes."""
    from nfvo.geometry.lie import so3_exp
    from nfvo.geometry.motion import velocity_from_discrete

    V, Om = (x[0] for x in velocity_from_discrete(T_rel))
    V = V / np.linalg.norm(V) if np.linalg.norm(V) > 1e-9 else rng.normal(size=3)  # static pair: any direction
    V /= np.linalg.norm(V)
    axis = np.cross(V, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    V0 = so3_exp(np.radians(START_DIR_DEG) * axis[None])[0] @ V
    d = rng.normal(size=3)
    return V0, Om + np.radians(START_ROT_DEG) * d / np.linalg.norm(d)


def selected(d, source, ranking, keep, pair_seed):
    """Indices of the kept pixels (best first) and their expected error in px (None: the ranking has none)."""
    bad = badness(d, source, ranking, pair_seed)
    k = max(1, int(round(keep * len(bad))))
    sel = np.argsort(bad, kind="stable")[:k]
    learned = ranking.removesuffix("+w") in ("learned", "scorer")
    return sel, (bad[sel] if learned else None)


def solve(pairs, source, ranking, keep, penalty, solver="cheirality"):
    """Per-pair (direction error deg or NaN, rotation error deg) of one row.

    solver ``cheirality``: the layer, pairs in one batch; ``patch``: nfvo.pose.patchdepth from the same start,
    residuals in units of the ranking's expected error (learned rankings) or of 0.1 px (the others).
    """
    from nfvo.geometry.camera import Camera
    from nfvo.geometry.lie import rotation_angle, so3_exp
    from nfvo.pose.sampling import to_calibrated

    inputs = []
    for seed, d in pairs:
        sel, expected = selected(d, source, ranking, keep, seed)
        fx, fy, cx, cy = d["K"]
        cam = Camera(fx, fy, cx, cy, 1, 1)  # sizes unused by the conversions
        n, g = to_calibrated(d[f"{source}:n"][sel], d["g"][sel], cam)
        xy = cam.to_calibrated(d["uv"][sel].astype(np.float64))
        if ranking.endswith("+w"):
            w = 1.0 / (WEIGHT_FLOOR + expected)
        else:
            w = np.ones(len(sel))
        V0, O0 = start(d["T_rel"], np.random.default_rng(seed))
        inputs.append((d, sel, cam, n, g, xy, w, expected, V0, O0))
    if solver == "patch":
        V, Om = _solve_patch(inputs)
    else:
        V, Om = _solve_layer(inputs, penalty)
    out = []
    for b, (d, *_) in enumerate(inputs):
        t = d["T_rel"][:3, 3]
        nt_ = np.linalg.norm(t)
        ang = np.degrees(np.arccos(np.clip(V[b] @ t / max(nt_, 1e-12), -1, 1))) if nt_ > 0.01 else np.nan
        rot = np.degrees(rotation_angle(so3_exp(Om[b][None])[0].T @ d["T_rel"][:3, :3]))
        out.append((ang, float(rot)))
    return np.array(out)


def _solve_patch(inputs):
    from nfvo.pose.patchdepth import PATCH_FRACTION, grid_patches, patch_depth_pose
    from nfvo.pose.sampling import sigma_calibrated

    V, Om = [], []
    for d, sel, cam, n, g, xy, _, expected, V0, O0 in inputs:
        sigma = sigma_calibrated(expected, d["g"][sel], cam)
        width = 2 * cam.cx  # the principal point is the image centre in these sets
        r = patch_depth_pose(n, g, xy, grid_patches(d["uv"][sel], PATCH_FRACTION * width), V0, O0, sigma=sigma)
        V.append(r.V)
        Om.append(r.Omega)
    return np.array(V), np.array(Om)


def _solve_layer(inputs, penalty):
    import torch

    from nfvo.pose.cheirality import LayerOptions, cheirality_pose
    from nfvo.pose.penalties import get_penalty

    N = max(len(x[3]) for x in inputs)
    B = len(inputs)
    nt, gt_, xyt = torch.zeros(B, N, dtype=torch.float64), torch.zeros(B, N, 2, dtype=torch.float64), \
        torch.zeros(B, N, 2, dtype=torch.float64)
    mask = torch.zeros(B, N, dtype=torch.bool)
    wt = torch.zeros(B, N, dtype=torch.float64)
    for b, (_, _, _, n, g, xy, w, _, _, _) in enumerate(inputs):
        nt[b, :len(n)] = torch.from_numpy(n)
        wt[b, :len(n)] = torch.from_numpy(w)
        gt_[b, :len(n)] = torch.from_numpy(g)
        xyt[b, :len(n)] = torch.from_numpy(xy)
        mask[b, :len(n)] = True
    V0 = torch.from_numpy(np.array([x[8] for x in inputs]))
    O0 = torch.from_numpy(np.array([x[9] for x in inputs]))
    res = cheirality_pose(nt, gt_, xyt, V0, O0, mask=mask, weights=wt, options=LayerOptions(get_penalty(penalty)))
    return res.V.numpy(), res.Omega.numpy()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs=2, default=(80, 100), help="P000 frames [A, B) (default 80 100)")
    ap.add_argument("--synth-pairs", type=int, default=10, help="pairs of each synthetic drive (0: none)")
    ap.add_argument("--keep", type=float, nargs="+", default=(1.0, 0.5, 0.25))
    ap.add_argument("--penalty", default="hinge2", help="penalty of every row (default hinge2: see the comparison)")
    ap.add_argument("--compare-penalties", nargs="*", default=["hinge2", "cauchy_hinge", "l1_hinge"],
                    help="penalties compared on the learned ranking at --compare-keep")
    ap.add_argument("--compare-keep", type=float, default=0.5)
    ap.add_argument("--solvers", nargs="+", default=["cheirality", "patch"], choices=["cheirality", "patch"],
                    help="pose solvers of every row: the cheirality layer and/or nfvo.pose.patchdepth")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import cv2
    import torch

    from nfvo.metrics.ranking import KEEP_FRACTIONS, ause, sparsification

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    t0 = time.perf_counter()
    sources = Sources()
    cache = OUT / "pose_from_flow_cache"
    report: dict = {"protocol": {"pixels": PIXELS, "penalty": args.penalty, "start": f"ground truth perturbed by "
                                 f"{START_DIR_DEG} deg (direction) and {START_ROT_DEG} deg/frame (rotation)",
                                 "keep": list(args.keep)}, "sets": {}}
    for name, seq, idx in datasets(args.frames, args.synth_pairs):
        pairs = [(zlib.crc32(name.encode()) + i, pair_data(name, seq, i, sources, cache)) for i in idx]
        rows, curves, memo, timing = [], {}, {}, {}

        def row_errors(s, r, keep, pen, solver, pairs=pairs, memo=memo, timing=timing):
            if keep == 1.0 and not r.endswith("+w") and (solver == "cheirality" or r not in ("learned", "scorer")):
                r = "none"  # keep 100 %: the same pixels (and weights) for every ranking
            if (s, r, keep, pen, solver) not in memo:
                t = time.perf_counter()
                memo[s, r, keep, pen, solver] = solve(pairs, s, r, keep, pen, solver)
                timing.setdefault(solver, []).append((time.perf_counter() - t, len(pairs)))
            return memo[s, r, keep, pen, solver]

        for s in SOURCES:
            err = np.concatenate([d[f"{s}:err"] for _, d in pairs])
            for r in RANKINGS:
                if any(badness(d, s, r, seed) is None for seed, d in pairs):
                    continue
                if s == "groundtruth" and r not in ("none", "gradient"):
                    continue  # zero error: nothing to rank
                a = None
                if s != "groundtruth":
                    bad = np.concatenate([badness(d, s, r, seed) for seed, d in pairs])
                    if not r.endswith("+w"):  # the same ranking as "learned"
                        curves[(s, r)] = sparsification(err, bad)
                        a = ause(err, bad)
                for solver in args.solvers:
                    if solver == "patch" and r.endswith("+w"):
                        continue  # the patch solver weights the learned rankings itself
                    row = {"source": s, "ranking": r, "solver": solver}
                    if a is not None:
                        row["ause"] = a
                    for keep in args.keep:
                        if r == "none" and keep != 1.0 and s == "groundtruth":
                            continue
                        e = row_errors(s, r, keep, args.penalty, solver)
                        row[f"{keep:g}"] = {"dir": float(np.nanmedian(e[:, 0])), "rot": float(np.median(e[:, 1]))}
                    rows.append(row)
        penalties = {}
        for s in SOURCES[1:]:
            if all(badness(d, s, "learned", seed) is not None for seed, d in pairs):
                for pen in args.compare_penalties:
                    e = row_errors(s, "learned", args.compare_keep, pen, "cheirality")
                    penalties[f"{s}|{pen}"] = {"dir": float(np.nanmedian(e[:, 0])), "rot": float(np.median(e[:, 1]))}
        ms = {k: round(1e3 * sum(t for t, _ in v) / sum(n for _, n in v), 2) for k, v in timing.items()}
        report["sets"][name] = {"pairs": idx, "rows": rows, "penalties": penalties, "ms_per_pair": ms,
                                "curves": {f"{s}|{r}": c.round(4).tolist() for (s, r), c in curves.items()}}
        _plot(name, curves, KEEP_FRACTIONS)
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    (OUT / "pose_from_flow.json").write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"Cheirality pose from normal flow: {PIXELS} strongest-gradient pixels of the top-30 % mask per pair, "
          f"penalty {args.penalty}, start = {report['protocol']['start']}; medians over pairs; "
          f"{report['wall_s']:.0f} s")
    keys = [f"{k:g}" for k in args.keep]
    for name, rep in report["sets"].items():
        print(f"\n{name} ({len(rep['pairs'])} pairs): direction deg / rotation deg per frame, by kept fraction")
        print(f"| {'source':<11} | {'ranking':<16} | {'solver':<10} | AUSE px | "
              + " | ".join(f"keep {k:>4} {'':>7}" for k in keys) + " |")
        print("|" + "|".join("-" * n for n in (13, 18, 12, 9, *[18] * len(keys))) + "|")
        for row in rep["rows"]:
            cells = [f"{row[k]['dir']:6.2f} / {row[k]['rot']:5.3f}" if k in row else f"{'-':>14}" for k in keys]
            a = f"{row['ause']:7.3f}" if "ause" in row else f"{'-':>7}"
            print(f"| {row['source']:<11} | {row['ranking']:<16} | {row['solver']:<10} | {a} | "
                  + " | ".join(f"{c:>16}" for c in cells) + " |")
        print(f"solve time per pair (mean over rows, --threads {args.threads}): " + ", ".join(
            f"{k} {v:.1f} ms" for k, v in rep["ms_per_pair"].items()))
        if rep["penalties"]:
            print(f"penalty, learned ranking, keep {args.compare_keep:g}: " + "; ".join(
                f"{k.replace('|', ' ')} {v['dir']:.2f} / {v['rot']:.3f}" for k, v in rep["penalties"].items()))
    print(f"\nplots: {OUT / 'pose_from_flow.png'} (last set) and per set pose_from_flow_<set>.png")
    return 0


def _plot(name, curves, keep) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    srcs = [s for s in SOURCES if any(k[0] == s for k in curves)]
    if not srcs:
        return
    fig, axes = plt.subplots(1, len(srcs), figsize=(4.2 * len(srcs), 3.6), squeeze=False)
    for ax, s in zip(axes[0], srcs, strict=True):
        for (s2, r), c in curves.items():
            if s2 == s:
                ax.plot(100 * np.asarray(keep), c, label=r, ls="--" if r == "oracle" else "-",
                        color=f"C{RANKINGS.index(r)}")
        ax.set_title(f"{s}")
        ax.set_xlabel("pixels kept (%)")
        ax.set_ylabel("mean |n.g error| of kept (px)")
        ax.invert_xaxis()
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"sparsification, {name}")
    fig.tight_layout()
    OUT.mkdir(parents=True, exist_ok=True)
    slug = "".join(ch if ch.isalnum() else "_" for ch in name)
    fig.savefig(OUT / f"pose_from_flow_{slug}.png", dpi=110)
    fig.savefig(OUT / "pose_from_flow.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
