"""Click options that select and calibrate an image sequence, shared by every command that reads one.

Usage::

    @click.command()
    @click.argument("path")
    @sequence_options
    def track(path, **options):
        seq = open_sequence(path, **sequence_kwargs(options), warn=warn)

``sequence_kwargs`` pops the sequence options out of the dict, leaving the command's own.
"""

from __future__ import annotations

import click

from nfvo.choices import LAYOUTS


def _intrinsics(ctx, param, value):
    """``"FX[,FY,CX,CY]"`` -> (fx, fy, cx, cy) with None for what is not given; None when the option is not."""
    if value is None:
        return None
    try:
        numbers = [float(v) for v in value.replace(" ", ",").split(",") if v]
    except ValueError:
        numbers = []
    if len(numbers) not in (1, 2, 4):
        raise click.BadParameter(f"{value!r}: expected FX, FX,FY or FX,FY,CX,CY in pixels, e.g. 320,320,320,240")
    return tuple(numbers + [None] * (4 - len(numbers)))


_OPTIONS = [
    click.option("--layout", type=click.Choice(LAYOUTS), default=None,
                 help="Dataset layout (detected from the folder when omitted)."),
    click.option("--camera", type=click.IntRange(0, 9), default=None,
                 help="Camera number: KITTI image_N / PN: row (default 0), EuRoC camN (default 0)."),
    click.option("--fps", type=float, default=None,
                 help="Frame rate for layouts without timestamps (KITTI without times.txt, TartanAir, folder; "
                      "default 10) or to override a video's."),
    click.option("--intrinsics", metavar="FX[,FY,CX,CY]", callback=_intrinsics, default=None,
                 help="Pinhole intrinsics in pixels of the full-size image: focal lengths and principal point "
                      "(FY defaults to FX, the principal point to the image centre)."),
    click.option("--fov", type=float, default=None, help="Horizontal field of view in degrees, instead of --intrinsics."),
    click.option("--gt", "gt", type=click.Path(dir_okay=False), default=None,
                 help="Ground-truth trajectory file (TUM, KITTI, TartanAir or EuRoC csv) replacing the layout's. "
                      "Scored in the camera frame: for EuRoC it is read as body (IMU) poses and moved into the "
                      "camera with sensor.yaml's T_BS (nfvo eval --gt-sensor SENSOR.yaml does the same)."),
    click.option("--start", type=click.IntRange(min=0), default=0, show_default=True, help="First frame."),
    click.option("--stop", type=click.IntRange(min=0), default=None, help="Stop before this frame."),
    click.option("--stride", type=click.IntRange(min=1), default=1, show_default=True, help="Use every Nth frame."),
    click.option("--skip-bad", is_flag=True, default=False,
                 help="Skip unreadable or wrongly sized frames with a warning instead of stopping."),
]

# the tracking commands shrink frames to their working size (the ``work_width`` / ``work_height`` settings) instead
_RESAMPLING = [
    click.option("--resize", type=click.IntRange(min=1), default=None,
                 help="Resample frames to this width in pixels (aspect kept; intrinsics scaled)."),
    click.option("--max-width", type=click.IntRange(min=1), default=None,
                 help="Shrink frames wider than this many pixels (intrinsics scaled)."),
]

_NAMES = ("layout", "camera", "fps", "fov", "gt", "resize", "max_width", "start", "stop", "stride", "skip_bad")


def sequence_options(func):
    """Decorator adding the sequence options (``--layout``, ``--camera``, ``--fps``, ``--intrinsics`` ...
    ``--skip-bad``)."""
    for option in reversed(_OPTIONS + _RESAMPLING):
        func = option(func)
    return func


def tracking_sequence_options(func):
    """:func:`sequence_options` without ``--resize`` / ``--max-width``: ``track`` and ``pose`` shrink every frame
    to their working size."""
    for option in reversed(_OPTIONS):
        func = option(func)
    return func


def sequence_kwargs(options: dict) -> dict:
    """Pop the sequence options out of a command's keyword arguments: the keyword arguments of open_sequence."""
    kwargs = {name: options.pop(name) for name in _NAMES if name in options}
    kwargs.update(dict(zip(("fx", "fy", "cx", "cy"), options.pop("intrinsics", None) or (), strict=False)))
    return kwargs
