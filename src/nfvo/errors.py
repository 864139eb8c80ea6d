"""User-facing errors: one line that says what is wrong, where, and what to do. The CLI maps them to exit 2.

A message names the setting that fixes it as the library parameter in backticks, e.g. ``pass `skip_bad` to skip
bad frames``; the command line shows the same text with its flag (``--skip-bad``), see :func:`as_flags`. So
the library never speaks of command-line flags, and the two never drift apart.
"""

import re

_PARAMETER = re.compile(r"`([a-z][a-z0-9_]*)`")


def as_flags(message: str) -> str:
    """``message`` with each backticked parameter written as its command-line flag: `max_width` -> --max-width."""
    return _PARAMETER.sub(lambda m: "--" + m.group(1).replace("_", "-"), message)


class NfvoError(Exception):
    """Base class of every error a user can cause (bad file, bad option). Its message is one line."""


class InputError(NfvoError):
    """A file or folder given by the user cannot be read or makes no sense."""


class TrajectoryError(InputError):
    """A trajectory file is malformed or unusable (bad line, bad quaternion, timestamps, too few poses)."""


class SequenceError(InputError):
    """An image sequence (folder, video, dataset layout) is missing, corrupt or inconsistent."""


class CalibrationError(SequenceError):
    """Camera intrinsics are missing or invalid."""


class ModelError(NfvoError):
    """A weights file is missing, corrupt or of the wrong kind."""


class FrameError(SequenceError):
    """One frame of a sequence cannot be delivered (unreadable, corrupt, wrongly sized).

    ``what`` says which frame and why; the message adds what to do (``hint``).
    """

    def __init__(self, what: str, hint: str = ""):
        super().__init__(f"{what}; {hint}" if hint else what)
        self.what = what

