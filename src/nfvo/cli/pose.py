"""``nfvo pose SEQ --out rel.csv``: the relative motion of every consecutive pair with the layer's diagnostics."""

from __future__ import annotations

from collections import Counter

import click

from nfvo.cli._common import console, print_json, progress
from nfvo.cli._sequence_options import sequence_kwargs, tracking_sequence_options
from nfvo.cli.track import config_from, open_checked, pipeline_options, require

_COLUMNS_HELP = """Columns: index0 index1 t0 t1 (frames, seconds); vx vy vz (unit translation direction, camera frame of
the first frame: x right, y down, z forward); scale (metres/frame applied to V); wx wy wz (rotation, rad/frame);
loss violation_rate iterations converged reliable flags (the cheirality layer's); init (which start won;
`<start>-kept`: the start itself, not the layer's solution from it); policy (solved | static | pure-rotation
| prior | repeat-previous); valid_pixels; refined (the patch-depth refinement was taken); window_solved
window_cost scale_reset (with --scale window: the window's solve converged, its mean robust cost, the step
was re-anchored)."""


@click.command("pose", help=f"""Relative pose of every consecutive frame pair of SEQ, as CSV.

\b
{_COLUMNS_HELP}""")
@click.argument("seq", metavar="SEQ", required=False)
@click.option("--out", type=click.Path(dir_okay=False),
              help="CSV file (with a header row); missing folders are created.")
@click.option("--force", is_flag=True, help="Write OUT even where it is one of the sequence's files.")
@pipeline_options
@tracking_sequence_options
@click.option("--json", "as_json", is_flag=True, help="Also print one JSON object: summary and every pair.")
def pose_cmd(seq: str, out: str, force: bool, as_json: bool, **options) -> None:
    import csv

    from nfvo.io.files import atomic_write
    from nfvo.pipeline.frontend import Frontend
    from nfvo.pipeline.track import POSE_COLUMNS, pair_rows

    seq_kwargs = sequence_kwargs(options)
    config = config_from(options)
    if config is None:
        return
    require(seq=seq, out=out)
    sequence = open_checked(seq, seq_kwargs, config, {"out": out}, force)
    frontend = Frontend(sequence.camera, config)  # a bad weights file fails before any output
    rows, pairs, policies = [], 0, Counter()  # rows are kept only for --json
    with atomic_write(out) as fh, progress("pose", len(sequence), enabled=not as_json) as bar:
        writer = csv.DictWriter(fh, fieldnames=POSE_COLUMNS)
        writer.writeheader()
        for row in pair_rows(sequence, config, frontend=frontend):
            writer.writerow(row)
            pairs += 1
            if as_json:
                rows.append(row)
            policies.update([row["policy"]])
            bar.update(pairs + 1, "" if row["policy"] == "solved" else row["policy"])
    if as_json:
        print_json({"out": out, "frames": len(sequence), "pairs": rows, "policies": dict(policies)})
    else:
        counts = ", ".join(f"{k} {v}" for k, v in sorted(policies.items()))
        console().print(f"{pairs} pairs -> {out}: flow {frontend.flow_method}, init {config.init}; {counts}")


COMMANDS = [pose_cmd]
