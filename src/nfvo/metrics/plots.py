"""The evaluation picture: top view of ground truth and aligned estimate, and the error over time.

matplotlib is imported here, lazily, with the non-interactive Agg backend (works without a display).
:func:`plot_eval` renders into a path the caller gives (the CLI passes a temporary path from
``nfvo.io.files.atomic_path`` and renames it on success); nothing else here touches the file system.
"""

from __future__ import annotations

import os

import numpy as np

CAMERA_AXES_FORMATS = ("kitti", "tartanair")  # their world axes are the first camera's: x right, y down, z forward


def _plane(points: np.ndarray) -> tuple[int, int]:
    """The two axes of largest spread of ``points`` ((N, 3) world positions, metres): the top view whatever
    the world's up axis (z for TUM, -y for KITTI)."""
    spread = points.max(axis=0) - points.min(axis=0)
    a, b = sorted(np.argsort(spread)[1:])
    return int(a), int(b)


def top_view_axes(gt) -> tuple[int, int]:
    """The axes of the top view of the trajectory ``gt``: x and z (the ground plane; y points down) for
    formats in camera axes (KITTI, TartanAir after conversion), else the two of largest spread."""
    if gt.format in CAMERA_AXES_FORMATS:
        return 0, 2
    return _plane(gt.positions)


def time_axis(result) -> tuple[np.ndarray, str]:
    """(N,) seconds since the first matched pose, from the side with real timestamps (a times file, TUM, EuRoC),
    and the axis label: it says "frame index / fps" only when neither side has real time."""
    gt, est = result.gt_matched, result.est_aligned
    side = gt if gt.timed or not est.timed else est
    label = "time since first matched pose (s)" if side.timed else "time since first matched pose (s, frame index / fps)"
    return side.timestamps - side.timestamps[0], label


def plot_eval(result, path: str | os.PathLike, title: str | None = None) -> None:
    """Render an :class:`~nfvo.metrics.evaluate.EvalResult` as a PNG (or any format matplotlib knows).

    Args:
        result: the evaluation (matched ground truth, aligned estimate, per-pose ATE in metres).
        path: where matplotlib writes the figure; its suffix picks the format.
        title: optional figure title.
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    gt = result.gt_matched.positions
    est = result.est_aligned.positions
    err = result.ate_errors
    t, label = time_axis(result)
    a, b = top_view_axes(result.gt_matched)
    names = "xyz"

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.1, 1]})
    sc = ax0.scatter(est[:, a], est[:, b], c=err, s=5, cmap="viridis", label="estimate (aligned, ATE colour)")
    ax0.plot(gt[:, a], gt[:, b], color="black", lw=0.8, ls="--", label="ground truth", zorder=3)
    ax0.plot(gt[0, a], gt[0, b], "o", color="tab:green", ms=7, label="start")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.set_xlabel(f"{names[a]} (m)")
    ax0.set_ylabel(f"{names[b]} (m)")
    ax0.set_title(f"top view, {result.alignment.mode} alignment (scale {result.alignment.scale:.4g})")
    ax0.legend(loc="best", fontsize=8)
    fig.colorbar(sc, ax=ax0, label="ATE (m)", shrink=0.85)

    ax1.plot(t, err, color="tab:blue", lw=1, label="ATE per pose")
    ax1.axhline(result.ate.rmse, color="tab:red", lw=1, ls="--", label=f"RMSE {result.ate.rmse:.4g} m")
    ax1.axhline(
        result.ate.median, color="tab:orange", lw=1, ls=":", label=f"median {result.ate.median:.4g} m"
    )
    ax1.set_xlabel(label)
    ax1.set_ylabel("translation error (m)")
    ax1.set_title(f"ATE over time ({result.matched} matched poses)")
    ax1.grid(alpha=0.3)
    ax1.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=110)
    plt.close(fig)


def check_plot_path(path: str | os.PathLike) -> None:
    """Refuse, before any work, a plot path matplotlib cannot write: matplotlib missing or an unknown suffix.

    Raises:
        NfvoError: one line with the install command or the formats there are.
    """
    from pathlib import Path

    from nfvo.errors import NfvoError

    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
    except ImportError:
        raise NfvoError(f"{path}: plots need matplotlib, which is not installed; pip install matplotlib") from None
    formats = FigureCanvasAgg.get_supported_filetypes()
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in formats:
        raise NfvoError(f"{path}: cannot tell the picture format from the suffix {suffix or '(none)'!r}; "
                        f"end the name with one of {', '.join('.' + f for f in sorted(formats))}")
