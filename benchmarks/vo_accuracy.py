"""Visual-odometry accuracy and speed: nfvo (default and each init), PoseNet alone, the cheirality layer on
ground-truth normal flow (upper bound), and the OpenCV monocular peer (KLT / ORB), side by side in one run.

Sequences: TartanAir P000 validation frames 80-99, KITTI s1, EuRoC micro (static: a zero-motion check), TUM where
present, and two synthetic 200-frame drives (``nfvo synth --layout tartanair --profile driving``, seeds 7 and 8,
640x480, cached under benchmarks/out/synth). Protocol of docs/EVALUATION.md: ATE after Sim(3) alignment,
RPE over 1 frame (of the Sim(3)-scaled estimate), per-pair translation-direction error (pairs moving > 1 cm) and
rotation error (deg/frame) as medians, frames/s = pairs / wall time of the whole chain from reading to the written
trajectory (no process start-up), torch and OpenCV at their settings in nfvo (1 torch thread).

    .venv/bin/python benchmarks/vo_accuracy.py [--only tartanair,kitti] [--methods nfvo,klt] [--frames 200]
        [--posenet-weights runs/pose/posenet.pt]

Writes benchmarks/out/vo_accuracy.json, benchmarks/out/vo_accuracy.png (trajectories) and prints the table.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from _suite import DATA, OUT, stage_line


def sequences(frames: int):
    """(name, path, open_sequence kwargs) of every sequence present."""
    seqs = []
    if (DATA / "tartanair" / "P000").is_dir():
        seqs.append(("tartanair-P000-val", DATA / "tartanair" / "P000", {"start": 80, "stop": 100}))
    if (DATA / "kitti" / "s1").is_dir():
        seqs.append(("kitti-s1", DATA / "kitti" / "s1", {"gt": str(DATA / "kitti" / "poses" / "s1.txt")}))
    if (DATA / "euroc" / "micro").is_dir():
        seqs.append(("euroc-micro (static)", DATA / "euroc" / "micro", {}))
    for tum in sorted((DATA / "tum").glob("*")) if (DATA / "tum").is_dir() else []:
        seqs.append((f"tum-{tum.name}", tum, {}))
    for seed in (7, 8):
        path = OUT / "synth" / f"drive{seed}_{frames}"
        if not path.is_dir():
            from nfvo.synth.layouts import synthesize

            synthesize(path, "tartanair", profile="driving", frames=frames, seed=seed)
        seqs.append((f"synth-drive-seed{seed}", path, {}))
    return seqs


def pair_errors(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair translation-direction error (deg; NaN where the camera moves < 1 cm) and rotation error (deg)."""
    from nfvo.geometry.lie import relative_poses, rotation_angle

    re, rg = relative_poses(est), relative_poses(gt)
    rot = np.degrees(rotation_angle(np.swapaxes(re[:, :3, :3], 1, 2) @ rg[:, :3, :3]))
    te, tg = re[:, :3, 3], rg[:, :3, 3]
    ne, ng = np.linalg.norm(te, axis=1), np.linalg.norm(tg, axis=1)
    cos = (te * tg).sum(1) / np.maximum(ne * ng, 1e-12)
    ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    ang[(ng < 0.01) | (ne == 0)] = np.nan
    ang[(ng >= 0.01) & (ne == 0)] = 90.0  # a zero step where the camera moved: as bad as an orthogonal guess
    return ang, rot


