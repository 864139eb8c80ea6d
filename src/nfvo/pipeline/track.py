"""``track``: a sequence's trajectory, streamed to a file and resumable; ``pair_rows``: its pairs alone.

Streaming: one line per final pose is appended (and flushed) to ``OUT.partial``; every few poses a checkpoint
(the stream's state and the counts so far) goes to ``OUT.partial.state.json``; at the end ``OUT.partial`` is
renamed to ``OUT`` (a KITTI-format ``OUT`` gets ``OUT.json``, the record of its rows' frames, just
before: :mod:`nfvo.io.sidecar`). Memory does not grow with the sequence. ``resume=True`` continues from the checkpoint, so
a killed run finishes with the same bytes as an uninterrupted one. ``OUT.lock`` keeps a second run off the
same output while the first runs.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field

from nfvo.choices import OUTPUT_FORMATS
from nfvo.errors import FrameError, InputError, NfvoError
from nfvo.io.sidecar import frame_record
from nfvo.pipeline.config import TrackConfig
from nfvo.pipeline.frontend import Frontend
from nfvo.pipeline.output import RunFiles, pose_line
from nfvo.pipeline.pair import CSV_COLUMNS, FramePose
from nfvo.pipeline.stream import PoseStream, StreamState

CHECKPOINT_SECONDS = 2.0  # a lagging backend's state is larger: checkpoint it at most this often


@dataclass
class TrackSummary:
    """What a run did.

    Attributes:
        out: the trajectory file. frames: frames selected in the sequence; poses: poses written (fewer where
            frames were skipped or a video ended early). pairs: pairs solved in this run (after a resume: since
            it). wall_s, fps: this run's wall time and pairs per second. stage_ms: mean milliseconds per pair of
            each stage. flags, policies, inits: counts over every pair of the trajectory; refined: pairs whose
            patch-depth refinement was taken; failed: pairs whose motion could not be measured (they repeat the
            previous pair's). flow: the normal-flow method; work_size: (width, height) flow and pose ran at;
            resumed_from: poses that were already written when this run started. window: for ``scale=window``,
            one [frame index, solved, cost, scale_reset] per pose after the first: whether the window's solve
            converged for the pair, its mean robust cost per observation, and whether the step had to be
            re-anchored (no patch linked it to the trajectory's scale).
    """

    out: str
    frames: int
    flow: str
    work_size: tuple[int, int]
    poses: int = 0
    pairs: int = 0
    wall_s: float = 0.0
    fps: float = float("nan")
    stage_ms: dict = field(default_factory=dict)
    flags: dict = field(default_factory=dict)
    policies: dict = field(default_factory=dict)
    inits: dict = field(default_factory=dict)
    refined: int = 0
    failed: int = 0
    resumed_from: int = 0
    window: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


class _Counts:
    """Counts over the trajectory's pairs, kept across a resume."""

    def __init__(self, state: dict | None = None):
        state = state or {}
        self.flags, self.policies, self.inits = (Counter(state.get(k, {})) for k in ("flags", "policies", "inits"))
        self.refined, self.failed = int(state.get("refined", 0)), int(state.get("failed", 0))
        self.window = list(state.get("window", []))
        self.rows = [list(r) for r in state.get("rows", [])]  # the written rows' frame positions, as [first, last]

    def add_row(self, position: int) -> None:
        if self.rows and self.rows[-1][1] == position - 1:
            self.rows[-1][1] = position
        else:
            self.rows.append([position, position])

    def positions(self) -> list[int]:
        """The positions in the selection of the frames written, row by row."""
        return [p for first, last in self.rows for p in range(first, last + 1)]

    def add(self, pose: FramePose) -> None:
        pair = pose.pair
        self.flags.update(pair.layer.flags)
        self.policies.update([pair.policy])
        self.inits.update([pair.layer.init])
        self.refined += pair.refined
        self.failed += pair.failed
        if pose.window:
            w = pose.window
            self.window.append([pose.index, w["solved"], w["cost"], w["scale_reset"]])

    def to_dict(self) -> dict:
        return {"flags": dict(self.flags), "policies": dict(self.policies), "inits": dict(self.inits),
                "refined": self.refined, "failed": self.failed, "window": self.window, "rows": self.rows}


def _fingerprint(config: TrackConfig, seq, fmt: str) -> str:
    key = f"{config.fingerprint()} {fmt} {seq.path} {list(seq.frame_indices[:3])} {len(seq)}"
    return hashlib.sha1(key.encode()).hexdigest()[:16]


def track(
    seq,
    out: str | os.PathLike,
    config: TrackConfig | None = None,
    *,
    fmt: str = "tum",
    resume: bool = False,
    on_pose: Callable[[FramePose, int], None] | None = None,
    frontend: Frontend | None = None,
) -> TrackSummary:
    """Run the pipeline over a :class:`~nfvo.io.sequences.Sequence` and write its trajectory to ``out``.

    Args:
        seq: the sequence (any layout); its timestamps become the trajectory's.
        out: trajectory file (camera-to-world; the first pose is identity).
        config: :class:`~nfvo.pipeline.config.TrackConfig`.
        fmt: ``tum`` (timestamped) or ``kitti`` (12 numbers per pose, no time).
        resume: continue a killed run from ``out.partial`` (see the module docstring).
        on_pose: callback(pose, poses_written) after each pose is written (progress).
        frontend: a fresh :class:`~nfvo.pipeline.frontend.Frontend` for ``seq.camera`` and ``config``.
    Returns:
        :class:`TrackSummary`.
    Raises:
        NfvoError: bad settings or input, another run writing ``out``, or no pair of the sequence measurable.
    """
    config = config or TrackConfig()
    config.validate()
    if fmt not in OUTPUT_FORMATS:
        raise NfvoError(f"unknown output `fmt` {fmt!r}; choose one of {', '.join(OUTPUT_FORMATS)}")
    if len(seq) < 2:
        raise InputError(f"{seq.path}: {len(seq)} frame selected; tracking needs at least 2")
    files = RunFiles(out)
    fingerprint = _fingerprint(config, seq, fmt)
    with files.locked():
        checkpoint, complete = files.read_checkpoint(fingerprint, len(seq)) if resume else (None, False)
        frontend = frontend if frontend is not None else Frontend(seq.camera, config)
        summary = TrackSummary(str(out), len(seq), frontend.flow_method, (frontend.work.width, frontend.work.height))
        if complete:
            summary.poses = summary.resumed_from = len(seq)
            return summary
        _run(seq, config, fmt, files, fingerprint, checkpoint, frontend, on_pose, summary)
    return summary


def _run(seq, config, fmt, files: RunFiles, fingerprint, checkpoint, frontend, on_pose, summary) -> None:
    """Stream the poses into the partial file with checkpoints, then rename it (or clean up on failure)."""
    state = None if checkpoint is None else StreamState.from_dict(checkpoint["stream"])
    stream = PoseStream(seq, config, frontend=frontend, state=state)
    counts = _Counts(None if checkpoint is None else checkpoint["counts"])
    done = summary.resumed_from = 0 if checkpoint is None else int(checkpoint["done"])
    t_start = last_checkpoint = time.perf_counter()
    write_ms = 0.0
    try:
        with files.open_partial(fmt, checkpoint) as fh:
            for pose in stream:
                t = time.perf_counter()
                fh.write(pose_line(fmt, pose.timestamp, pose.T_wc))
                fh.flush()
                done += 1
                counts.add_row(pose.index)
                if pose.pair is not None:
                    counts.add(pose)
                if stream.at_checkpoint and (stream.backend.lag == 0 or t - last_checkpoint > CHECKPOINT_SECONDS):
                    files.write_checkpoint({"fingerprint": fingerprint, "done": done,
                                            "stream": stream.state().to_dict(), "counts": counts.to_dict()})
                    last_checkpoint = t
                write_ms += 1e3 * (time.perf_counter() - t)
                if on_pose is not None:
                    on_pose(pose, done)
        pairs_total = sum(counts.policies.values())
        if pairs_total and counts.failed + counts.policies.get("static", 0) == pairs_total:
            raise InputError(_total_failure(seq, counts))
    except FrameError as exc:  # a bad frame late in a long run: keep what is done for a resume past it
        raise FrameError(exc.what, _resume_hint(files, done)) from None
    except BaseException as exc:
        # bad input cannot be resumed: leave nothing behind; an interrupted run keeps OUT.partial for a resume
        if isinstance(exc, NfvoError) or (done <= 1 and checkpoint is None):
            files.discard()
        raise
    files.finish(frame_record(seq, counts.positions(), fmt) if fmt == "kitti" else None)
    wall = time.perf_counter() - t_start
    summary.poses, summary.pairs, summary.wall_s = done, stream.pairs, wall
    summary.fps = stream.pairs / wall if wall > 0 else float("nan")
    stage_ms = {**stream.stage_ms, "write": write_ms}
    summary.stage_ms = {k: v / max(stream.pairs, 1) for k, v in stage_ms.items()}
    summary.flags, summary.policies, summary.inits = dict(counts.flags), dict(counts.policies), dict(counts.inits)
    summary.refined, summary.failed = counts.refined, counts.failed
    summary.window = counts.window


def _resume_hint(files: RunFiles, done: int) -> str:
    return (f"{files.partial} keeps the {done} poses written so far: fix the frame and rerun with `resume`, or rerun "
            "with `resume` and `skip_bad` to continue past it")


def _total_failure(seq, counts: _Counts) -> str:
    """Why nothing could be measured: every pair static (no motion above the flow's noise) or unmeasurable."""
    static = counts.policies.get("static", 0)
    if static:
        return (f"{seq.path}: nothing could be measured: {static} of {sum(counts.policies.values())} pairs show no "
                f"motion above the flow's noise and {counts.failed} could not be solved; check that the camera "
                "moves and the frames are footage (not one image repeated, not noise)")
    why = ", ".join(f"{k} {v}" for k, v in counts.flags.most_common(3)) or "no usable pixels"
    return (f"{seq.path}: no pair of the sequence could be measured ({why}); check that the frames are exposed "
            "and textured, the intrinsics (`intrinsics` or `fov`) and the weights")


WINDOW_COLUMNS = ("window_solved", "window_cost", "scale_reset")
POSE_COLUMNS = (*CSV_COLUMNS, *WINDOW_COLUMNS)  # the rows of ``nfvo pose``


def pair_rows(seq, config: TrackConfig | None = None, *, frontend: Frontend | None = None) -> Iterator[dict]:
    """Every consecutive pair's final row in order (:data:`POSE_COLUMNS`: the PairResult's columns and the
    window's diagnostics, empty for per-pair step lengths), without a trajectory file: what ``nfvo pose``
    writes."""
    config = config or TrackConfig()
    config.validate()
    for pose in PoseStream(seq, config, frontend=frontend):
        if pose.pair is not None:
            w = pose.window
            yield {**pose.pair.row(), "window_solved": w.get("solved", ""), "window_cost": w.get("cost", ""),
                   "scale_reset": w.get("scale_reset", "")}
