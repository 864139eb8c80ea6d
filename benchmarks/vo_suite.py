"""The validation suite every default is chosen on: nfvo against the better OpenCV peer on every dev sequence.

Sequences: TartanAir P000 validation frames 80-99, KITTI s1, TUM fr1/rpy (rotation scored only: 2.5 mm/frame),
EuRoC micro (static camera: a zero-motion check, the estimated path length beside the ATE, no direction), and four
rendered sequences with fresh seeds (1001+; training used 0-10), 100 frames at 640x480 by default, cached under
benchmarks/out/suite: a drive, a hand-held sequence with fast rotation (up to ~8 deg/frame), a drone and a
stop-and-go drive.

Methods: nfvo default (``TrackConfig()``, so the table follows the default), each start (``init`` posenet,
essential, search, constant-velocity, the rest default), nfvo with ground-truth step lengths (``scale="gt"``: the
bound the window's scale is measured against), the default with every solved pair's rotation and direction from
the ground truth and its step from the window (``gt-motion``, a diagnostic: the window's own scale error), the
direct keyframe window (``direct``: ``scale="direct"``) and unit steps (``unit-steps``: ``scale="none"``, the
frontend alone, the cost the direct window is measured against), and the OpenCV peers (KLT, ORB; unit steps, a failed pair repeating the previous motion, as
benchmarks/vo_accuracy.run_opencv). ``--set FIELD=VALUE`` overrides TrackConfig fields in every nfvo row (for
tuning) and ``--label`` names such a run.

Figures (docs/EVALUATION.md, benchmarks/vo_accuracy.pair_errors): median translation-direction error (deg, pairs
moving > 1 cm), median rotation error (deg/frame), ATE RMSE after Sim(3) alignment (m), RPE over 1 frame, the
estimated path length after the alignment's scale, frames/s (pairs / wall time of the chain, networks loaded).
The last row of the table is the worst over sequences of nfvo default / min(KLT, ORB) for direction, rotation
and ATE separately, with the sequence that gave it; below it, per sequence, those ratios, the window's scale
consistency nfvo default ATE / nfvo scale=gt ATE and the default's step-scale drift and noise
(vo_accuracy.scale_drift). ``--loso`` checks a tuned choice by leaving one sequence out.

    .venv/bin/python benchmarks/vo_suite.py                      # nfvo, scale=gt, KLT, ORB (~5 min, 2 cores)
    .venv/bin/python benchmarks/vo_suite.py --methods all        # every start as well (~10 min)
    .venv/bin/python benchmarks/vo_suite.py --methods nfvo --set max_rotation_change=4 --label rot4
    .venv/bin/python benchmarks/vo_suite.py --loso benchmarks/out/vo_suite.json benchmarks/out/vo_suite_rot4.json
    options: --only kitti,synth-drive  --frames 100  --size 640x480

Writes benchmarks/out/vo_suite.json (or vo_suite_LABEL.json with --label) after every row and prints the tables;
progress lines go to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from _suite import (
    FIGURE_KEYS,
    FIGURES,
    OUT,
    SUITE,
    fmt,
    gt_stats,
    jitter_frames,
    machine_state,
    parse_sets,
    path_length,
    real_sequences,
    rendered_sequences,
    stage_line,
)

# key: (row name, TrackConfig fields of the row on top of the --set overrides; None = an OpenCV peer)
METHODS = {
    "nfvo": ("nfvo default", {}),
    "posenet": ("nfvo init=posenet", {"init": "posenet"}),
    "essential": ("nfvo init=essential", {"init": "essential"}),
    "search": ("nfvo init=search", {"init": "search"}),
    "constant-velocity": ("nfvo init=constant-velocity", {"init": "constant-velocity"}),
    "gt-scale": ("nfvo scale=gt", {"scale": "gt"}),
    "direct": ("nfvo scale=direct", {"scale": "direct"}),
    "unit-steps": ("nfvo scale=none", {"scale": "none"}),
    "gt-motion": ("nfvo motion=gt (window steps)", {}),
    "klt": ("OpenCV KLT (unit steps)", None),
    "orb": ("OpenCV ORB (unit steps)", None),
}
DEFAULT_METHODS = ("nfvo", "gt-scale", "klt", "orb")
# diagnostic rows: the default with what the frontend gives a moving pair replaced by the truth (not a candidate)
ORACLES = ("gt-scale", "gt-motion")
PEERS = ("klt", "orb")
DEFAULT_JSON = OUT / "vo_suite.json"


def suite(frames: int, size: tuple[int, int]):
    return real_sequences() + rendered_sequences(frames, size)


def truth_motion_frontend(camera, config):
    """A Frontend whose solved pairs take the ground truth's rotation and translation direction, their step
    lengths left to the backend: the window's own scale error, apart from the per-pair motion's."""
    from nfvo.geometry.lie import inverse
    from nfvo.geometry.motion import discrete_from_velocity, velocity_from_discrete
    from nfvo.pipeline.frontend import Frontend

    class TruthMotion(Frontend):
        def __call__(self, f0, f1, ms=None, evidence=None):
            pair = super().__call__(f0, f1, ms, evidence)
            if pair.policy != "solved" or f0.gt_pose is None or f1.gt_pose is None:
                return pair
            t, w = velocity_from_discrete((inverse(f0.gt_pose) @ f1.gt_pose)[None])
            V = t[0] / max(float(np.linalg.norm(t[0])), 1e-12)  # a standing pair: V = 0, no step
            return dataclasses.replace(pair, V=V, Omega=w[0], T_rel=discrete_from_velocity(pair.scale * V, w[0])[0])

    return TruthMotion(camera, config)


def run_nfvo(seq, out: Path, config, frontend=None):
    from nfvo.io.trajectory import read_trajectory
    from nfvo.pipeline.track import track

    out.parent.mkdir(parents=True, exist_ok=True)
    summary = track(seq, out, config, frontend=frontend)  # wall time from the first read to the file, networks loaded
    extra = {"stage_ms": summary.stage_ms, "policies": summary.policies, "inits": summary.inits,
             "failed": summary.failed, "refined": summary.refined, "config": dataclasses.asdict(config)}
    return read_trajectory(out, "tum").poses, summary.wall_s, extra


def score_row(poses, seq, wall, extra, static: bool) -> dict:
    from vo_accuracy import score

    r = score(poses, seq, wall, extra)
    for bulky in ("aligned", "gt"):
        r.pop(bulky)
    r["path_m"] = path_length(poses) * r["scale"]  # metres of the Sim(3)-aligned estimate
    if static:
        # a Sim(3) fit to a still camera shrinks any estimate to nothing: score it as written, from the first pose
        from nfvo.io.trajectory import from_poses
        from nfvo.metrics.evaluate import EvalOptions, evaluate

        res = evaluate(from_poses(seq.timestamps, poses), seq.ground_truth, EvalOptions(align="none",
                                                                                          align_origin=True))
        r.update(ate=res.ate.rmse, rpe_t=res.rpe.trans.rmse, rpe_r=res.rpe.rot.rmse, scale=1.0,
                 path_m=path_length(poses))
    return r


def run_row(key: str, sq, seq, sets: dict, label: str, done: dict) -> dict:
    from nfvo.pipeline.config import TrackConfig
    from vo_accuracy import run_opencv

    name, fields = METHODS[key]
    if fields is None:
        poses, wall, extra = run_opencv(seq, key)
        return score_row(poses, seq, wall, extra, sq.static)
    config = TrackConfig(**{**sets, **fields})
    for other, row in done.items():  # a start that is the default's own: the same output, not run twice
        if key not in ORACLES and row.get("config") and TrackConfig(**row["config"]).fingerprint() == \
                config.fingerprint():
            return {**row, "same_as": other}
    out = SUITE / "traj" / (label or "default") / f"{sq.name}_{key}.txt"
    frontend = truth_motion_frontend(seq.camera, config) if key == "gt-motion" else None
    poses, wall, extra = run_nfvo(seq, out, config, frontend)
    return score_row(poses, seq, wall, extra, sq.static)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help=f"comma-separated of {', '.join(METHODS)}, or 'all' (default: {','.join(DEFAULT_METHODS)})")
    p.add_argument("--only", default=None, help="comma-separated substrings of sequence names")
    p.add_argument("--config", dest="configs", action="append", default=[], metavar="FILE|PRESET",
                   help="settings of every nfvo row from a config file or preset (before --set)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE",
                   help="TrackConfig override for every nfvo row (repeatable), e.g. max_rotation_change=4")
    p.add_argument("--label", default=None, help="name of this run; writes benchmarks/out/vo_suite_LABEL.json")
    p.add_argument("--frames", type=int, default=100, help="frames of each rendered sequence")
    p.add_argument("--size", default="640x480", help="size of the rendered sequences")
    p.add_argument("--jitter", type=int, default=None, metavar="SEED",
                   help="perturb every frame by 0.01 grey levels of noise from SEED: run a few seeds for the figures' "
                        "noise band (the direct window's path is sensitive to rounding)")
    p.add_argument("--loso", nargs="+", metavar="FILE", help="leave-one-sequence-out check of candidate runs")
    p.add_argument("--band", nargs="+", metavar="FILE",
                   help="noise bands: runs of one label with and without --jitter grouped (LABEL, LABEL_jSEED), "
                        "each figure's median and range per sequence, and the worst ratio of the medians")
    p.add_argument("--loso-figure", default="all", choices=("all", *FIGURES),
                   help="the ratio the candidates are chosen on (all: the worst of the three)")
    a = p.parse_args()
    if a.loso:
        loso(a.loso, a.loso_figure)
        return
    if a.band:
        band(a.band)
        return
    keys = list(METHODS) if a.methods == "all" else [k.strip() for k in a.methods.split(",")]
    unknown = [k for k in keys if k not in METHODS]
    if unknown:
        raise SystemExit(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(METHODS)} or all")
    if "nfvo" in keys:  # first, so that a start equal to the default can reuse its row
        keys.remove("nfvo")
        keys.insert(0, "nfvo")
    sets = parse_sets(a.sets, tuple(a.configs))
    if a.jitter is not None:
        jitter_frames(a.jitter)
    w, h = (int(v) for v in a.size.lower().split("x"))

    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(2)  # the thread settings of vo_accuracy: torch 1 (TrackConfig.threads), OpenCV 2
    out_json = OUT / (f"vo_suite_{a.label}.json" if a.label else "vo_suite.json")
    from nfvo.pipeline.config import TrackConfig

    results = {"label": a.label or "default", "command": " ".join(sys.argv), "sets": sets, "jitter": a.jitter,
               "default_config": dataclasses.asdict(TrackConfig()), "start": machine_state(), "sequences": {}}
    t0 = time.perf_counter()
    for sq in suite(a.frames, (w, h)):
        if a.only and not any(s in sq.name for s in a.only.split(",")):
            continue
        seq = sq.open()
        entry = results["sequences"][sq.name] = {"info": {**gt_stats(seq), "note": sq.note}, "scored": sq.scored,
                                                  "static": sq.static, "methods": {}}
        for key in keys:
            t = time.perf_counter()
            r = entry["methods"][key] = run_row(key, sq, seq, sets, a.label, entry["methods"])
            print(f"[{time.perf_counter() - t0:6.0f} s] {sq.name:20s} {METHODS[key][0]:28s} dir {fmt(r['dir_med'])}"
                  f"  rot {fmt(r['rot_med'], 3)}  ATE {fmt(r['ate'], 4)}  path {fmt(r['path_m'], 3)} m"
                  f"  {fmt(r['fps'], 1)} fps  ({time.perf_counter() - t:.0f} s)", file=sys.stderr, flush=True)
            write(out_json, results)
    results["end"] = machine_state()
    results["wall_s"] = time.perf_counter() - t0
    write(out_json, results)
    print_tables(results, peer_pool([results]))
    print(f"\nwrote {out_json} ({results['wall_s']:.0f} s; load average {results['start']['loadavg'][0]:.2f} at "
          f"start, {results['end']['loadavg'][0]:.2f} at end)")


def write(path: Path, results: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1, default=float))
    tmp.replace(path)


def peer_pool(runs: list[dict]) -> dict:
    """sequence -> {peer key: row}: the peers of these runs, else those of benchmarks/out/vo_suite.json (the peers
    depend on the frames only, so a tuning run with ``--methods nfvo`` is scored against them); a sequence of the
    same name at another length or size (``--frames 300``) takes no peers from a run of the other."""
    pool: dict = {}
    shape: dict = {}
    extra = [json.loads(DEFAULT_JSON.read_text())] if DEFAULT_JSON.is_file() else []
    for run in [*runs, *extra]:
        for name, entry in run["sequences"].items():
            frames = (entry["info"]["frames"], entry["info"]["size"])
            if shape.setdefault(name, frames) != frames:
                continue
            for k in PEERS:
                if k in entry["methods"]:
                    pool.setdefault(name, {}).setdefault(k, entry["methods"][k])
    return pool


def ratios(row: dict, peers: dict, scored) -> dict:
    """figure -> nfvo / min(KLT, ORB) for the figures the sequence is scored on (NaN where a peer is missing)."""
    out = {}
    for fig in scored:
        key = FIGURE_KEYS[fig]
        vals = [peers[k][key] for k in PEERS if k in peers]
        best = min(vals) if len(vals) == len(PEERS) else float("nan")
        out[fig] = row[key] / best if best > 0 else (float("inf") if row[key] > 0 else 1.0)
    return out


def print_tables(results: dict, pool: dict) -> None:
    seqs = results["sequences"]
    borrowed = [n for n, e in seqs.items() if "nfvo" in e["methods"] and not set(PEERS) <= set(e["methods"])]
    print(f"\n## nfvo validation suite ({results['label']}; overrides {results['sets'] or 'none'}; "
          f"commit {results['start']['commit']}{' + modified src' if results['start']['src_modified'] else ''})\n")
    print("| sequence | frames | size | GT rot deg/frame med / max | GT step m med / max | moving pairs | GT path m "
          "| scored | about |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, e in seqs.items():
        i = e["info"]
        print(f"| {name} | {i['frames']} | {i['size']} | {i['rot_med']:.2f} / {i['rot_max']:.2f} | "
              f"{i['step_med']:.3f} / {i['step_max']:.3f} | {i['moving_pairs']}/{i['pairs']} | {i['path_m']:.3f} | "
              f"{', '.join(e['scored'])} | {i['note']} |")
    print("\nFigures in parentheses are not scored on that sequence (not in the last row). path: length of the "
          "estimated path after the Sim(3) scale; on the static sequence ATE, RPE and path are of the estimate as "
          "written (no alignment, first poses matched): the zero-motion check, against the GT path above.\n")
    print("| sequence | method | dir err med deg | rot err med deg/frame | ATE m | RPE t m | RPE r deg | path m "
          "| frames/s | failed pairs |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, e in seqs.items():
        for key, r in e["methods"].items():
            cell = {fig: fmt(r[FIGURE_KEYS[fig]], 4 if fig == "ate" else 2 if fig == "dir" else 3)
                    for fig in FIGURES}
            cell = {fig: v if fig in e["scored"] else f"({v})" for fig, v in cell.items()}
            same = f" (= {METHODS[r['same_as']][0]})" if "same_as" in r else ""
            print(f"| {name} | {METHODS[key][0]}{same} | {cell['dir']} | {cell['rot']} | {cell['ate']} | "
                  f"{fmt(r['rpe_t'], 4)} | {fmt(r['rpe_r'], 3)} | {fmt(r['path_m'], 3)} | {fmt(r['fps'], 1)} | "
                  f"{r.get('failed', '-')} |")
    per_seq = {}
    for name, e in seqs.items():
        if "nfvo" in e["methods"]:
            per_seq[name] = ratios(e["methods"]["nfvo"], pool.get(name, {}), e["scored"])
    worst = {}
    for fig in FIGURES:
        vals = [(v[fig], n) for n, v in per_seq.items() if fig in v and np.isfinite(v[fig])]
        worst[fig] = max(vals) if vals else (float("nan"), "-")
    print(f"| **worst ratio nfvo / better peer** | nfvo default / min(KLT, ORB) | "
          f"**{fmt(worst['dir'][0])}** ({worst['dir'][1]}) | **{fmt(worst['rot'][0])}** ({worst['rot'][1]}) | "
          f"**{fmt(worst['ate'][0])}** ({worst['ate'][1]}) | | | | | |")
    moving = [(v["rot"], n) for n, v in per_seq.items() if not seqs[n]["static"] and np.isfinite(v.get("rot", np.nan))]
    if moving and max(moving) != worst["rot"]:
        # a peer that fails every static pair returns the identity, which is exactly right there
        print(f"\nrotation worst ratio on the moving sequences alone: {fmt(max(moving)[0])} ({max(moving)[1]})")
    if borrowed:
        print(f"\n(peers of {', '.join(borrowed)} from {DEFAULT_JSON.relative_to(OUT.parent.parent)}: this run did "
              "not run them)")
    print("\n| sequence | dir nfvo / better peer | rot nfvo / better peer | ATE nfvo / better peer "
          "| ATE nfvo default / nfvo scale=gt (window scale consistency) | ATE nfvo motion=gt / scale=gt "
          "| nfvo step scale: drift %/100 frames, noise % |")
    print("|---|---|---|---|---|---|---|")
    for name, v in per_seq.items():
        e = seqs[name]["methods"]
        has_t = "ate" in seqs[name]["scored"]
        gt, motion = (e[k]["ate"] / e["gt-scale"]["ate"] if has_t and k in e and "gt-scale" in e else float("nan")
                      for k in ("nfvo", "gt-motion"))
        print(f"| {name} | {fmt(v.get('dir', float('nan')))} | {fmt(v.get('rot', float('nan')))} | "
              f"{fmt(v.get('ate', float('nan')))} | {fmt(gt) if has_t else '- (no translation)'} | "
              f"{fmt(motion) if has_t else '-'} | {drift_cell(e['nfvo']) if has_t else '-'} |")
    if any("direct" in e["methods"] for e in seqs.values()):
        direct_table(seqs, pool)
    for name, e in seqs.items():
        d = e["methods"].get("nfvo")
        if d and "stage_ms" in d:
            print(stage_line(name, d))


def direct_table(seqs: dict, pool: dict) -> None:
    """The direct window's row against the better peer, against scale=gt, and its cost: frames/s over the
    unit-steps row's (the frontend alone) of the same run."""
    print("\n| sequence | direct dir / rot / ATE | / better peer | ATE direct / scale=gt | drift %/100 frames, noise % "
          "| frames/s direct / unit steps |")
    print("|---|---|---|---|---|---|")
    worst = {fig: [] for fig in FIGURES}
    for name, e in seqs.items():
        m = e["methods"]
        if "direct" not in m:
            continue
        d, has_t = m["direct"], "ate" in e["scored"]
        v = ratios(d, pool.get(name, {}), e["scored"])
        for fig in FIGURES:
            if np.isfinite(v.get(fig, np.nan)):
                worst[fig].append((v[fig], name))
        gt = d["ate"] / m["gt-scale"]["ate"] if has_t and "gt-scale" in m else float("nan")
        cost = d["fps"] / m["unit-steps"]["fps"] if "unit-steps" in m else float("nan")
        print(f"| {name} | {fmt(d['dir_med'])} / {fmt(d['rot_med'], 3)} / {fmt(d['ate'], 4)} | "
              f"{' / '.join(fmt(v.get(f, float('nan'))) for f in FIGURES)} | {fmt(gt) if has_t else '-'} | "
              f"{drift_cell(d) if has_t else '-'} | {fmt(d['fps'], 2)} / {fmt(m.get('unit-steps', {}).get('fps', float('nan')), 2)} = "
              f"{fmt(cost)} |")
    print("| **worst ratio** | | " + " / ".join(f"**{fmt(max(w)[0])}** ({max(w)[1]})" if w else "-"
                                           for w in worst.values()) + " | | | |")


