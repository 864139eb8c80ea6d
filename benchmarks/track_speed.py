"""Tracking speed of nfvo against the OpenCV KLT peer, both measured in the same run on the same frames.

Sequences: TartanAir P000 (all 100 frames), KITTI s1 (51 frames), TUM fr1/rpy (150 frames). For each sequence and
thread count (1 and 2: ``TrackConfig(threads=N)`` for torch and ``cv2.setNumThreads(N)`` for OpenCV, both sides),
runs alternate nfvo, KLT, nfvo, KLT ... ``--repeats`` times so that machine noise hits both, and the medians are
reported. nfvo: ``track(seq, out, TrackConfig(threads=N))`` with everything else default, frames/s = pairs / the
wall time of the chain from the first read to the written trajectory (networks loaded before the clock starts, a
3-frame warm-up run first); its per-stage ms/pair are ``TrackSummary.stage_ms``. KLT: opencv_vo.relative_pose
chained as benchmarks/vo_accuracy.run_opencv, reading frames from the same Sequence. CPU ms/pair (process time,
every thread) is given beside wall time because the machine is shared; the load average at start and end too.
The flow estimator alone (the default's normal flow, DIS and NFlowNet at the working size, on frames read
beforehand, one pair after another on one thread) is timed in the same alternation: no pipeline that computes
this flow for every pair runs faster than the machine's cores / its CPU seconds per pair, so that rate over KLT's
is the ceiling of nfvo / KLT with the shipped flow, whatever the pose stages cost.

Absolute frames/s differ 2-5x between machines: the ratio nfvo / KLT is the figure.

    .venv/bin/python benchmarks/track_speed.py [--repeats 3] [--threads 1,2] [--only P000,kitti]

Writes benchmarks/out/track_speed.json and prints the tables (progress on stderr).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time

from _suite import DATA, OUT, TUM, fmt, machine_state

SEQUENCES = (
    ("P000", DATA / "tartanair" / "P000", {}),
    ("kitti-s1", DATA / "kitti" / "s1", {"gt": str(DATA / "kitti" / "poses" / "s1.txt")}),
    ("tum-fr1-rpy", TUM, {}),
)


def time_nfvo(seq, threads: int, out) -> dict:
    from nfvo.pipeline.config import TrackConfig
    from nfvo.pipeline.frontend import Frontend
    from nfvo.pipeline.track import track

    config = TrackConfig(threads=threads)
    frontend = Frontend(seq.camera, config)  # loads the networks: outside both clocks
    cpu = time.process_time()
    summary = track(seq, out, config, frontend=frontend)
    cpu = time.process_time() - cpu
    return {"fps": summary.fps, "wall_s": summary.wall_s, "pairs": summary.pairs, "cpu_s": cpu,
            "stage_ms": summary.stage_ms, "config": dataclasses.asdict(config)}


def time_klt(seq) -> dict:
    from vo_accuracy import run_opencv

    cpu = time.process_time()
    poses, wall, extra = run_opencv(seq, "klt")
    cpu = time.process_time() - cpu
    return {"fps": (len(poses) - 1) / wall, "wall_s": wall, "pairs": len(poses) - 1, "cpu_s": cpu, **extra}


def time_flow(seq, threads: int) -> dict:
    """The default's normal flow alone, pair after pair on one thread (frames read first)."""
    import torch

    from nfvo.pipeline.config import TrackConfig
    from nfvo.pipeline.frontend import Frontend

    frontend = Frontend(seq.camera, TrackConfig(threads=threads))
    frames = list(seq.frames())
    torch.set_num_threads(threads)
    frontend.normal_flow(frames[0], frames[1])  # first-call costs
    cpu, wall = time.process_time(), time.perf_counter()
    for f0, f1 in zip(frames[:-1], frames[1:], strict=True):
        frontend.normal_flow(f0, f1)
    pairs = len(frames) - 1
    return {"cpu_ms": 1e3 * (time.process_time() - cpu) / pairs,
            "wall_ms": 1e3 * (time.perf_counter() - wall) / pairs}


