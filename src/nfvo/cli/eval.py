"""``nfvo eval EST GT``: ATE, RPE and the KITTI metric of an estimated trajectory, equal to evo's figures."""

from __future__ import annotations

from pathlib import Path

import click

from nfvo.choices import ALIGN_MODES, DELTA_UNITS, MAX_DIFF_S, OUTPUT_FORMATS, TRAJECTORY_FORMATS
from nfvo.cli._common import console, print_json, warn
from nfvo.errors import InputError

_HELP = """Score the estimated trajectory EST against the ground truth GT.

\b
Formats (detected from name and content; --format/--gt-format override): tum (t tx ty tz qx qy qz qw),
kitti (12 numbers, 3x4 camera-to-world; optional times file, else matched by frame index: the frames
in EST.json when nfvo track wrote one, or --gt-start; two files of different lengths that state no frames
are refused; row by row with a timed file of as many poses), tartanair (pose_left.txt, NED, converted to
camera axes), euroc (ground-truth csv).

\b
Figures and the evo flags they equal (fmt = tum|kitti|euroc):
  ATE        evo_ape fmt GT EST -r trans_part  [-a | -as | -s] [--n_to_align N] [--align_origin]
             --t_max_diff D --t_offset O        (--align se3 | sim3 | scale; none: no flag)
  RPE        evo_rpe fmt GT EST -r trans_part | angle_deg  with the SAME alignment flags,
             --delta d --delta_unit f|m [--all_pairs]   (pairs chosen on the aligned estimate)
  --kitti    the KITTI devkit (segments 100..800 m, a start every 10 frames, all segments pooled),
             t_rel in %, r_rel in deg/100 m, after kitti-odom-eval's variant of --align
             (both relative to the first pose; scale: s = sum(p.q)/sum(p.p)).

The default alignment is sim3 (monocular scale is free); pass --align none for evo's default.
Exit codes: 0 ok, 1 a --max-* gate failed (one line says which), 2 bad input or usage.
"""


@click.command("eval", help=_HELP)
@click.argument("est", metavar="EST")
@click.argument("gt", metavar="GT")
@click.option("--format", "est_format", type=click.Choice(TRAJECTORY_FORMATS), help="Format of EST (default: detect).")
@click.option("--gt-format", type=click.Choice(TRAJECTORY_FORMATS), help="Format of GT (default: detect).")
@click.option("--est-times", type=click.Path(), help="KITTI times file of EST (one timestamp per line, s).")
@click.option("--gt-times", type=click.Path(), help="KITTI times file of GT.")
@click.option("--gt-start", type=click.IntRange(min=0), metavar="N",
              help="EST's first row is GT's frame N (rows one frame apart): for an EST without timestamps, frame "
                   "column or EST.json record (nfvo track writes one beside a KITTI output).")
@click.option(
    "--gt-sensor",
    type=click.Path(dir_okay=False),
    metavar="YAML",
    help="Move GT from the body into the camera frame with this sensor.yaml's T_BS (GT_cam = GT_body T_BS), "
    "as nfvo track --gt does for EuRoC (e.g. mav0/cam0/sensor.yaml). Without it GT is scored as given "
    "(evo's default: the body frame for EuRoC data.csv).",
)
@click.option(
    "--fps", type=float, default=10.0, show_default=True, help="Frame rate of files without timestamps."
)
@click.option("--max-diff", type=float, default=MAX_DIFF_S, show_default=True,
              help="Association window (s); nfvo track --gt uses the default.")
