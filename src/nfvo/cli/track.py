"""``nfvo track SEQ --out traj.txt``: the whole visual odometry, sequence in, TUM trajectory out."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click

from nfvo.choices import DEVICES, INITS, OUTPUT_FORMATS, REFINES, SCALES, SCORES, TRACK_FLOWS, WEIGHTINGS
from nfvo.cli._common import console, print_json, progress, warn
from nfvo.cli._sequence_options import sequence_kwargs, sequence_options
from nfvo.pipeline.config import TrackConfig

_D = TrackConfig()  # every option's default is the library's (one place decides them)
_PIPELINE = [
    click.option("--flow", type=click.Choice(TRACK_FLOWS), default=_D.flow, show_default=True,
                 help="Normal flow: auto = NFlowNet when its checkpoint is shipped, else dis-medium; "
                      "groundtruth = from depth + ground-truth poses (evaluation upper bound)."),
    click.option("--weights", type=click.Path(dir_okay=False), default=None,
                 help="NFlowNet checkpoint (implies --flow nflownet) [default: shipped]."),
    click.option("--posenet-weights", type=click.Path(dir_okay=False), default=None,
                 help="PoseNet checkpoint [default: shipped]."),
    click.option("--init", type=click.Choice(INITS), default=_D.init, show_default=True,
                 help="Start of the cheirality layer: auto = every start there is (the five-point essential "
                      "matrix of the flow's own optical flow, the previous pair's motion, PoseNet's with "
                      "--posenet), the trust region centred on the data's, the refinement's cost choosing; "
                      "posenet = PoseNet's pose (+ the previous pair's); search = a coarse search over "
                      "translation directions; constant-velocity = the previous pair's; essential = the "
                      "five-point start (+ the previous pair's)."),
    click.option("--posenet/--no-posenet", default=_D.posenet, show_default=True,
                 help="Load PoseNet for --init auto (one more start) and --scale window (its first step sets "
                      "the trajectory's unit, roughly metres where PoseNet is right; without it the unit is "
                      "the first step)."),
    click.option("--scale", type=click.Choice(SCALES), default=_D.scale, show_default=True,
                 help="Step lengths: window = measured against each other through patch depths shared by the "
                      "last --window frames (the unit is the first step: PoseNet's with --posenet, else 1); "
                      "posenet = PoseNet's |V| pair by pair; gt = the ground truth's "
                      "(evaluation protocol: needs ground truth); none = unit steps."),
    click.option("--window", type=click.IntRange(min=2), default=_D.window, show_default=True,
                 help="Frames whose step lengths are solved together with --scale window; a pose is written "
                      "once it leaves the window."),
    click.option("--window-rotation/--no-window-rotation", default=_D.window_rotation, show_default=True,
                 help="Refine each pair's rotation in the window too (held near the frontend's); helps fast "
                      "turns on rendered footage, costs KITTI's ATE; doubles the window's cost."),
    click.option("--window-direction/--no-window-direction", default=_D.window_direction, show_default=True,
                 help="Refine each pair's translation direction in the window too (held near the frontend's); with "
                      "--window-rotation the window solves each pair's SE(3). Worse per-pair directions on KITTI."),
    click.option("--work-width", type=click.IntRange(min=32), default=_D.work_width, show_default=True,
                 help="Flow and pose run on the frames shrunk to fit in --work-width x --work-height "
                      "(aspect kept, intrinsics scaled; 640x480 -> 320x240, KITTI -> 640x194)."),
    click.option("--work-height", type=click.IntRange(min=32), default=_D.work_height, show_default=True,
                 help="See --work-width."),
    click.option("--max-pixels", type=click.IntRange(min=30), default=_D.max_pixels, show_default=True,
                 help="Pixels the cheirality layer sees per pair."),
    click.option("--keep", type=click.FloatRange(0, 1, min_open=True), default=_D.keep, show_default=True,
                 help="Fraction of valid pixels kept by --score before sampling --max-pixels."),
    click.option("--score", type=click.Choice(SCORES), default=_D.score, show_default=True,
                 help="Pixel ranking: image-gradient magnitude, or the flow's confidence (NFlowNet's error head; "
                      "for an external flow such as dis-medium the learned scorer nfvo.flow.confidence, which "
                      "costs one backward flow and a small network per pair)."),
    click.option("--weighting", type=click.Choice(WEIGHTINGS), default=_D.weighting,
                 show_default=True, help="Per-pixel weights in the cheirality loss."),
    click.option("--refine", type=click.Choice(REFINES), default=_D.refine, show_default=True,
                 help="Refine the layer's pose with one positive inverse depth per image patch "
                      "(nfvo.pose.patchdepth), on the best --refine-keep pixels by --score."),
    click.option("--refine-keep", type=click.FloatRange(0, 1, min_open=True), default=_D.refine_keep, show_default=True,
                 help="Fraction of valid pixels the refinement keeps by --score."),
    click.option("--refine-pixels", type=click.IntRange(min=30), default=_D.refine_pixels, show_default=True,
                 help="Pixels the refinement sees per pair."),
    click.option("--device", type=click.Choice(DEVICES), default=_D.device, show_default=True,
                 help="Where the networks run."),
    click.option("--prefetch/--no-prefetch", default=_D.prefetch, show_default=True,
                 help="Compute the next two pairs' normal flows in threads of their own while this pair is solved "
                      "(same output; faster with a free core, slower on a saturated CPU)."),
]


def pipeline_options(func):
    """The options of the pipeline, shared by ``nfvo track`` and ``nfvo pose``."""
    for option in reversed(_PIPELINE):
        func = option(func)
    return func


def config_from(o: dict):
    """TrackConfig from the command's options (pops them)."""
    from nfvo.pipeline.config import TrackConfig

    flow = o.pop("flow")
    weights = o.pop("weights")
    if weights is not None and flow == "auto":
        flow = "nflownet"
    names = [f.name for f in dataclasses.fields(TrackConfig) if f.name in o]  # the pipeline options given
    return TrackConfig(flow=flow, flow_weights=weights, **{name: o.pop(name) for name in names})