def drift_cell(row: dict) -> str:
    """The step lengths' scale drift and noise of a row (vo_accuracy.scale_drift), '-' for runs before them."""
    if "scale_drift" not in row:
        return "-"
    return f"{row['scale_drift']:+.1f}, {row['scale_noise']:.1f}"


def loso(files: list[str], figure: str) -> None:
    """For each sequence: the candidate the other sequences' worst ratio chooses and its ratio on the one left out.

    Candidates are the nfvo rows of each file except ``scale=gt`` (``LABEL:method``), so one file of ``--methods
    all`` holds a candidate per start and a file per ``--set`` run holds one more each.
    """
    runs = [json.loads(Path(f).read_text()) for f in files]
    pool = peer_pool(runs)
    table: dict = {}  # candidate -> sequence -> worst ratio over the chosen figures
    for run in runs:
        for name, e in run["sequences"].items():
            for key, row in e["methods"].items():
                if METHODS[key][1] is None or key in ORACLES or "same_as" in row:
                    continue
                r = ratios(row, pool.get(name, {}), e["scored"])
                figs = [r[f] for f in (e["scored"] if figure == "all" else [figure]) if f in r and not np.isnan(r[f])]
                if figs:
                    table.setdefault(f"{run['label']}:{key}", {})[name] = max(figs)
    if not table:
        raise SystemExit("--loso: no nfvo rows in these files")
    names = sorted(set.intersection(*(set(v) for v in table.values())))
    dropped = sorted(set.union(*(set(v) for v in table.values())) - set(names))
    if dropped:
        print(f"(not in every candidate, left out: {', '.join(dropped)})")
    def key(c, among):  # minimax; ties (common: one hard sequence dominates) go to the better second-worst ...
        return sorted((table[c][m] for m in among), reverse=True)

    worst = {c: max(v[n] for n in names) for c, v in table.items()}
    print(f"\n## Leave one sequence out ({figure} ratios, nfvo / better peer; {len(table)} candidates)\n")
    print("| candidate | worst ratio over all sequences | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    for c in sorted(table, key=lambda c: key(c, names)):
        print(f"| {c} | {fmt(worst[c])} | " + " | ".join(fmt(table[c][n]) for n in names) + " |")
    print("\n| left-out sequence | chosen on the others | its worst ratio on the others | its ratio on the left-out "
          "| best on the left-out alone |")
    print("|---|---|---|---|---|")
    for n in names:
        rest = [m for m in names if m != n]
        choice = min(table, key=lambda c: key(c, rest or names))
        best = min(table, key=lambda c: table[c][n])
        print(f"| {n} | {choice} | {fmt(max((table[choice][m] for m in rest), default=float('nan')))} | "
              f"{fmt(table[choice][n])} | {best} ({fmt(table[best][n])}) |")
    chosen = min(table, key=lambda c: key(c, names))
    print(f"\nchosen on all sequences: {chosen} (worst ratio {fmt(worst[chosen])}; ties broken by the next worst)")


def band(files: list[str]) -> None:
    """Per candidate (the runs of one label, jittered or not): each nfvo figure's median [min-max] over its runs,
    and the worst ratio of the medians to the better peer. A difference between candidates inside these ranges
    is rounding, not a choice."""
    groups: dict = {}
    for f in files:
        run = json.loads(Path(f).read_text())
        groups.setdefault(re.sub(r"_j\d+$", "", run["label"]), []).append(run)
    pool = peer_pool([r for g in groups.values() for r in g])

    def own(methods: dict) -> dict | None:  # the run's nfvo row: the default's, else the direct window's
        return methods.get("nfvo", methods.get("direct"))

    for label, runs in groups.items():
        if not any(own(e["methods"]) for r in runs for e in r["sequences"].values()):
            continue  # a peers-only run: its rows are the pool
        print(f"\n## {label}: median [range] of {len(runs)} runs (jitter seeds "
              f"{', '.join(str(r.get('jitter')) for r in runs)})\n")
        print("| sequence | dir ° | rot °/frame | ATE m | drift %/100 frames | frames/s |")
        print("|---|---|---|---|---|---|")
        worst: dict = {}
        for name, e in runs[0]["sequences"].items():
            rows = [own(r["sequences"][name]["methods"]) for r in runs if name in r["sequences"]]
            cells = []
            for key, digits in (("dir_med", 2), ("rot_med", 3), ("ate", 4), ("scale_drift", 1), ("fps", 2)):
                v = np.array([r.get(key) for r in rows], float)
                v = v[np.isfinite(v)]
                cells.append(f"{fmt(float(np.median(v)), digits)} [{fmt(v.min(), digits)}–{fmt(v.max(), digits)}]"
                             if len(v) else "-")
            med = {k: float(np.median([r[k] for r in rows])) if all(r[k] is not None for r in rows) else np.nan
                   for k in FIGURE_KEYS.values()}
            for fig, ratio in ratios(med, pool.get(name, {}), e["scored"]).items():
                if np.isfinite(ratio) and ratio > worst.get(fig, (-1, ""))[0]:
                    worst[fig] = (ratio, name)
            print(f"| {name} | " + " | ".join(cells) + " |")
        print("\nworst ratio of the medians: " + ", ".join(f"{f} {fmt(r)} ({n})" for f, (r, n) in worst.items()))


if __name__ == "__main__":
    main()
