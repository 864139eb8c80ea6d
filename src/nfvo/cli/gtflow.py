"""``nfvo gt-flow SEQ --out DIR``: ground-truth normal flow of a TartanAir-layout sequence from depth + poses."""

from __future__ import annotations

import json

import click

from nfvo.cli._common import _clean, console, print_json, progress
from nfvo.errors import InputError


@click.command("gt-flow")
@click.argument("seq", type=click.Path())
@click.option("--out", "out_dir", type=click.Path(), required=True, help="Folder to write (must not exist or be empty).")
@click.option("--start", type=click.IntRange(min=0), default=0, show_default=True, help="First pair (i, i+1).")
@click.option("--stop", type=click.IntRange(min=1), default=None, help="Stop before this pair [all pairs].")
@click.option("--optical", is_flag=True, help="Also write the optical flow DIR/NNNNNN_flow.npy.")
@click.option("--png", is_flag=True, help="Also write a colour preview DIR/NNNNNN_preview.png.")
@click.option("--force", is_flag=True, help="Replace DIR if it exists and is not empty.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary instead of a table.")
def gt_flow(seq: str, out_dir: str, start: int, stop: int | None, optical: bool, png: bool, force: bool,
            as_json: bool) -> None:
    """Ground-truth normal flow of the TartanAir-layout sequence SEQ (depth_left + pose_left.txt).

    For each pair (i, i+1) writes DIR/NNNNNN.npy (H x W x 2 float32 normal flow in pixels, zero where invalid)
    and DIR/NNNNNN_valid.png (255 where the flow is valid: depth, in view, not occluded), plus summary.json
    with the photometric check (frame i+1 warped by the flow onto frame i, mean |error| before and after).
    Static scenes only: moving objects get the camera's flow.
    """
    from nfvo.flow.groundtruth import TartanAirSequence, export_pairs, export_summary
    from nfvo.io.files import atomic_folder, refuse_non_empty

    refuse_non_empty(out_dir, force)
    sequence = TartanAirSequence(seq)
    n_pairs = len(sequence) - 1
    stop = n_pairs if stop is None else min(stop, n_pairs)
    if start >= stop:
        raise InputError(f"--start {start} --stop {stop} selects no pairs of {n_pairs}")
    with atomic_folder(out_dir, force) as tmp:
        with progress("ground truth", stop - start, enabled=not as_json, unit="pairs") as bar:
            rows = export_pairs(sequence, tmp, range(start, stop), optical, png, on_pair=bar.update)
        summary = export_summary(sequence, out_dir, rows)
        (tmp / "summary.json").write_text(json.dumps(_clean(summary), indent=1) + "\n")
    if as_json:
        print_json({k: v for k, v in summary.items() if k != "per_pair"})
        return
    from rich.table import Table

    table = Table(title=f"ground-truth normal flow: {sequence.root} -> {out_dir}", title_justify="left")
    for col in ("pairs", "valid", "mean flow (px)", "photometric |err| before", "after (grey levels, mean/median)"):
        table.add_column(col, justify="right")
    table.add_row(str(len(rows)), f"{summary['valid_fraction']:.1%}", f"{summary['mean_flow_px']:.2f}",
                  f"{summary['photometric_mean_before']:.2f} / {summary['photometric_median_before']:.2f}",
                  f"{summary['photometric_mean_after']:.2f} / {summary['photometric_median_after']:.2f}")
    console().print(table)


COMMANDS = [gt_flow]
