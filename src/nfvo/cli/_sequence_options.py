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

_OPTIONS = [
    click.option("--layout", type=click.Choice(LAYOUTS), default=None,
                 help="Dataset layout (detected from the folder when omitted)."),
    click.option("--camera", type=click.IntRange(0, 9), default=None,
                 help="Camera number: KITTI image_N / PN: row (default 0), EuRoC camN (default 0)."),
    click.option("--fps", type=float, default=None,
                 help="Frame rate for layouts without timestamps (KITTI without times.txt, TartanAir, folder; "
                      "default 10) or to override a video's."),
    click.option("--fx", type=float, default=None, help="Focal length x in pixels (of the full-size image)."),
    click.option("--fy", type=float, default=None, help="Focal length y in pixels (default: --fx)."),
    click.option("--cx", type=float, default=None, help="Principal point x in pixels (default: image centre)."),
    click.option("--cy", type=float, default=None, help="Principal point y in pixels (default: image centre)."),
    click.option("--fov", type=float, default=None, help="Horizontal field of view in degrees, instead of --fx."),
    click.option("--gt", "gt", type=click.Path(dir_okay=False), default=None,
                 help="Ground-truth trajectory file (TUM, KITTI, TartanAir or EuRoC csv) replacing the layout's. "
                      "Scored in the camera frame: for EuRoC it is read as body (IMU) poses and moved into the "
                      "camera with sensor.yaml's T_BS (nfvo eval --gt-sensor SENSOR.yaml does the same)."),
    click.option("--resize", type=click.IntRange(min=1), default=None,
                 help="Resample frames to this width in pixels (aspect kept; intrinsics scaled)."),
    click.option("--max-width", type=click.IntRange(min=1), default=None,
                 help="Shrink frames wider than this many pixels (intrinsics scaled)."),
    click.option("--start", type=click.IntRange(min=0), default=0, show_default=True, help="First frame."),
    click.option("--stop", type=click.IntRange(min=0), default=None, help="Stop before this frame."),
    click.option("--stride", type=click.IntRange(min=1), default=1, show_default=True, help="Use every Nth frame."),
    click.option("--skip-bad", is_flag=True, default=False,
                 help="Skip unreadable or wrongly sized frames with a warning instead of stopping."),
]

_NAMES = ("layout", "camera", "fps", "fx", "fy", "cx", "cy", "fov", "gt", "resize", "max_width", "start",
          "stop", "stride", "skip_bad")


def sequence_options(func):
    """Decorator adding the sequence options (``--layout``, ``--camera``, ``--fps``, ``--fx`` ... ``--skip-bad``)."""
    for option in reversed(_OPTIONS):
        func = option(func)
    return func


def sequence_kwargs(options: dict) -> dict:
    """Pop the sequence options out of a command's keyword arguments: the keyword arguments of open_sequence."""
    return {name: options.pop(name) for name in _NAMES if name in options}
