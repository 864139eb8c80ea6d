"""The settings of the pipeline, validated once (:class:`TrackConfig`)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields, replace
from importlib import resources
from pathlib import Path

from nfvo.choices import DEVICES, INITS, PENALTIES, REFINES, SCALES, SCORES, TRACK_FLOWS, WEIGHTINGS
from nfvo.errors import NfvoError


@dataclass
class TrackConfig:
    """Settings of the pipeline (defaults are the benchmarked ones; every field with its unit and the figure that
    chose it: docs/CONFIG.md). Set from a file or ``KEY=VALUE`` strings with :func:`load_config`.

    Attributes:
        flow: normal-flow method (:data:`nfvo.choices.TRACK_FLOWS`); ``auto`` = NFlowNet when its checkpoint is
            shipped, else ``dis-medium``; ``groundtruth`` = from depth and ground-truth poses (an upper bound
            for evaluation only).
        flow_weights: NFlowNet checkpoint (None: shipped).
        init: start of the cheirality layer (:data:`nfvo.choices.INITS`, :mod:`nfvo.pose.starts`).
        scale: step lengths (:data:`nfvo.choices.SCALES`): ``window`` (measured against each other through
            patch depths shared over the last ``window`` frames, :mod:`nfvo.pipeline.backend`; the first step is
            PoseNet's where PoseNet is loaded, else 1), ``posenet`` (|V| of PoseNet, pair by pair), ``gt`` (from
            ground truth: evaluation protocol), ``none`` (unit steps).
        window: frames solved together for ``scale=window`` (2 = each new pair against the patches of the pairs
            before it only); poses are written once they leave the window.
        posenet: load PoseNet for ``init=auto`` (one more start) and ``scale=window`` (its first step sets the
            trajectory's unit, roughly metric where PoseNet is right); ``init=posenet`` and ``scale=posenet``
            load it anyway.
        posenet_weights: PoseNet checkpoint (None: shipped).
        work_width, work_height: flow and pose run on the frames shrunk (area, aspect kept, intrinsics scaled) to
            fit in this box, never enlarged: 640x480 -> 320x240, KITTI's 1241x376 -> 640x194. A height box keeps
            wide frames from being starved of rows (KITTI at 320x97 had 3x the direction error of 640x194).
        max_pixels, keep, score, weighting: pixel selection of the layer
            (:func:`nfvo.pose.sampling.sample_pixels`). With ``score`` or ``weighting`` ``confidence``,
            NFlowNet's own error head is used; an external flow (dis-*, classical) is scored by the learned
            scorer :mod:`nfvo.flow.confidence` (one backward flow and a 44k-parameter U-Net per pair).
        search_directions, search_best: the coarse search grid and how many of its starts the layer refines.
        max_iter: cheirality LM iteration limit. previous_start: the previous pair's solution is one more start
            of the layer. penalty: the layer's penalty (:data:`nfvo.choices.PENALTIES`).
        max_rotation_change: trust region (deg/frame) of the layer's Omega around the reference start's; None
            disables it (:func:`nfvo.pipeline.frontend.select_in_trust_region`).
        refine, refine_keep, refine_pixels: ``patch`` refines the layer's pose with :mod:`nfvo.pose.patchdepth`
            (one positive inverse depth per patch, residuals in expected errors) on its own sample: the best
            ``refine_keep`` of the pixels by ``score``, at most ``refine_pixels``; ``none`` skips it.
        threads: torch's and the BLAS library's threads while the pipeline runs (1 is fastest for the layer's
            small batches and the window's sparse solves).
        prefetch: the next pairs' normal flows (:data:`nfvo.pipeline.stream.PREFETCH_PAIRS`) are computed in
            threads of their own while this pair is solved (the output is the same bytes either way).
        device: ``cpu`` or ``cuda`` (networks only; the layer's small solves stay on the CPU).
    """

    flow: str = "auto"
    flow_weights: str | None = None
    init: str = "auto"
    scale: str = "window"
    window: int = 6
    posenet: bool = False
    posenet_weights: str | None = None
    work_width: int = 640
    work_height: int = 240
    max_pixels: int = 4000
    keep: float = 0.5
    score: str = "confidence"
    weighting: str = "uniform"
    search_directions: int = 48
    search_best: int = 2
    max_iter: int = 15
    previous_start: bool = True
    penalty: str = "hinge2"
    refine: str = "patch"
    refine_keep: float = 0.25
    refine_pixels: int = 8000
    max_rotation_change: float | None = 2.0
    threads: int = 1
    prefetch: bool = True
    device: str = "cpu"

    def validate(self) -> None:
        """Raise :class:`~nfvo.errors.NfvoError` for an unknown choice or an out-of-range number (the message
        names the setting as ``key=value``, as a config file or ``--set`` writes it)."""
        for name, allowed in (("flow", TRACK_FLOWS), ("init", INITS), ("scale", SCALES), ("refine", REFINES),
                              ("score", SCORES), ("weighting", WEIGHTINGS), ("penalty", PENALTIES),
                              ("device", DEVICES)):
            value = getattr(self, name)
            if value not in allowed:
                raise NfvoError(f"setting {name}={value}: choose one of {', '.join(allowed)}")
        for name in ("keep", "refine_keep"):
            if not 0 < getattr(self, name) <= 1:
                raise NfvoError(f"setting {name}={getattr(self, name)}: must be in (0, 1]")
        for name, low in (("max_pixels", 1), ("refine_pixels", 1), ("work_width", 32), ("work_height", 32),
                          ("threads", 1), ("window", 2), ("search_directions", 1), ("search_best", 1),
                          ("max_iter", 1)):
            if getattr(self, name) < low:
                raise NfvoError(f"setting {name}={getattr(self, name)}: must be at least {low}")
        if self.max_rotation_change is not None and not self.max_rotation_change > 0:
            raise NfvoError(f"setting max_rotation_change={self.max_rotation_change}: must be positive or none")

    def to_yaml(self) -> str:
        """The settings as a config file that :func:`load_config` reads back to the same settings."""
        import yaml

        head = "# nfvo track settings: every key, its unit and default are listed in docs/CONFIG.md\n"
        return head + yaml.safe_dump(asdict(self), sort_keys=False)

    def fingerprint(self) -> str:
        """Hash of the settings that change the output (a resumed run must use the same)."""
        d = asdict(self)
        for same_bytes in ("device", "prefetch"):
            d.pop(same_bytes)
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


PRESETS = Path(str(resources.files("nfvo") / "configs"))  # shipped config files, ``--config NAME``


def presets() -> list[str]:
    """The names of the shipped config files (``paper``, ...)."""
    return sorted(p.stem for p in PRESETS.glob("*.yaml"))


def _typed(name: str, kind: str, value, source: str):
    """``value`` checked against the field's annotation ``kind`` (``"int"``, ``"float | None"``, ...)."""
    optional = "None" in kind
    if value is None or (optional and isinstance(value, str) and value.lower() in ("none", "null", "~")):
        if optional:
            return None
        raise NfvoError(f"{source}: setting {name} cannot be empty")
    base = kind.split("|")[0].strip()
    if base == "bool" and isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "on", "off"):
        return value.lower() in ("true", "yes", "on")
    try:
        if base == "bool" and isinstance(value, bool):
            return value
        if base == "int" and not isinstance(value, bool) and float(value) == int(float(value)):
            return int(float(value))
        if base == "float" and not isinstance(value, bool):
            return float(value)
        if base == "str" and not isinstance(value, (bool, dict, list)):
            return str(value)
    except (TypeError, ValueError, OverflowError):
        pass
    wanted = {"bool": "true or false", "int": "a whole number", "float": "a number", "str": "a name"}[base]
    raise NfvoError(f"{source}: setting {name}={value}: expected {wanted}")


def apply_settings(config: TrackConfig, settings: dict, source: str) -> TrackConfig:
    """``config`` with the ``settings`` (key -> value, from a file or ``--set``) applied and validated.

    Raises NfvoError naming ``source`` for an unknown key or a value of the wrong type or range."""
    kinds = {f.name: str(f.type) for f in fields(TrackConfig)}
    unknown = [k for k in settings if k not in kinds]
    if unknown:
        raise NfvoError(f"{source}: unknown setting {unknown[0]!r}; the settings are listed in docs/CONFIG.md "
                        f"({', '.join(kinds)})")
    out = replace(config, **{k: _typed(k, kinds[k], v, source) for k, v in settings.items()})
    try:
        out.validate()
    except NfvoError as exc:
        raise NfvoError(f"{source}: {exc}") from None
    return out


def read_config_file(name: str) -> tuple[dict, str]:
    """(settings, source) of a config file: ``name`` is a YAML file's path or a preset's name (:func:`presets`)."""
    import yaml

    path = Path(name)
    if not path.is_file() and (PRESETS / f"{name}.yaml").is_file():
        path = PRESETS / f"{name}.yaml"
    if not path.is_file():
        raise NfvoError(f"{name}: no such config file or preset (presets: {', '.join(presets())})")
    try:
        settings = yaml.safe_load(path.read_text()) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise NfvoError(f"{name}: not a readable YAML config file ({str(exc).splitlines()[0]})") from None
    if not isinstance(settings, dict):
        raise NfvoError(f"{name}: a config file holds `key: value` lines, got {type(settings).__name__}")
    return settings, name


def parse_set(item: str) -> dict:
    """``"keep=0.3"`` -> ``{"keep": "0.3"}`` (typed by :func:`apply_settings`); dashes in the key count as
    underscores."""
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise NfvoError(f"setting {item!r}: expected KEY=VALUE, e.g. refine_keep=0.25")
    return {key.strip().replace("-", "_"): value.strip()}


def load_config(files=(), sets=(), base: TrackConfig | None = None) -> TrackConfig:
    """The settings of ``base`` (default: the defaults) with the config ``files`` (paths or preset names) and
    then the ``KEY=VALUE`` strings ``sets`` applied in order (the later wins).

    Examples:
        >>> load_config(["paper"]).scale
        'posenet'
        >>> load_config(sets=["keep=0.3", "max_rotation_change=none"]).max_rotation_change is None
        True
    """
    config = TrackConfig() if base is None else base
    for name in files:
        config = apply_settings(config, *read_config_file(name))
    for item in sets:
        config = apply_settings(config, parse_set(item), "the command line")
    return config
