"""Memory and speed of `nfvo track` on a long stream: resident memory against frames processed.

A 10k-frame sequence must not grow memory. Input: a video of TartanAir P000's 100 frames at 640x480
played forwards then backwards (ping-pong, so the motion stays continuous) until --frames frames, MJPG, cached
under benchmarks/out/memory/. `nfvo track` (the installed CLI, default settings, TartanAir intrinsics) runs in a
subprocess, with any ``--set`` settings; its resident set size (VmRSS) is read from /proc every --every seconds beside the number of poses
written so far (lines of OUT.partial). Prints RSS at checkpoints, the peak, the ratio of the final RSS to the RSS
at the first checkpoint, the run's frames/s, and how the trajectory's scale wanders along the run (step lengths
against P000's ground truth in the video's order, per block of --block poses, 250 by default).

    .venv/bin/python benchmarks/track_memory.py [--frames 10000] [--every 2] [--block 250] [--set scale=direct]
        [--plot docs/p000_video_scale.png]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _suite import DATA, plot_blocks, step_blocks

ROOT = Path(__file__).resolve().parents[1]
P000 = DATA / "tartanair" / "P000"
OUT = ROOT / "benchmarks" / "out" / "memory"
SCALE_BLOCK = 250  # poses per row of the scale-along-the-run table
TARTANAIR = ["--intrinsics", "320,320,320,240"]  # TartanAir's published intrinsics


def make_video(frames: int) -> Path:
    import cv2

    path = OUT / f"p000_pingpong_{frames}.avi"
    if path.is_file():
        return path
    images = sorted((P000 / "image_left").glob("*.png"))
    if not images:
        raise SystemExit(f"{P000}: no TartanAir P000 frames (the development data folder {DATA})")
    grey = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in images]
    order = pingpong(len(grey), frames)
    OUT.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".partial.avi")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"MJPG"), 10, grey[0].shape[::-1], False)
    for i in order:
        writer.write(grey[i])
    writer.release()
    tmp.rename(path)
    return path


def pingpong(count: int, frames: int) -> np.ndarray:
    """(frames,) source frame of each video frame: forwards then backwards, without repeated end frames."""
    cycle = list(range(count)) + list(range(count - 2, 0, -1))
    return np.array([cycle[i % len(cycle)] for i in range(frames)])


def scale_along_run(traj: Path, frames: int, block: int = SCALE_BLOCK) -> list[tuple[int, float]]:
    """(first pose of the block, median estimated / true step length over the block's moving pairs, divided by
    the first block's) per block of ``block`` poses: how the trajectory's scale wanders over a long run. The
    truth is P000's ground-truth positions in the video's order (step lengths need no frame convention)."""
    from nfvo.io.trajectory import read_trajectory

    positions = np.loadtxt(P000 / "pose_left.txt")[:, :3]
    truth = positions[pingpong(len(positions), frames)]
    est = read_trajectory(traj, "tum").poses[:, :3, 3]
    return step_blocks(est, truth, block, 0.01)  # metres: P000's slowest pairs (~3 mm) mostly turn


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def count_lines(path: Path) -> int:
    try:
        with open(path, "rb") as f:
            return sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 16), b""))
    except OSError:
        return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--every", type=float, default=2.0, help="seconds between readings")
    ap.add_argument("--block", type=int, default=SCALE_BLOCK, help="poses per block of the scale table")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="a setting of nfvo track (repeatable), e.g. scale=direct")
    ap.add_argument("--plot", type=Path, help="draw the scale along the run into this PNG (e.g. docs/...png)")
    a = ap.parse_args()
    video = make_video(a.frames)
    out = OUT / "traj.txt"
    partial = out.with_name(out.name + ".partial")
    nfvo = Path(sys.executable).with_name("nfvo")
    cmd = [str(nfvo), "track", str(video), "--out", str(out), *TARTANAIR, "--json", "--force",
           *(x for kv in a.sets for x in ("--set", kv))]
    t0 = time.perf_counter()
    summary_file = OUT / "track_summary.json"  # a file, not a pipe: the summary of a long run outgrows a pipe's buffer
    readings = []  # (seconds, poses written, RSS MB)
    with open(summary_file, "w") as sink:
        proc = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.DEVNULL, text=True)
        while proc.poll() is None:
            mb = rss_mb(proc.pid)
            if mb is not None:  # OUT.partial is renamed at the end: the count never goes back
                done = max(count_lines(partial), readings[-1][1] if readings else 0)
                readings.append((time.perf_counter() - t0, done, mb))
            time.sleep(a.every)
    stdout = summary_file.read_text()
    if proc.returncode != 0:
        raise SystemExit(f"nfvo track failed with exit {proc.returncode}: {' '.join(cmd)}")
    summary = json.loads(stdout)
    r = np.array(readings)
    settings = ", ".join(a.sets) or "default settings"
    print(f"nfvo track on {video.name} ({a.frames} frames 640x480, {settings}): "
          f"{summary['fps']:.1f} frames/s over the run, wall {summary['wall_s']:.0f} s")
    print("| poses written | RSS MB |")
    print("|---|---|")
    checkpoints = [c for c in (100, 500, 1000, 2000, 5000, 10_000, 20_000) if c <= a.frames]
    first = None
    for c in checkpoints:
        i = int(np.searchsorted(r[:, 1], c))
        if i < len(r):
            first = first or r[i, 2]
            print(f"| {int(r[i, 1])} | {r[i, 2]:.0f} |")
    print(f"peak RSS {r[:, 2].max():.0f} MB; last reading {r[-1, 2]:.0f} MB at {int(r[-1, 1])} poses; "
          f"last / first checkpoint = {r[-1, 2] / first:.3f}")
    scale = scale_along_run(out, a.frames, a.block)
    print("\nscale along the run (median estimated / true step, over the first block's):")
    print(" ".join(f"{b}: {r:.2f}" for b, r in scale))
    if a.plot:
        plot_blocks({settings: scale}, a.plot, f"P000 ping-pong video, {a.frames} frames, {settings}", a.block)
    (OUT / "track_memory.json").write_text(json.dumps({"readings": readings, "summary": summary, "scale": scale}, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