def median_stages(runs: list[dict]) -> dict:
    return {k: statistics.median(r["stage_ms"][k] for r in runs) for k in runs[0]["stage_ms"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    p.add_argument("--only", default=None, help="comma-separated substrings of sequence names")
    p.add_argument("--table", action="store_true", help="print the tables of benchmarks/out/track_speed.json only")
    a = p.parse_args()
    if a.table:
        print_tables(json.loads((OUT / "track_speed.json").read_text()))
        return
    import cv2

    from nfvo.io.sequences import open_sequence
    from nfvo.pipeline.config import TrackConfig
    from nfvo.pipeline.track import track

    threads = [int(t) for t in a.threads.split(",")]
    results = {"command": " ".join(sys.argv), "repeats": a.repeats, "start": machine_state(), "sequences": {}}
    tmp = OUT / "track_speed"
    tmp.mkdir(parents=True, exist_ok=True)
    for name, path, kwargs in SEQUENCES:
        if (a.only and not any(s in name for s in a.only.split(","))) or not path.is_dir():
            continue
        seq = open_sequence(path, **kwargs)
        entry = results["sequences"][name] = {"frames": len(seq), "size": f"{seq.camera.width}x{seq.camera.height}",
                                              "threads": {}}
        for n in threads:
            cv2.setNumThreads(n)
            # warm-up: first-call costs of torch and OpenCV stay out of the timed runs
            track(open_sequence(path, **kwargs, stop=3), tmp / "warmup.txt", TrackConfig(threads=n))
            nfvo, klt, flow = [], [], []
            for i in range(a.repeats):
                nfvo.append(time_nfvo(seq, n, tmp / f"{name}.txt"))
                klt.append(time_klt(seq))
                flow.append(time_flow(seq, n))
                print(f"{name} threads {n} run {i + 1}/{a.repeats}: nfvo {nfvo[-1]['fps']:.2f} fps, "
                      f"KLT {klt[-1]['fps']:.1f} fps, load {os.getloadavg()[0]:.2f}", file=sys.stderr, flush=True)
            med = {side: {k: statistics.median(r[k] for r in runs) for k in ("fps", "wall_s", "cpu_s")}
                   for side, runs in (("nfvo", nfvo), ("klt", klt))}
            med["nfvo"]["stage_ms"] = median_stages(nfvo)
            med["flow"] = {k: statistics.median(r[k] for r in flow) for k in ("cpu_ms", "wall_ms")}
            ceiling = results["start"]["cpus"] * 1e3 / med["flow"]["cpu_ms"]  # frames/s of the flow alone, all cores
            entry["threads"][n] = {"median": med, "ratio": med["nfvo"]["fps"] / med["klt"]["fps"],
                                   "ceiling": ceiling / med["klt"]["fps"], "nfvo_runs": nfvo, "klt_runs": klt,
                                   "flow_runs": flow}
            (OUT / "track_speed.json").write_text(json.dumps(results, indent=1, default=float))
    results["end"] = machine_state()
    (OUT / "track_speed.json").write_text(json.dumps(results, indent=1, default=float))
    print_tables(results)
    print("\nwrote benchmarks/out/track_speed.json")


def print_tables(results: dict) -> None:
    seqs = results["sequences"]
    s, e = results["start"], results["end"]
    print(f"\n## nfvo tracking speed against OpenCV KLT (median of {results['repeats']} alternating runs; "
          f"commit {s['commit']}{' + modified src' if s['src_modified'] else ''}; {s['cpus']} CPUs; "
          f"load average {s['loadavg'][0]:.2f} at start, {e['loadavg'][0]:.2f} at end)\n")
    klt_rates = ", ".join(f"{name} {fmt(t['median']['klt']['fps'], 1)} fps ({n} thr)"
                          for name, v in seqs.items() for n, t in v["threads"].items())
    print(f"**This machine's OpenCV KLT rate: {klt_rates}.** Absolute rates differ 2-5x between machines; the ratio "
          "is the figure.\n")
    print("| sequence | frames | size | threads | nfvo frames/s | KLT frames/s | **nfvo / KLT** | paired ratios "
          "median (min-max) | nfvo CPU ms/pair | KLT CPU ms/pair | flow alone CPU ms/pair | ceiling / KLT |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, v in seqs.items():
        for n, t in v["threads"].items():
            m = t["median"]
            pairs = v["frames"] - 1
            # each nfvo run against the KLT run right after it: the two saw nearly the same load
            paired = [a["fps"] / b["fps"] for a, b in zip(t["nfvo_runs"], t["klt_runs"], strict=True)]
            print(f"| {name} | {v['frames']} | {v['size']} | {n} | {m['nfvo']['fps']:.2f} | {m['klt']['fps']:.1f} | "
                  f"**{t['ratio']:.3f}** | {statistics.median(paired):.3f} ({min(paired):.3f}-{max(paired):.3f}) | "
                  f"{1e3 * m['nfvo']['cpu_s'] / pairs:.0f} | "
                  f"{1e3 * m['klt']['cpu_s'] / pairs:.0f} | {fmt(m.get('flow', {}).get('cpu_ms'), 0)} | "
                  f"{fmt(t.get('ceiling'), 3)} |")
    print(f"\nceiling / KLT: the flow estimator alone on all {s['cpus']} cores "
          "(cores x 1000 / its CPU ms per pair) over KLT's frames/s: what nfvo / KLT could reach with the shipped "
          "flow if every pose stage cost nothing.")
    stages = list(next(iter(next(iter(seqs.values()))["threads"].values()))["median"]["nfvo"]["stage_ms"])
    print("\nnfvo ms/pair by stage (median over the runs). The flows of the next two pairs run in prefetch threads "
          "beside the solve of this one, so the stages add up to more than the wall time; flow_wait: the solve "
          "waiting on them.\n")
    print("| sequence | threads | " + " | ".join(stages) + " | wall ms/pair |")
    print("|---|---|" + "---|" * (len(stages) + 1))
    for name, v in seqs.items():
        for n, t in v["threads"].items():
            st = t["median"]["nfvo"]["stage_ms"]
            print(f"| {name} | {n} | " + " | ".join(f"{st.get(k, float('nan')):.1f}" for k in stages) +
                  f" | {1e3 / t['median']['nfvo']['fps']:.0f} |")


if __name__ == "__main__":
    main()