def open_checked(path: str, seq_kwargs: dict, config, outputs: dict, force: bool = False, plot: str | None = None):
    """The sequence, with the output paths checked against its files (:func:`guard_sequence_outputs`), every
    frame's header checked and the options that need ground truth validated: all before any work."""
    from nfvo.cli._outputs import guard_sequence_outputs
    from nfvo.errors import NfvoError
    from nfvo.io.sequences import open_sequence

    seq = open_sequence(path, **seq_kwargs, warn=warn)
    guard_sequence_outputs(seq, outputs, force, plot=plot)
    seq.check_sizes()
    if (config.scale == "gt" or config.flow == "groundtruth") and seq.ground_truth is None:
        raise NfvoError(f"{path}: --scale gt / --flow groundtruth need ground truth; pass --gt FILE")
    if config.flow == "groundtruth" and not seq.has_depth:
        raise NfvoError(f"{path}: --flow groundtruth needs depth maps (TartanAir or TUM layout)")
    return seq


def interrupted(out: str) -> None:
    """The line a user reads after Ctrl-C: how to continue."""
    click.echo(f"nfvo: interrupted; {out}.partial holds the poses so far: rerun the same command with --resume "
               "to continue", err=True)


MOSTLY_STATIC = 0.5  # share of static pairs above which a run is warned about: its trajectory is mostly guessed


def warn_counts(summary) -> list[str]:
    """Warn of poses missing from the output, pairs that could not be measured and a mostly static run; returns
    the warnings (``--json`` carries them)."""
    pairs = sum(summary.policies.values())
    static = summary.policies.get("static", 0)
    found = []
    if summary.poses < summary.frames:
        found.append(f"wrote {summary.poses} poses for {summary.frames} selected frames (frames were skipped or "
                     "the sequence ended early; see the warnings above)")
    if summary.failed:
        found.append(f"{summary.failed} of {pairs} pairs could not be measured and repeat the previous pair's "
                     "motion")
    if pairs and static / pairs > MOSTLY_STATIC:
        found.append(f"mostly static: {static} of {pairs} pairs ({100 * static / pairs:.0f}%) show no motion above "
                     "the flow's noise, so their steps are zero; check that the camera moves and the frames are "
                     "footage")
    for message in found:
        warn(message)
    return found


@click.command("track")
@click.argument("seq", metavar="SEQ")
@click.option("--out", required=True, type=click.Path(dir_okay=False),
              help="Trajectory file (camera-to-world, the sequence's timestamps, first pose identity); missing "
                   "folders are created. With --format kitti, OUT.json beside it records the frames of its rows "
                   "(read by nfvo eval).")
@click.option("--format", "fmt", type=click.Choice(OUTPUT_FORMATS), default="tum", show_default=True,
              help="TUM (timestamp tx ty tz qx qy qz qw) or KITTI (12 numbers of the 3x4 pose, no time).")
@pipeline_options
@sequence_options
@click.option("--resume", is_flag=True, help="Continue a killed run from OUT.partial.")
@click.option("--plot", type=click.Path(dir_okay=False), default=None,
              help="PNG of the trajectory against the ground truth (needs ground truth; checked before the run).")
@click.option("--force", is_flag=True,
              help="Write OUT or --plot even where it is one of the sequence's files or inside its image folders.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary (frames, fps, per-stage ms, flags).")
