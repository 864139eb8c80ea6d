"""``nfvo gt-flow SEQ --out DIR``: ground-truth normal flow of a TartanAir-layout sequence from depth + poses."""

from __future__ import annotations

import json

import click

from nfvo.cli._common import _clean, console, print_json, progress
from nfvo.errors import InputError


def _preview(normal_flow, valid, gray0, max_flow: float):
    """BGR uint8 picture: frame i in grey, valid normal flow ((H, W, 2) pixels of frame i) coloured by direction
    (hue) and length (value, full at ``max_flow`` px)."""
    import cv2
    import numpy as np

    mag, ang = cv2.cartToPolar(np.ascontiguousarray(normal_flow[..., 0]), np.ascontiguousarray(normal_flow[..., 1]))
    hsv = np.zeros(normal_flow.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = (ang * 90 / np.pi).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / max(max_flow, 1e-6) * 255, 0, 255).astype(np.uint8)
    colour = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    grey = cv2.cvtColor(np.clip(gray0, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR) // 2
    shown = valid & (mag > 0.05)
    return np.where(shown[..., None], colour, grey)


def _write_pairs(sequence, folder, pairs, optical: bool, png: bool, shown: bool) -> list[dict]:
    """Write each pair's files into ``folder``; one row of figures per pair (flows in pixels, grey levels)."""
    import cv2
    import numpy as np

    from nfvo.flow.groundtruth import photometric_check

    rows = []
    with progress("ground truth", len(pairs), enabled=shown, unit="pairs") as bar:
        for i in pairs:
            gt = sequence.pair(i)
            g0, g1 = sequence.gray(i), sequence.gray(i + 1)
            check = photometric_check(g0, g1, gt.flow, gt.valid)
            np.save(folder / f"{i:06d}.npy", gt.normal_flow)
            cv2.imwrite(str(folder / f"{i:06d}_valid.png"), gt.valid.astype(np.uint8) * 255)
            if optical:
                np.save(folder / f"{i:06d}_flow.npy", gt.flow)
            mag = np.linalg.norm(gt.flow, axis=-1)[gt.valid]
            if png:
                top = float(np.percentile(mag, 95)) if mag.size else 1
                cv2.imwrite(str(folder / f"{i:06d}_preview.png"), _preview(gt.normal_flow, gt.grad_mask, g0, top))
            rows.append({"pair": i, "valid_fraction": float(gt.valid.mean()),
                         "mean_flow_px": float(mag.mean()) if mag.size else float("nan"),
                         "photometric_mean_before": check.mean_before, "photometric_mean_after": check.mean_after,
                         "photometric_median_before": check.median_before,
                         "photometric_median_after": check.median_after})
            bar.update(len(rows))
    return rows


def _summary(sequence, out, rows: list[dict]) -> dict:
    import numpy as np

    cam = sequence.camera
    return {
        "sequence": str(sequence.root), "out": str(out), "pairs": len(rows), "camera": cam.to_dict(),
        "mean_flow_px": float(np.nanmean([r["mean_flow_px"] for r in rows])),
        "valid_fraction": float(np.mean([r["valid_fraction"] for r in rows])),
        "photometric_mean_before": float(np.nanmean([r["photometric_mean_before"] for r in rows])),
        "photometric_mean_after": float(np.nanmean([r["photometric_mean_after"] for r in rows])),
        "photometric_median_before": float(np.nanmedian([r["photometric_median_before"] for r in rows])),
        "photometric_median_after": float(np.nanmedian([r["photometric_median_after"] for r in rows])),
        "per_pair": rows,
    }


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
    from nfvo.flow.groundtruth import TartanAirSequence
    from nfvo.io.files import atomic_folder, refuse_non_empty

    refuse_non_empty(out_dir, force)
    sequence = TartanAirSequence(seq)
    n_pairs = len(sequence) - 1
    stop = n_pairs if stop is None else min(stop, n_pairs)
    if start >= stop:
        raise InputError(f"--start {start} --stop {stop} selects no pairs of {n_pairs}")
    with atomic_folder(out_dir, force) as tmp:
        rows = _write_pairs(sequence, tmp, range(start, stop), optical, png, shown=not as_json)
        summary = _summary(sequence, out_dir, rows)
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
