"""Shared pieces of benchmarks/vo_suite.py and benchmarks/track_speed.py: the validation sequences (real ones from
../shared/data, rendered ones cached under benchmarks/out/suite), ground-truth statistics, TrackConfig overrides
from the command line and the machine state (git commit, load average) recorded beside every result.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
OUT = ROOT / "benchmarks" / "out"
SUITE = OUT / "suite"
sys.path.insert(0, str(ROOT / "benchmarks"))

FIGURES = ("dir", "rot", "ate")  # the figures of the worst-ratio row: direction, rotation, Sim(3) ATE
FIGURE_KEYS = {"dir": "dir_med", "rot": "rot_med", "ate": "ate"}
TUM = DATA / "tum" / "rgbd_dataset_freiburg1_rpy"


@dataclass
class SuiteSequence:
    """One sequence of the suite: where it is, how to open it and which figures it is scored on."""

    name: str
    path: Path
    kwargs: dict = field(default_factory=dict)
    scored: tuple[str, ...] = FIGURES
    static: bool = False
    render: dict | None = None  # synthesize() arguments of a rendered sequence
    note: str = ""

    def open(self):
        from nfvo.io.sequences import open_sequence

        if self.render is not None and not self.path.is_dir():
            render(self.path, self.render)
        return open_sequence(self.path, **self.kwargs)


# Fresh seeds (training used 0-10); each chosen from the camera path so the sequence shows what it is named for.
RENDERED = (
    ("synth-drive", {"profile": "driving", "seed": 1001}, "0.8 m/frame, one slow stretch"),
    # speed 1.5 cm/frame (not the profile's 8 mm) so that translation direction is scored here too, unlike TUM
    ("synth-handheld-fast", {"profile": "handheld", "seed": 1002, "rot_rate": 4.0, "speed": 0.015},
     "fast rotation, up to ~8 deg/frame, pure-rotation stretches"),
    ("synth-drone", {"profile": "drone", "seed": 1005}, "3-D wandering, a pure-rotation stretch"),
    ("synth-stop-and-go", {"profile": "driving", "seed": 1007, "speed_profile": "stop-and-go"},
     "stops and tenfold speed changes"),
)


def real_sequences(p000: tuple[int, int] = (80, 100)) -> list[SuiteSequence]:
    """The real sequences with ground truth that are present."""
    seqs = []
    if (DATA / "tartanair" / "P000").is_dir():
        name = "P000-val" if p000 == (80, 100) else f"P000-{p000[0]}-{p000[1] - 1}"
        seqs.append(SuiteSequence(name, DATA / "tartanair" / "P000", {"start": p000[0], "stop": p000[1]},
                                  note=f"TartanAir frames {p000[0]}-{p000[1] - 1}"))
    if (DATA / "kitti" / "s1").is_dir():
        seqs.append(SuiteSequence("kitti-s1", DATA / "kitti" / "s1",
                                  {"gt": str(DATA / "kitti" / "poses" / "s1.txt")}, note="highway, ~1 m/frame"))
    if TUM.is_dir():
        seqs.append(SuiteSequence("tum-fr1-rpy", TUM, scored=("rot",),
                                  note="2.5 mm/frame: rotation scored only"))
    if (DATA / "euroc" / "micro").is_dir():
        seqs.append(SuiteSequence("euroc-static", DATA / "euroc" / "micro", scored=("rot",), static=True,
                                  note="static camera: zero-motion check (path length), direction undefined"))
    return seqs


def rendered_sequences(frames: int, size: tuple[int, int]) -> list[SuiteSequence]:
    seqs = []
    for name, kw, note in RENDERED:
        args = {**kw, "frames": frames, "size": size}
        tag = "_".join(f"{k}{v}" for k, v in sorted(kw.items()) if k != "profile")
        path = SUITE / f"{kw['profile']}_{tag}_{frames}f_{size[0]}x{size[1]}"
        seqs.append(SuiteSequence(name, path, render=args, note=f"seed {kw['seed']}, {note}"))
    return seqs


def render(path: Path, args: dict) -> None:
    from nfvo.synth.layouts import synthesize

    print(f"rendering {path.name} ...", file=sys.stderr, flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    synthesize(path, "tartanair", **args)  # atomic: a killed render leaves nothing to be mistaken for a cache


JITTER_GREY = 0.01  # grey levels: a hundredth of the images' quantisation step


def jitter_frames(seed: int) -> None:
    """Perturb every frame read from now on by Gaussian noise of JITTER_GREY grey levels, from ``seed`` and the
    frame's index (so the prefetch threads' order does not matter). The same footage to any camera, but not to a
    solver whose path is sensitive to rounding: runs with a few seeds give the noise band of every figure."""
    from nfvo.io.sequences import Frame, Sequence

    finish = Sequence._finish

    def jittered(self, i, path, img, depth=True):
        frame = finish(self, i, path, img, depth)
        if not isinstance(frame, Frame):
            return frame
        noise = np.random.default_rng([seed, i]).normal(0.0, JITTER_GREY, frame.gray.shape)
        return dataclasses.replace(frame, gray=(frame.gray + noise).astype(np.float32))

    Sequence._finish = jittered


def gt_stats(seq) -> dict:
    """Per-frame motion of the ground truth: what the sequence asks of a method."""
    from nfvo.geometry.lie import relative_poses, rotation_angle

    rel = relative_poses(seq.ground_truth.poses)
    rot = np.degrees(rotation_angle(rel[:, :3, :3]))
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    return {"frames": len(seq), "size": f"{seq.camera.width}x{seq.camera.height}",
            "rot_med": float(np.median(rot)), "rot_max": float(rot.max()), "step_med": float(np.median(step)),
            "step_max": float(step.max()), "moving_pairs": int((step > 0.01).sum()), "pairs": len(rel),
            "path_m": float(step.sum())}


def path_length(poses: np.ndarray) -> float:
    """Length (estimate's units) of a (N, 4, 4) camera-to-world path."""
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


def parse_sets(items: list[str], files: tuple[str, ...] = ()) -> dict:
    """TrackConfig keyword arguments of config ``files`` (paths or preset names) and then ``["keep=0.3",
    "max_rotation_change=none"]``, typed and validated as ``nfvo track --config/--set`` does: the keys that
    differ from the defaults, and every key that is set."""
    from nfvo.errors import NfvoError
    from nfvo.pipeline.config import TrackConfig, load_config, parse_set

    try:
        config = load_config(files, items)
        keys = [k for item in items for k in parse_set(item)]
    except NfvoError as exc:
        raise SystemExit(f"--config/--set: {exc}") from None
    default = TrackConfig()
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(TrackConfig)
            if f.name in keys or getattr(config, f.name) != getattr(default, f.name)}