def track_cmd(seq: str, out: str, fmt: str, resume: bool, plot: str | None, force: bool, as_json: bool,
              **options) -> None:
    """Track the camera through SEQ (any layout `nfvo info` reads) and write its trajectory.

    Normal flow -> starts -> cheirality layer -> patch-depth refinement -> step lengths -> chained poses,
    streamed to OUT.partial and renamed to OUT at the end. With --gt FILE, ATE (Sim3-aligned) and RPE are
    printed as `nfvo eval` would (for EuRoC, against the ground truth moved into the camera frame).
    """
    from nfvo.errors import NfvoError
    from nfvo.pipeline.frontend import Frontend
    from nfvo.pipeline.track import track

    seq_kwargs = sequence_kwargs(options)
    gt_given = seq_kwargs.get("gt") is not None
    config = config_from(options)
    sequence = open_checked(seq, seq_kwargs, config, {"out": out}, force, plot=plot)
    _guard_record(sequence, out, fmt, force)
    if plot and sequence.ground_truth is None:
        raise NfvoError(f"{seq}: --plot needs ground truth; pass --gt FILE")
    frontend = Frontend(sequence.camera, config)  # loads the networks: a bad weights file fails before any output
    try:
        with progress("track", len(sequence), enabled=not as_json) as bar:
            summary = track(sequence, out, config, fmt=fmt, resume=resume, frontend=frontend,
                            on_pose=lambda pose, done: bar.update(done, _info(pose)))
    except KeyboardInterrupt:
        interrupted(out)
        click.get_current_context().exit(130)
    warnings = warn_counts(summary)
    result = _evaluate(out, fmt, sequence, plot, seq) if gt_given or plot else None
    d = summary.to_dict()
    pairs = sum(summary.policies.values())
    d["static_fraction"] = summary.policies.get("static", 0) / pairs if pairs else None
    d["warnings"] = warnings
    if result is not None:
        d["eval"] = {"ate": result.ate.as_dict(), "rpe_trans": result.rpe.trans.as_dict(),
                     "rpe_rot": result.rpe.rot.as_dict(), "matched": result.matched,
                     "scale": result.alignment.scale}
    if as_json:
        print_json(d)
        return
    _print_summary(summary, out, config, result)


def _guard_record(sequence, out: str, fmt: str, force: bool) -> None:
    """A KITTI output's frame record (OUT.json) must not replace one of the sequence's files either."""
    if fmt != "kitti" or force:
        return
    from nfvo.errors import InputError
    from nfvo.io.safety import sequence_inputs
    from nfvo.io.sidecar import sidecar_path

    record = sidecar_path(out)
    what = sequence_inputs(sequence).hit(record)
    if what is not None:
        raise InputError(f"{out}: its frame record {record.name} would {what}; choose another --out")


def _info(pose) -> str:
    return "" if pose.pair is None or pose.pair.policy == "solved" else pose.pair.policy


def _evaluate(out: str, fmt: str, sequence, plot: str | None, name: str):
    """Score the written file as ``nfvo eval OUT GT`` would: the same reading (a KITTI file with its frame
    record), the same association (the whole ground truth, the default tolerance), the same figures."""
    from nfvo.io.sidecar import read_estimate
    from nfvo.metrics.evaluate import EvalOptions, evaluate

    result = evaluate(read_estimate(out, fmt), sequence.gt_trajectory, EvalOptions())
    if plot:
        from nfvo.io.files import atomic_path
        from nfvo.metrics.plots import plot_eval

        with atomic_path(plot) as tmp:
            plot_eval(result, tmp, title=f"nfvo track {Path(name).name}  vs  ground truth")
    return result


def _print_summary(summary, out: str, config, result) -> None:
    if summary.pairs == 0 and summary.resumed_from == summary.poses:  # --resume of a finished run
        console().print(f"{out}: already complete ({summary.poses} poses); nothing to resume")
        _print_eval(result)
        return
    stages = "  ".join(f"{k} {v:.1f}" for k, v in summary.stage_ms.items())
    pairs = ", ".join(f"{k} {v}" for k, v in sorted(summary.policies.items()))
    resumed = f" (resumed after {summary.resumed_from})" if summary.resumed_from else ""
    console().print(f"{summary.poses} poses -> {out}{resumed}: {summary.fps:.1f} pairs/s at "
                    f"{summary.work_size[0]}x{summary.work_size[1]}, flow {summary.flow}, init {config.init}, "
                    f"scale {config.scale}")
    refined = f", refined {summary.refined}" if config.refine != "none" else ""
    resets = [w[0] for w in summary.window if w[3]]
    if resets:
        refined += f", scale re-anchored at frames {', '.join(map(str, resets[:8]))}{' ...' if len(resets) > 8 else ''}"
    console().print(f"  ms/pair: {stages}   pairs: {pairs}{refined}", style="dim")
    _print_eval(result)


def _print_eval(result) -> None:
    if result is not None:
        console().print(f"  ATE {result.ate.rmse:.4f} m (sim3, {result.matched} poses)   RPE trans "
                        f"{result.rpe.trans.rmse:.4f} m   rot {result.rpe.rot.rmse:.4f} deg")


COMMANDS = [track_cmd]
