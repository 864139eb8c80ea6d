"""``nfvo track SEQ --out traj.txt``: the whole visual odometry, sequence in, TUM trajectory out."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click
from click.core import ParameterSource

from nfvo.choices import DEVICES, OUTPUT_FORMATS, SCALES
from nfvo.cli._common import console, print_json, progress, warn
from nfvo.cli._sequence_options import sequence_kwargs, tracking_sequence_options
from nfvo.pipeline.config import TrackConfig, presets

_D = TrackConfig()  # every option's default is the library's (one place decides them)
# the settings a command-line option sets directly; every other one is a config key (docs/CONFIG.md)
_DIRECT = ("scale", "posenet", "device")
_PIPELINE = [
    click.option("--config", "config_files", multiple=True, metavar="FILE|PRESET",
                 help=f"Settings from a YAML file of `key: value` lines, or a shipped preset "
                      f"({', '.join(presets())}; direct = --scale direct with the frontend at 640x480, paper = the "
                      "seed paper's pipeline). Repeatable; every key, its unit and default: docs/CONFIG.md."),
    click.option("--set", "config_sets", multiple=True, metavar="KEY=VALUE",
                 help="One setting, after --config and the options below (e.g. --set flow=dis-medium, "
                      "--set work_height=480). Repeatable."),
    click.option("--dump-config", is_flag=True,
                 help="Print the effective settings as a config file (for --config) and exit."),
    click.option("--scale", type=click.Choice(tuple(s for s in SCALES if s != "posenet")), default=_D.scale,
                 show_default=True,
                 help="Step lengths: window = measured against each other through patch depths shared by the "
                      "last frames (the unit is the first step: PoseNet's with --posenet, else 1); gt = the "
                      "ground truth's (evaluation protocol: needs ground truth); none = unit steps; direct = every "
                      "pose from the images themselves, a photometric keyframe window (experimental, slower; "
                      "--config direct also runs the frontend at 640x480)."),
    click.option("--posenet/--no-posenet", default=_D.posenet, show_default=True,
                 help="Load PoseNet: one more start of the layer, and its first step sets the trajectory's unit "
                      "(roughly metres where PoseNet is right; without it the unit is the first step)."),
    click.option("--device", type=click.Choice(DEVICES), default=_D.device, show_default=True,
                 help="Where the networks run."),
]


def pipeline_options(func):
    """The options of the pipeline, shared by ``nfvo track`` and ``nfvo pose``."""
    for option in reversed(_PIPELINE):
        func = option(func)
    return func


def config_from(o: dict):
    """TrackConfig from the command's options (pops them): the defaults, then ``--config`` files in order, then
    the options given on the command line, then ``--set``; None after printing it for ``--dump-config``."""
    from nfvo.pipeline.config import apply_settings, load_config

    ctx = click.get_current_context()
    given = {k: o.pop(k) for k in _DIRECT}
    given = {k: v for k, v in given.items() if ctx.get_parameter_source(k) != ParameterSource.DEFAULT}
    files, sets, dump = o.pop("config_files"), o.pop("config_sets"), o.pop("dump_config")
    config = apply_settings(load_config(files), given, "the command line")
    config = load_config(sets=sets, base=config)
    if dump:
        click.echo(config.to_yaml(), nl=False)
        return None
    return config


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


def require(**values) -> None:
    """A usage error for the first argument or option in ``values`` (name -> value) that was not given (they
    are optional only for ``--dump-config``)."""
    for name, value in values.items():
        if value is None:
            shown = name.upper() if name == "seq" else f"--{name}"
            raise click.UsageError(f"missing {'argument' if name == 'seq' else 'option'} {shown}")


def interrupted(out: str) -> None:
    """The line a user reads after Ctrl-C: how to continue."""
    click.echo(f"nfvo: interrupted; {out}.partial holds the poses so far: rerun the same command with --resume "
               "to continue", err=True)


MOSTLY_STATIC = 0.5  # share of static pairs above which a run is warned about: its trajectory is mostly guessed


def static_fraction(summary) -> float | None:
    """The share of the run's pairs that were static (None without pairs)."""
    pairs = sum(summary.policies.values())
    return summary.policies.get("static", 0) / pairs if pairs else None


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
    if pairs and static_fraction(summary) > MOSTLY_STATIC:
        found.append(f"mostly static: {static} of {pairs} pairs ({100 * static / pairs:.0f}%) show no motion above "
                     "the flow's noise, so their steps are zero; check that the camera moves and the frames are "
                     "footage")
    for message in found:
        warn(message)
    return found


@click.command("track")
@click.argument("seq", metavar="SEQ", required=False)
@click.option("--out", type=click.Path(dir_okay=False),
              help="Trajectory file (camera-to-world, the sequence's timestamps, first pose identity); missing "
                   "folders are created. With --format kitti, OUT.json beside it records the frames of its rows "
                   "(read by nfvo eval).")
@click.option("--format", "fmt", type=click.Choice(OUTPUT_FORMATS), default="tum", show_default=True,
              help="TUM (timestamp tx ty tz qx qy qz qw) or KITTI (12 numbers of the 3x4 pose, no time).")
@pipeline_options
@tracking_sequence_options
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
    if config is None:
        return
    require(seq=seq, out=out)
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
    d = {**summary.to_dict(), "config": dataclasses.asdict(config)}
    d["static_fraction"] = static_fraction(summary)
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
