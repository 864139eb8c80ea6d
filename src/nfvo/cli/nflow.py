"""``nfvo nflow SEQ --out DIR``: dense normal flow of every consecutive pair of a sequence, as .npy (+ png)."""

from __future__ import annotations

import click

from nfvo.choices import FLOW_METHODS
from nfvo.cli._common import err_console, print_json, progress, warn
from nfvo.cli._sequence_options import sequence_kwargs, sequence_options


@click.command()
@click.argument("path", type=click.Path())
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Output folder (must not exist or be empty; missing parent folders are created; never a folder "
                   "holding the sequence): DIR/%06d.npy per pair (float32 H x W x 2, "
                   "pixels, zeros where undefined).")
@click.option("--method", type=click.Choice(FLOW_METHODS), default="nflownet", show_default=True,
              help="nflownet (shipped network), classical (coarse-to-fine derivative normal flow), derivative "
                   "(one-step -I_t grad I/|grad I|^2), or an OpenCV optical flow projected on the gradient.")
@click.option("--weights", type=click.Path(dir_okay=False), default=None,
              help="NFlowNet checkpoint to use instead of the shipped one.")
@click.option("--png", is_flag=True, help="Also write DIR/%06d.png: direction as hue, magnitude as brightness.")
@click.option("--confidence", is_flag=True,
              help="Also write DIR/%06d_conf.npy (float32 H x W in (0, 1], higher = more reliable; "
                   "1/(1 + predicted |error| in px)); shown as saturation in the png. NFlowNet's own error head, "
                   "the learned scorer (weights/confidence.pt) for the other methods.")
@click.option("--min-gradient", type=click.FloatRange(min=0.0), default=4.0, show_default=True,
              help="|grad I| (grey levels/px) below which normal flow is undefined (written as 0).")
@click.option("--max-flow", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Magnitude (px) shown at full brightness in the png (default: 99th percentile of each pair).")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="torch/OpenCV threads (default: all).")
@click.option("--force", is_flag=True,
              help="Replace DIR if it exists and is not empty (every file in it goes, stale pairs included).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary instead of a progress bar.")
@sequence_options
def nflow(path, out_dir, method, weights, png, confidence, min_gradient, max_flow, threads, force, as_json,
          **options):
    """Write the normal flow of each consecutive pair (i, i+1) of the sequence at PATH into DIR.

    Files are named by i, the position of the pair's first frame in the selection (zero-based), at the
    sequence's input resolution (after --resize/--max-width). DIR must not exist or be empty (--force
    replaces it); it appears only when complete.
    """
    from nfvo.cli._outputs import guard_sequence_outputs
    from nfvo.errors import NfvoError
    from nfvo.flow.infer import NormalFlowEstimator
    from nfvo.io.files import atomic_folder, refuse_non_empty

    seq = _open(path, sequence_kwargs(options))
    guard_sequence_outputs(seq, {"out": out_dir}, force, folders=("out",))
    refuse_non_empty(out_dir, force)
    if threads is not None:
        import cv2
        import torch

        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)
    if len(seq) < 2:
        raise NfvoError(f"{path}: need at least 2 frames for a pair, the selection has {len(seq)}")
    estimator = NormalFlowEstimator(method, weights, min_gradient)
    scorer = None
    from nfvo.flow.registry import flow_method

    if confidence and not flow_method(method).error_model:
        from nfvo.flow.confidence import load_confidence

        scorer = load_confidence()
    with atomic_folder(out_dir, force) as tmp:
        with progress(f"normal flow ({method})", len(seq) - 1, enabled=not as_json, unit="pairs") as bar:
            written = _write_pairs(seq, estimator, scorer, tmp, confidence, png, max_flow, bar.update)
    summary = {"out": str(out_dir), "pairs": written, "method": method, "width": seq.camera.width,
               "height": seq.camera.height, "png": png, "confidence": confidence}
    if method == "nflownet":
        summary["weights"] = str(weights) if weights else "shipped"
    if as_json:
        print_json(summary)
    else:
        err_console().print(f"wrote {written} normal-flow fields ({method}) to {out_dir}")


def _open(path: str, seq_kwargs: dict):
    from nfvo.errors import CalibrationError
    from nfvo.io.sequences import open_sequence

    try:
        return open_sequence(path, **seq_kwargs, warn=warn)
    except CalibrationError:
        # normal flow in pixels needs no intrinsics: a plain folder or video without them is fine here
        if any(seq_kwargs.get(k) is not None for k in ("fx", "fy", "cx", "cy", "fov")):
            raise
        return open_sequence(path, **{**seq_kwargs, "fov": 60.0}, warn=warn)


def _write_pairs(seq, estimator, scorer, folder, confidence: bool, png: bool, max_flow, report) -> int:
    """Normal flow (H, W, 2 float32 pixels) of each consecutive pair into ``folder``; returns how many.
    ``report(done)`` after each pair."""
    import numpy as np

    if scorer is not None:
        from nfvo.flow.confidence import with_confidence

    written = 0
    prev = None
    for pos, frame in enumerate(seq):
        if prev is not None:
            nf = estimator(prev.gray, frame.gray)
            if scorer is not None:
                nf = with_confidence(nf, prev.gray, frame.gray, scorer)
            i = pos - 1
            np.save(folder / f"{i:06d}.npy", nf.n)
            if confidence:
                np.save(folder / f"{i:06d}_conf.npy", nf.confidence)
            if png:
                _write_png(folder / f"{i:06d}.png", nf, max_flow, confidence)
            written += 1
            report(written)
        prev = frame
    return written


def _write_png(path, nf, max_flow, with_confidence: bool) -> None:
    """Picture of ``nf`` (normal flow n (H, W, 2) in pixels of the pair's first frame, its mask and confidence):
    direction as hue, sqrt(magnitude / ``max_flow`` px) as brightness, saturation = confidence when asked;
    black = undefined."""
    import cv2
    import numpy as np

    from nfvo.errors import InputError

    mag = np.linalg.norm(nf.n, axis=-1)
    scale = max_flow or (float(np.percentile(mag[nf.mask], 99)) if nf.mask.any() else 1.0) or 1.0
    hue = (np.degrees(np.arctan2(nf.n[..., 1], nf.n[..., 0])) % 360.0) / 2.0  # OpenCV hue 0-180
    sat = nf.confidence if with_confidence and nf.confidence is not None else np.ones_like(mag)
    val = np.sqrt(np.clip(mag / scale, 0.0, 1.0))  # square root: small motions stay visible
    hsv = np.stack([hue, sat * 255.0, val * 255.0], axis=-1)
    hsv = np.where(nf.mask[..., None], hsv, 0.0).astype(np.uint8)
    if not cv2.imwrite(str(path), cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)):
        raise InputError(f"{path}: cannot write the picture; check the disk and the folder's permissions")


COMMANDS = [nflow]
