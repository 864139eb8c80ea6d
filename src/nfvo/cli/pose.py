"""``nfvo pose SEQ --out rel.csv``: the relative motion of every consecutive pair with the layer's diagnostics."""

from __future__ import annotations

import click

from nfvo.cli._common import console, print_json
from nfvo.cli._sequence_options import sequence_kwargs, sequence_options
from nfvo.cli.track import config_from, open_checked, pipeline_options, run_with_progress

_COLUMNS_HELP = """Columns: index0 index1 t0 t1 (frames, seconds); vx vy vz (unit translation direction, camera frame of
the first frame: x right, y down, z forward); scale (metres/frame applied to V); wx wy wz (rotation, rad/frame);
loss violation_rate iterations converged reliable flags (the cheirality layer's); init (which start won);
policy (solved | static | pure-rotation | repeat-previous); valid_pixels."""


@click.command("pose", help=f"""Relative pose of every consecutive frame pair of SEQ, as CSV.

\b
{_COLUMNS_HELP}""")
@click.argument("seq", metavar="SEQ")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="CSV file (with a header row).")
@pipeline_options
@sequence_options
@click.option("--json", "as_json", is_flag=True, help="Also print one JSON object: summary and every pair.")
def pose_cmd(seq: str, out: str, as_json: bool, **options) -> None:
    import csv
    import tempfile
    from pathlib import Path

    from nfvo.io.files import atomic_write
    from nfvo.track import CSV_COLUMNS

    seq_kwargs = sequence_kwargs(options)
    config = config_from(options)
    sequence = open_checked(seq, seq_kwargs, config)
    rows = []
    with atomic_write(out) as fh, tempfile.TemporaryDirectory(prefix="nfvo-pose-") as tmp:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        writer.writeheader()

        def on_pair(pair):
            row = pair.row()
            writer.writerow(row)
            if as_json:
                rows.append(row)

        summary = run_with_progress(sequence, Path(tmp) / "traj.txt", config, resume=False, quiet=as_json,
                                    label="pose", pairs_out=on_pair)
    d = summary.to_dict()
    d["out"] = out
    if as_json:
        print_json({**d, "pairs": rows})
    else:
        console().print(f"{summary.pairs} pairs -> {out}: {summary.fps:.1f} pairs/s, flow {summary.flow}, "
                        f"init {config.init}; policies {summary.policies}")


COMMANDS = [pose_cmd]
