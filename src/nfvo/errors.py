"""User-facing errors: one line that says what is wrong, where, and what to do. The CLI maps them to exit 2."""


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