def scale_drift(est: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(drift % per 100 frames, noise %) of the step lengths' scale, est and gt (N, 4, 4) camera-to-world poses
    of the same frames: r = log(|t_est| / |t_gt|) per pair moving >= 1 cm with a nonzero estimated step, its
    Theil-Sen line against the pair index (drift = exp(100 slope) - 1) and the robust spread of r about that line
    (1.4826 MAD, as a percentage). Steps exact up to one factor score 0 / 0; NaN with fewer than 10 such pairs."""
    from scipy.stats import theilslopes

    from nfvo.geometry.lie import relative_poses

    ne = np.linalg.norm(relative_poses(est)[:, :3, 3], axis=1)
    ng = np.linalg.norm(relative_poses(gt)[:, :3, 3], axis=1)
    k = np.flatnonzero((ng >= 0.01) & (ne > 0))
    if len(k) < 10:
        return float("nan"), float("nan")
    r = np.log(ne[k] / ng[k])
    slope, intercept, _, _ = theilslopes(r, k)
    rest = r - (intercept + slope * k)
    noise = 1.4826 * np.median(np.abs(rest - np.median(rest)))
    return 100.0 * float(np.expm1(100.0 * slope)), 100.0 * float(noise)


def score(poses: np.ndarray, seq, wall: float, extra: dict | None = None) -> dict:
    from nfvo.errors import TrajectoryError
    from nfvo.io.trajectory import from_poses
    from nfvo.metrics.evaluate import EvalOptions, evaluate

    gt = seq.ground_truth
    est = from_poses(seq.timestamps, poses)
    for options in (EvalOptions(), EvalOptions(align="none", align_origin=True)):
        try:
            res = evaluate(est, gt, options)
            break
        except TrajectoryError:  # a static sequence: nothing to fit a Sim(3) to; compare from the first pose
            continue
    ang, rot, drift, noise = np.array([np.nan]), np.array([np.nan]), float("nan"), float("nan")
    if len(gt) == len(poses):  # per-pair figures need one ground-truth pose per frame
        ang, rot = pair_errors(poses, gt.poses)
        drift, noise = scale_drift(poses, gt.poses)
    moving = np.isfinite(ang)
    return {"ate": res.ate.rmse, "rpe_t": res.rpe.trans.rmse, "rpe_r": res.rpe.rot.rmse,
            "scale_drift": drift, "scale_noise": noise,
            "dir_med": float(np.median(ang[moving])) if moving.any() else float("nan"),
            "rot_med": float(np.median(rot)), "fps": (len(poses) - 1) / wall, "scale": res.alignment.scale,
            "aligned": res.est_aligned.positions.tolist(), "gt": res.gt_matched.positions.tolist(), **(extra or {})}


def run_nfvo(seq, name, config):
    from nfvo.io.trajectory import read_trajectory
    from nfvo.pipeline.track import track

    out = OUT / "traj" / f"{name}.txt"
    summary = track(seq, out, config)  # its wall time: reading to written trajectory, networks already loaded
    poses = read_trajectory(out, "tum").poses
    return poses, summary.wall_s, {"stage_ms": summary.stage_ms, "policies": summary.policies, "inits": summary.inits}


def run_posenet_alone(seq, config):
    from nfvo.geometry.motion import discrete_from_velocity
    from nfvo.pipeline.frontend import Frontend

    est = Frontend(seq.camera, config)  # loading the networks is not timed, as in run_nfvo
    poses, prev = [np.eye(4)], None
    t = time.perf_counter()
    for frame in seq.frames(depth=False):
        if prev is not None:
            V, Om = est.posenet.predict(est.normal_flow(prev, frame), est.work)
            poses.append(poses[-1] @ discrete_from_velocity(V, Om)[0])
        prev = frame
    return np.stack(poses), time.perf_counter() - t, {}


def run_opencv(seq, features, gt_steps: bool = False):
    """opencv_vo.run's chaining, with an OpenCV exception (findEssentialMat on a static pair) counted as a failed
    pair that repeats the previous motion, as the peer's protocol says. ``gt_steps``: each unit translation
    scaled to the ground truth's step length (the peer under nfvo's ``--scale gt``)."""
    import cv2

    import opencv_vo
    from nfvo.geometry.lie import inverse

    t = time.perf_counter()
    poses, prev, last, failed = [np.eye(4)], None, np.eye(4), 0
    for f in seq.frames(depth=False):
        gray = np.clip(f.gray, 0, 255).astype(np.uint8)
        if prev is not None:
            try:
                res = opencv_vo.relative_pose(prev[0], gray, seq.camera.K, features)
                ok = res.ok
            except cv2.error:
                ok = False
            last = res.T_rel.copy() if ok else last
            if gt_steps:
                last[:3, 3] *= np.linalg.norm((inverse(prev[1]) @ f.gt_pose)[:3, 3]) / max(
                    np.linalg.norm(last[:3, 3]), 1e-12)
            failed += not ok
            poses.append(poses[-1] @ last)
        prev = (gray, f.gt_pose)
    return np.stack(poses), time.perf_counter() - t, {"failed": failed}


def methods(has_depth: bool, posenet: bool):
    from nfvo.pipeline.config import TrackConfig

    m = {"nfvo (default)": ("nfvo", TrackConfig())}
    for init in ("posenet", "search", "constant-velocity", "essential"):
        m[f"nfvo --init {init}"] = ("nfvo", TrackConfig(init=init))
    m["nfvo --refine none (the layer's pose, unrefined)"] = ("nfvo", TrackConfig(refine="none"))
    m["nfvo --work-width 320 (the old working size)"] = ("nfvo", TrackConfig(work_width=320))
    m["essential start alone (no layer)"] = ("nfvo", TrackConfig(init="essential", max_iter=0, previous_start=False,
                                                                 refine="none"))
    m["nfvo --flow dis-medium"] = ("nfvo", TrackConfig(flow="dis-medium"))
    m["nfvo --score gradient"] = ("nfvo", TrackConfig(score="gradient"))
    m["nfvo --keep 0.25"] = ("nfvo", TrackConfig(keep=0.25))
    m["nfvo --max-pixels 8000"] = ("nfvo", TrackConfig(max_pixels=8000))
    m["nfvo --work-height 480 (full 640x480)"] = ("nfvo", TrackConfig(work_height=480))
    m["nfvo --scale none (the peer's unit steps)"] = ("nfvo", TrackConfig(scale="none"))
    if posenet:
        m["PoseNet alone"] = ("posenet", TrackConfig(init="posenet"))
    if has_depth:
        m["nfvo on GT normal flow (bound)"] = ("nfvo", TrackConfig(flow="groundtruth"))
        m["cheirality on GT normal flow (--refine none)"] = ("nfvo", TrackConfig(flow="groundtruth", refine="none"))
    m["OpenCV KLT (unit steps)"] = ("klt", None)
    m["OpenCV ORB (unit steps)"] = ("orb", None)
    m["nfvo --scale gt (ground-truth step lengths)"] = ("nfvo", TrackConfig(scale="gt"))
    m["OpenCV KLT (gt steps)"] = ("klt-gt", None)
    m["OpenCV ORB (gt steps)"] = ("orb-gt", None)
    return m


def main() -> None:
    import argparse

    import torch

    from nfvo.io.sequences import open_sequence
    from nfvo.pose.posenet import SHIPPED

    p = argparse.ArgumentParser()
    p.add_argument("--only", default=None, help="comma-separated substrings of sequence names")
    p.add_argument("--methods", default=None, help="comma-separated substrings of method names")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--posenet-weights", default=None, help="PoseNet checkpoint of every nfvo row (default: shipped)")
    a = p.parse_args()
    torch.set_num_threads(1)
    import cv2

    cv2.setNumThreads(2)
    posenet = SHIPPED.is_file()
    results = {}
    for name, path, kwargs in sequences(a.frames):
        if a.only and not any(s in name for s in a.only.split(",")):
            continue
        seq = open_sequence(path, **kwargs)
        size = f"{seq.camera.width}x{seq.camera.height}"
        results[name] = {"frames": len(seq), "size": size, "gt_length_m": seq.ground_truth.length_m,
                         "methods": {}}
        for label, (kind, cfg) in methods(seq.has_depth, posenet).items():
            if cfg is not None:
                cfg.posenet_weights = a.posenet_weights
            if a.methods and not any(s in label for s in a.methods.split(",")):
                continue
            if cfg is not None and cfg.scale == "posenet" and not posenet:
                cfg.scale = "none"
            tag = f"{name.split()[0]}_{label.split()[0]}_{abs(hash(label)) % 10**6}"
            if kind == "nfvo":
                poses, wall, extra = run_nfvo(seq, tag, cfg)
            elif kind == "posenet":
                poses, wall, extra = run_posenet_alone(seq, cfg)
            else:
                poses, wall, extra = run_opencv(seq, kind.removesuffix("-gt"), kind.endswith("-gt"))
            r = score(poses, seq, wall, extra)
            results[name]["methods"][label] = r
            OUT.mkdir(parents=True, exist_ok=True)
            (OUT / "vo_accuracy.json").write_text(json.dumps(results, indent=1, default=float))
            print(f"{name:24s} {label:30s} ATE {r['ate']:.4f}  dir {r['dir_med']:.2f}  rot {r['rot_med']:.3f}"
                  f"  {r['fps']:.1f} fps", file=sys.stderr, flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "vo_accuracy.json").write_text(json.dumps(results, indent=1, default=float))
    print_table(results)
    plot(results, OUT / "vo_accuracy.png")


def print_table(results: dict) -> None:
    head = ("| sequence | method | ATE m (sim3) | RPE t m | RPE r deg | dir err med deg | rot err med deg/frame "
            "| frames/s | ATE / best OpenCV (gt-step rows against gt-step peers, the rest against unit steps) |")
    print(head)
    print("|" + "---|" * 9)
    for name, r in results.items():
        ms = r["methods"]
        def best_peer(policy, ms=ms):  # like with like: ground-truth step lengths or not
            peers = [v["ate"] for k, v in ms.items() if k.startswith("OpenCV") and ("gt steps" in k) == policy]
            return min(peers) if peers else float("nan")

        for label, v in ms.items():
            best = best_peer("scale gt" in label or "gt steps" in label)
            print(f"| {name} ({r['frames']} fr, {r['size']}) | {label} | {v['ate']:.4f} | {v['rpe_t']:.4f} | "
                  f"{v['rpe_r']:.3f} | {v['dir_med']:.2f} | {v['rot_med']:.3f} | {v['fps']:.1f} | "
                  f"{v['ate'] / best:.2f} |")

    for name, r in results.items():
        d = r["methods"].get("nfvo (default)")
        if d and "stage_ms" in d:
            print(stage_line(name, d))


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from nfvo.metrics.plots import _plane

    names = [n for n in results if "static" not in n]
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4.5), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        ms = results[name]["methods"]
        ref = np.array(next(iter(ms.values()))["aligned"])
        gt = np.array(next(iter(ms.values()))["gt"])
        i, j = _plane(gt if len(gt) else ref)
        ax.plot(gt[:, i], gt[:, j], "k--", label="ground truth")
        for label in ("nfvo (default)", "nfvo --refine none (the layer's pose, unrefined)",
                      "nfvo on GT normal flow (bound)", "OpenCV KLT (unit steps)", "OpenCV ORB (unit steps)"):
            if label in ms:
                P = np.array(ms[label]["aligned"])
                ax.plot(P[:, i], P[:, j], label=f"{label} ({ms[label]['ate']:.3f} m)")
        ax.set_title(name)
        ax.set_aspect("equal", "datalim")
        ax.legend(fontsize=7)
    fig.suptitle("Sim(3)-aligned estimates against ground truth (top view)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
