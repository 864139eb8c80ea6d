"""``nfvo info PATH``: what a sequence holds (layout, frames, resolution, intrinsics, rate, ground truth)."""

from __future__ import annotations

import click

from nfvo.cli._common import console, err_console, print_json, warn
from nfvo.cli._sequence_options import sequence_kwargs, sequence_options
from nfvo.errors import as_flags


@click.command()
@click.argument("path", type=click.Path())
@sequence_options
@click.option("--check", is_flag=True, help="Decode every selected frame (finds corrupt images; slower).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
def info(path: str, check: bool, as_json: bool, **options) -> None:
    """Describe the image sequence at PATH, so you can check it before a long run.

    PATH is a dataset folder (KITTI odometry, TUM RGB-D, TartanAir, EuRoC MAV), a folder of images or a video.
    Every image header is read to check sizes; --check also decodes every frame.
    """
    from nfvo.io.sequences import open_sequence

    seq = open_sequence(path, **sequence_kwargs(options), warn=warn)
    header_checked = seq.check_sizes()
    decoded = None
    if check:
        decoded = 0
        if as_json:
            for _ in seq:
                decoded += 1
        else:
            from rich.progress import Progress

            with Progress(console=err_console(), transient=True) as progress:
                task = progress.add_task("decoding", total=len(seq))
                for _ in seq:
                    decoded += 1
                    progress.advance(task)
    summary = seq.describe()
    summary["warnings"] = [as_flags(w) for w in summary["warnings"]]
    summary["headers_checked"] = header_checked
    summary["frames_decoded"] = decoded
    if as_json:
        print_json(summary)
        return
    _print_table(summary)


def _print_table(s: dict) -> None:
    from rich.table import Table

    table = Table(title=s["path"], show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    size = f"{s['width']} x {s['height']}"
    if (s["source_width"], s["source_height"]) != (s["width"], s["height"]):
        size += f" (resized from {s['source_width']} x {s['source_height']})"
    rows = [
        ("layout", s["layout"]),
        ("frames", str(s["frames"]) + (f" ({s['frames_decoded']} decoded)" if s["frames_decoded"] is not None
                                       else "")),
        ("resolution", size),
        ("intrinsics", f"fx {s['fx']:.3f}  fy {s['fy']:.3f}  cx {s['cx']:.3f}  cy {s['cy']:.3f}"
                       f"  ({s['intrinsics_from']})"),
        ("frame rate", f"{s['fps']:.3f} Hz ({s['timestamps_from']})" if s["fps"] == s["fps"] else "-"),
        ("duration", f"{s['duration_s']:.3f} s"),
        ("depth", "yes" if s["has_depth"] else "no"),
    ]
    if s["has_gt"]:
        rows.append(("ground truth", f"{s['gt_path']}: {s['gt_frames']} of {s['frames']} frames, "
                                     f"{s['gt_length_m']:.3f} m, {s['gt_frame']}"))
    else:
        rows.append(("ground truth", "no"))
    for key, value in rows:
        table.add_row(key, value)
    console().print(table)


COMMANDS = [info]