def machine_state() -> dict:
    """What the numbers depend on beyond the arguments: the commit (and whether src/ differs from it, since src/
    is edited while benchmarks run), the load average and the CPU count."""
    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return {"commit": git("rev-parse", "--short", "HEAD"), "src_modified": git("status", "--short", "src"),
            "loadavg": list(os.getloadavg()), "cpus": os.cpu_count()}


def stage_line(name: str, row: dict) -> str:
    """The line after a table that says where nfvo's time went on ``name`` and how its pairs were decided (a
    result row with ``stage_ms``, ``policies`` and ``inits``)."""
    stages = ", ".join(f"{k} {v:.0f}" for k, v in row["stage_ms"].items())
    return f"\n{name}: nfvo default ms/pair: {stages}; policies {row['policies']}; starts {row['inits']}"


def step_blocks(est: np.ndarray, truth: np.ndarray, block: int, moving_m: float,
                min_pairs: int = 1) -> list[tuple[int, float]]:
    """(first pair of the block, median estimated / true step over its moving pairs, over the first block's) per
    block of ``block`` pairs, of camera positions est and truth (N, 3) of the same frames, in any units and frames
    (step lengths need no alignment); a pair moves when its true step exceeds ``moving_m``, and a block needs at
    least ``min_pairs`` moving pairs."""
    n = min(len(est), len(truth))
    e = np.linalg.norm(np.diff(est[:n], axis=0), axis=1)
    t = np.linalg.norm(np.diff(truth[:n], axis=0), axis=1)
    ratio, moving = e / np.maximum(t, 1e-12), t > moving_m
    blocks = [(b, float(np.median(ratio[b:b + block][moving[b:b + block]]))) for b in range(0, n - 1, block)
              if moving[b:b + block].sum() >= min_pairs]
    return [(b, r / blocks[0][1]) for b, r in blocks] if blocks else []


BAND = (0.8, 1.25)  # the band a long run's block ratios must stay in (relative to the first block)


def plot_blocks(curves: dict, path: Path, title: str, block: int) -> None:
    """Draw block ratios ({label: [(first pose, ratio), ...]}, as :func:`step_blocks` gives) against the frame,
    on a log axis with :data:`BAND` shaded, into the PNG ``path`` (written to a temp file, then renamed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=110)
    for label, blocks in curves.items():
        b = np.array(blocks, np.float64)
        ax.plot(b[:, 0] + block / 2, b[:, 1], marker="o", label=label)
    ax.axhspan(*BAND, color="0.9", zorder=0, label=f"x{BAND[0]}-{BAND[1]} of the first block")
    ax.set_yscale("log")
    ax.set_xlabel("frame")
    ax.set_ylabel("block step / first block's")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".partial" + path.suffix)
    fig.savefig(tmp)
    tmp.rename(path)


def fmt(x: float, digits: int = 2) -> str:
    if x is None or not np.isfinite(x):
        return "-" if x is None or np.isnan(x) else "inf"
    return f"{x:.{digits}f}"