@click.option("--offset", type=float, default=0.0, show_default=True, help="Added to EST's timestamps (s).")
@click.option(
    "--align",
    type=click.Choice(ALIGN_MODES),
    default="sim3",
    show_default=True,
    help="Umeyama alignment of EST onto GT before ATE and RPE.",
)
@click.option("--align-first", type=int, metavar="N", help="Fit the alignment on the first N matched poses.")
@click.option(
    "--align-origin", is_flag=True, help="Move EST's first pose onto GT's (with --align none|scale)."
)
@click.option("--delta", type=float, default=1.0, show_default=True, help="RPE pair distance.")
@click.option("--delta-unit", type=click.Choice(DELTA_UNITS), default="frames", show_default=True)
@click.option("--all-pairs", is_flag=True, help="RPE over all pairs at distance delta, not consecutive ones.")
@click.option(
    "--kitti", "kitti", is_flag=True, help="Also the KITTI odometry metric (t_rel %, r_rel deg/100 m)."
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
@click.option("--max-ate", type=float, metavar="M", help="Exit 1 if ATE RMSE (m) exceeds M.")
@click.option(
    "--max-rpe-trans", type=float, metavar="M", help="Exit 1 if RPE translation RMSE (m) exceeds M."
)
@click.option(
    "--max-rpe-rot", type=float, metavar="DEG", help="Exit 1 if RPE rotation RMSE (deg) exceeds DEG."
)
@click.option(
    "--max-t-rel", type=float, metavar="PCT", help="Exit 1 if KITTI t_rel (%) exceeds PCT (implies --kitti)."
)
@click.option(
    "--plot", type=click.Path(dir_okay=False), help="Write a picture: top view and ATE over time (PNG)."
)
@click.option("--save-aligned", type=click.Path(dir_okay=False),
              help="Write the aligned, matched EST (missing folders are created).")
@click.option("--force", is_flag=True, help="Write --save-aligned or --plot even over one of the input files.")
@click.option(
    "--aligned-format",
    type=click.Choice(OUTPUT_FORMATS),
    default="tum",
    show_default=True,
    help="Format of --save-aligned: tum (t tx ty tz qx qy qz qw) or kitti (12 numbers of the 3x4 pose per "
    "line, a leading frame index when the matched frames are not 0..N-1).",
)
@click.pass_context
def eval_cmd(ctx: click.Context, est: str, gt: str, **o) -> None:
    from nfvo.io.sidecar import read_estimate
    from nfvo.io.trajectory import read_trajectory, write_trajectory
    from nfvo.metrics.evaluate import EvalOptions, evaluate

    _check_numbers(o)
    _guard(est, gt, o)
    kitti = o["kitti"] or o["max_t_rel"] is not None
    est_traj = read_estimate(est, o["est_format"], fps=o["fps"], times_path=o["est_times"], gt_start=o["gt_start"],
                             warn=warn)
    gt_traj = read_trajectory(gt, o["gt_format"], fps=o["fps"], times_path=o["gt_times"], warn=warn)
    _warn_other_ground_truth(est, gt)
    if o["gt_sensor"]:
        from nfvo.io.groundtruth import body_to_camera_of

        gt_traj = body_to_camera_of(gt_traj, o["gt_sensor"])
    options = EvalOptions(
        align=o["align"],
        align_first=o["align_first"],
        align_origin=o["align_origin"],
        delta=o["delta"],
        delta_unit=o["delta_unit"],
        all_pairs=o["all_pairs"],
        kitti=kitti,
        max_diff=o["max_diff"],
        offset=o["offset"],
    )
    result = evaluate(est_traj, gt_traj, options)
    if result.association.note:
        warn(result.association.note + " (pass --est-times/--gt-times to match by time)")
    # TartanAir files never carry time (frame / fps is their documented clock); a KITTI file may have a times file.
    untimed = [t.path for t in (est_traj, gt_traj) if not t.timed and t.format != "tartanair" and not t.frames_from]
    if len(untimed) == 1 and result.association.by == "time":
        warn(
            f"{untimed[0]} has no timestamps: its frame index / {o['fps']:g} Hz stands in for time "
            "(pass --fps, or --est-times/--gt-times)"
        )

    if o["save_aligned"]:
        write_trajectory(o["save_aligned"], result.est_aligned, o["aligned_format"])
    if o["plot"]:
        from nfvo.io.files import atomic_path
        from nfvo.metrics.plots import plot_eval

        with atomic_path(o["plot"]) as tmp:
            plot_eval(result, tmp, title=f"{Path(est).name}  vs  {Path(gt).name}")

    if o["as_json"]:
        print_json(result.to_dict())
    else:
        _print_table(result, est, gt)

    failures = _gate_failures(result, o)
    if failures:
        click.echo(f"nfvo: gate failed: {'; '.join(failures)}", err=True)
        ctx.exit(1)


def _warn_other_ground_truth(est: str, gt: str) -> None:
    """Say so when EST's frame record names another ground-truth file than GT (another sequence, perhaps)."""
    from nfvo.io.sidecar import read_record

    record = read_record(est)
    had = record.get("ground_truth") if record else None
    if had and Path(had).name != Path(gt).name:
        warn(f"{est} was tracked on {record.get('sequence')} with the ground truth {had}; scoring it against {gt} "
             "(a file of another name: check it is the same sequence)")


def _guard(est: str, gt: str, o: dict) -> None:
    """Refuse, before reading anything, outputs that would replace an input file or cannot be written."""
    from nfvo.cli._outputs import guard_outputs
    from nfvo.io.safety import Inputs

    inputs = Inputs()
    from nfvo.io.sidecar import sidecar_path

    for path, what in ((est, "EST"), (gt, "GT"), (sidecar_path(est), "EST's frame record"),
                       (o["est_times"], "EST's times file"), (o["gt_times"], "GT's times file"),
                       (o["gt_sensor"], "the --gt-sensor file")):
        inputs.add_file(path, what)
    guard_outputs({"save_aligned": o["save_aligned"]}, inputs, o["force"], plot=o["plot"])


_NON_NEGATIVE = ("max_ate", "max_rpe_trans", "max_rpe_rot", "max_t_rel", "max_diff")


def _check_numbers(o: dict) -> None:
    """Refuse gates, windows and rates that cannot mean anything (a negative --max-ate would always fail)."""
    for name in _NON_NEGATIVE:
        if o[name] is not None and not o[name] >= 0:
            raise InputError(f"--{name.replace('_', '-')} must be >= 0, got {o[name]:g}")
    if not o["fps"] > 0:
        raise InputError(f"--fps must be positive, got {o['fps']:g}")
    if o["align_first"] is not None and o["align_first"] < 1:
        raise InputError(f"--align-first must be at least 1, got {o['align_first']}")


def _gate_failures(result, o) -> list[str]:
    checks = [
        ("ATE RMSE", result.ate.rmse, o["max_ate"], "m"),
        ("RPE translation RMSE", result.rpe.trans.rmse, o["max_rpe_trans"], "m"),
        ("RPE rotation RMSE", result.rpe.rot.rmse, o["max_rpe_rot"], "deg"),
    ]
    failures = [
        f"{name} {value:.6g} {unit} > {limit:g} {unit}"
        for name, value, limit, unit in checks
        if limit is not None and value > limit
    ]
    if o["max_t_rel"] is not None:
        if result.kitti is None:
            failures.append(f"KITTI t_rel not computed: {result.kitti_absent}")
        elif result.kitti.t_rel > o["max_t_rel"]:
            failures.append(f"KITTI t_rel {result.kitti.t_rel:.6g} % > {o['max_t_rel']:g} %")
    return failures


def _print_table(result, est: str, gt: str) -> None:
    from rich.table import Table

    a = result.alignment
    o = result.options
    unit = "frame" if o.delta_unit == "frames" else "m"
    delta = f"{o.delta:g} {unit}{'s' if o.delta != 1 else ''}" + (", all pairs" if o.all_pairs else "")
    title = (
        f"{est} vs {gt}: {result.matched} matched of {result.est_poses_total} / {result.gt_poses_total} "
        f"(by {result.association.by}); align {a.mode}"
        + (f" on first {a.n_aligned}" if o.align_first else "")
        + (" + origin" if a.origin else "")
        + (f", scale {a.scale:.6g}" if a.mode in ("sim3", "scale") else "")
    )
    table = Table(title=title, title_justify="left")
    table.add_column("metric")
    for col in ("rmse", "mean", "median", "std", "min", "max"):
        table.add_column(col, justify="right")
    title += f"; RPE Δ {delta}"
    table.title = title
    rows = [("ATE (m)", result.ate), ("RPE trans (m)", result.rpe.trans), ("RPE rot (deg)", result.rpe.rot)]
    for name, s in rows:
        d = s.as_dict()
        table.add_row(name, *(f"{d[k]:.6f}" for k in ("rmse", "mean", "median", "std", "min", "max")))
    console().print(table)
    if result.kitti_absent:
        console().print(f"KITTI: no figure, {result.kitti_absent}")
    if result.kitti is not None:
        k = result.kitti
        per = "  ".join(f"{L} m: {t:.2f}%" for L, (t, _) in k.per_length.items())
        console().print(
            f"KITTI ({k.n_segments} segments, align {k.align}): t_rel {k.t_rel:.4f} %   r_rel {k.r_rel:.4f} deg/100 m"
        )
        console().print(f"  t_rel by length: {per}", style="dim")


COMMANDS = [eval_cmd]
