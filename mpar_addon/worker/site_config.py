"""The site file: the rig's and the site's settings for the worker, so a run is one short command.

``python run_projection.py --config site.toml`` (or ``site.json``); every command-line option
given as well overrides the file.  TOML example (all keys optional)::

    scene = "walls/level2_north.json"   # relative to this file
    source = "0"                        # camera index, device, stream URL, video, folder, "sim"
    sink = "window:1+http"              # projector window on display 1, preview over http
    hold_s = 0.5                        # hold the last good pose this long, then blank
    status_interval_s = 1.0             # status line period (0 = off)
    log_level = "INFO"
    observer = "eye"                    # or: eye = [1800, 1600, 1500]  (wall mm)
    frames = 0                          # 0 / absent: run until stopped

    [camera]
    width = 1280
    height = 720
    fps = 60
    fourcc = "MJPG"
    lock_focus = true
    focus = 0
    lock_exposure = true
    exposure = -6

    [http]
    host = "0.0.0.0"
    port = 8080
    allow_remote = true
    token = "a-long-random-string"      # default: a new random one each run
    max_clients = 4
    jpeg_quality = 80
    mode = "vector"                     # the page draws the display list; "mjpeg": JPEG frames
    max_fps = 60                        # MJPEG encoder cap (the display's refresh), 0 = none

    [window]
    vsync = true
    hold_s = 2.0

Unknown keys and wrong types are refused with one line naming the file and the key
(:class:`~mpar_addon.errors.ConfigError`): a typo in a site file must not silently fall back to
a default in front of the wall.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..fileio import parse_json_text, read_limited
from ..io.options import CAMERA_OPTIONS, HTTP_OPTIONS, NUMBER, WINDOW_OPTIONS, Option, OptionSet, quote

__all__ = [
    "SiteConfig",
    "load_site_config",
    "parse_eye",
    "site_config_from_dict",
    "LOG_LEVELS",
    "Settings",
    "resolve_settings",
    "DEFAULT_SOURCE",
    "DEFAULT_SINK",
    "DEFAULT_STATUS_INTERVAL_S",
]

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
DEFAULT_SOURCE = "sim"
DEFAULT_SINK = "out/projector_frames"
DEFAULT_STATUS_INTERVAL_S = 1.0
MAX_SITE_BYTES = 1024 * 1024  # a site file is a page of settings

# The top level of a site file; the tables are the sources' and sinks' own declarations.
_TOP = OptionSet(
    "site",
    {
        "scene": Option((str,)),
        "source": Option((str, int)),
        "sink": Option((str,)),
        "hold_s": Option(NUMBER, 0),
        "status_interval_s": Option(NUMBER, 0),
        "log_level": Option((str,), choices=LOG_LEVELS),
        "observer": Option((str,)),
        "eye": Option((list,)),
        "frames": Option((int,), 0, note="(0 = until stopped)"),
        "seed": Option((int,), 0, 2**32 - 1),
        "latency_ms": Option(
            NUMBER, 0, 1000, lo_open=True, note="(camera timestamp to light; absent: measured)"
        ),
        "motion": Option((str,), min_length=1),
    },
)
_SECTIONS: dict[str, OptionSet] = {"camera": CAMERA_OPTIONS, "http": HTTP_OPTIONS, "window": WINDOW_OPTIONS}


@dataclass
class SiteConfig:
    """The settings a site file gives (``None``: not given, the worker's default applies).

    ``camera``, ``http`` and ``window`` hold the options of the source and the sinks by name
    (declared in :mod:`mpar_addon.io.options`; see :class:`mpar_addon.io.sources.CaptureSource`,
    :class:`mpar_addon.io.http.HttpSink`, :class:`mpar_addon.io.window.WindowSink`).
    """

    scene: str | None = None
    source: str | None = None
    sink: str | None = None
    hold_s: float | None = None
    status_interval_s: float | None = None
    log_level: str | None = None
    observer: str | None = None
    eye: list[float] | None = None
    frames: int | None = None
    seed: int | None = None
    latency_ms: float | None = None
    motion: str | None = None
    camera: dict[str, Any] = field(default_factory=dict)
    http: dict[str, Any] = field(default_factory=dict)
    window: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def sink_options(self) -> dict[str, Any]:
        """Keyword options for :func:`mpar_addon.io.sinks.open_sink` (each sink takes its own)."""
        return {**self.window, **self.http}


def _check_section(data: Any, spec: OptionSet, where: str, prefix: str) -> dict[str, Any]:
    """``data`` checked against ``spec``; a refusal reads ``{where}: {prefix}{key} ...``."""
    at = f"{where}: {prefix.rstrip('.')}" if prefix else where
    if not isinstance(data, dict):
        raise ConfigError(f"{at}: must be a table/object, got {type(data).__name__}")
    for key, value in data.items():
        opt = spec.get(key)
        if opt is None:
            raise ConfigError(f"{at}: unknown key {quote(key)} (known: {', '.join(sorted(spec))})")
        why = opt.problem(key, value)
        if why is not None:
            raise ConfigError(f"{where}: {prefix}{why}")
    return dict(data)


def parse_eye(value: Any, label: str = "--eye") -> list[float]:
    """An observer's eye ``[x, y, z]`` in wall mm from ``"x,y,z"`` (or ``"x y z"``) or a list of
    three numbers; a :class:`ConfigError` naming ``label`` otherwise."""
    eye: list[float] | None = None
    if isinstance(value, str):
        try:
            eye = [float(v) for v in value.replace(",", " ").split()]
        except ValueError:
            eye = None
    elif isinstance(value, list | tuple) and all(Option(NUMBER).type_ok(v) for v in value):
        eye = [float(v) for v in value]
    if eye is None or len(eye) != 3 or not all(math.isfinite(v) for v in eye):
        raise ConfigError(f"{label} {quote(value)}: expected three finite numbers x, y, z (wall mm)")
    return eye


def site_config_from_dict(data: Any, base_dir: Path | None = None, where: str = "site config") -> SiteConfig:
    """Validate a parsed site file; relative ``scene`` paths resolve against ``base_dir``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a table/object at the top, got {type(data).__name__}")
    top = {k: v for k, v in data.items() if k not in _SECTIONS}
    if isinstance(top.get("log_level"), str):
        top["log_level"] = top["log_level"].upper()
    cfg = SiteConfig(**_check_section(top, _TOP, where, ""))
    for name, spec in _SECTIONS.items():
        if name in data:
            setattr(cfg, name, _check_section(data[name], spec, where, f"[{name}]."))
    if cfg.source is not None:
        cfg.source = str(cfg.source)
    if cfg.eye is not None:
        cfg.eye = parse_eye(cfg.eye, f"{where}: eye")
    for key in ("sink", "scene"):
        value = getattr(cfg, key)
        if value is not None and not value.strip():
            raise ConfigError(f"{where}: {key} must not be empty")
    if cfg.scene is not None and base_dir is not None:
        p = Path(cfg.scene).expanduser()
        cfg.scene = str(p if p.is_absolute() else base_dir / p)
    return cfg


def load_site_config(path: str | Path) -> SiteConfig:
    """Read a site file (``.toml``, or ``.json``; by extension, TOML otherwise).

    Raises :class:`ConfigError` with one line naming the file (and line, for a syntax error).
    """
    path = Path(path).expanduser()
    raw = read_limited(path, "site config", MAX_SITE_BYTES)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"site config {path} is not UTF-8 text (byte {e.start})") from None
    if path.suffix.lower() == ".json":
        data = parse_json_text(text, f"site config {path}")
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(
                f"site config {path} is not valid TOML ({str(e).splitlines()[0][:200]})"
            ) from None
        except RecursionError:
            raise ConfigError(f"site config {path}: nested too deep") from None
        except ValueError as e:  # an integer of more than 4300 digits
            raise ConfigError(f"site config {path}: {str(e).split(';')[0][:120]}") from None
    cfg = site_config_from_dict(data, path.parent, where=str(path))
    cfg.path = path
    return cfg


def known_keys() -> dict[str, list[str]]:
    """The keys a site file may have, by section (``""`` for the top level); for docs and tests."""
    out = {"": sorted(f.name for f in fields(SiteConfig) if f.name not in ("path", *_SECTIONS))}
    out.update({name: sorted(spec) for name, spec in _SECTIONS.items()})
    return out


# ---------------------------------------------------------------------------------------------
# Settings: command line over site file over defaults


@dataclass
class Settings:
    """Everything the worker runs with, after merging the site file and the command line.

    ``frames``: ``None`` the source's default (300 for the simulated rig), 0 until stopped.
    ``eye``: the observer's eye ``[x, y, z]`` in wall mm (``"x,y,z"`` is parsed).
    ``latency_ms``: the loop's display latency, camera timestamp to light (``None``: the session
    measures it); ``motion``: a motion source (IMU) spec; ``measure_latency``: the site set-up
    mode that only measures and prints the latency.
    """

    scene: str | None = None
    source: str = DEFAULT_SOURCE
    sink: str = DEFAULT_SINK
    frames: int | None = None
    seed: int = 0
    eye: list[float] | None = None
    observer: str | None = None
    hold_s: float | None = None
    status_interval_s: float = DEFAULT_STATUS_INTERVAL_S
    log_level: str = "WARNING"
    summary_json: str | None = None
    calibration_views: str | None = None
    latency_ms: float | None = None
    motion: str | None = None
    measure_latency: bool = False
    source_options: dict[str, Any] = field(default_factory=dict)
    sink_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # The site file's rules, for settings made in code as well.
        if self.frames is not None:
            why = _TOP["frames"].problem("frames", self.frames)
            if why is not None:
                raise ConfigError(why)
        if self.eye is not None:
            self.eye = parse_eye(self.eye)
        why = _TOP["seed"].problem("seed", self.seed)
        if why is not None:
            raise ConfigError(f"--{why}")
        for key in ("hold_s", "latency_ms"):
            value = getattr(self, key)
            if value is not None:
                why = _TOP[key].problem(key, value)
                if why is not None:
                    raise ConfigError(f"--{why.replace('_', '-', 1)}")
        if self.motion is not None and not str(self.motion).strip():
            raise ConfigError("--motion must not be empty")


def resolve_settings(cli: Mapping[str, Any] | Any) -> Settings:
    """Merge: a value given on the command line wins over the site file, which wins over defaults.

    ``cli``: the command line's values by option name (``argparse.Namespace`` or a mapping:
    ``config``, ``scene``, ``source``, ``sink``, ``frames``, ``seed``, ``eye``, ``observer``,
    ``hold_s``, ``status_interval``, ``no_progress``, ``log_level``, ``summary_json``,
    ``allow_remote``, ``http_mode``); an option absent or ``None`` was not given.
    """
    args = dict(cli) if isinstance(cli, Mapping) else vars(cli)
    arg = args.get
    cfg = load_site_config(arg("config")) if arg("config") else SiteConfig()

    def pick(name: str, conf: Any, default: Any) -> Any:
        given = arg(name)
        return given if given is not None else (conf if conf is not None else default)

    if arg("frames") is not None and arg("frames") <= 0:  # 0 (site file only): until stopped
        raise ConfigError(f"--frames must be positive, got {arg('frames')}")
    sink_options = cfg.sink_options()
    sink_options["allow_remote"] = bool(pick("allow_remote", cfg.http.get("allow_remote"), False))
    mode = pick("http_mode", cfg.http.get("mode"), None)
    if mode is not None:
        sink_options["mode"] = mode
    interval = pick("status_interval", cfg.status_interval_s, DEFAULT_STATUS_INTERVAL_S)
    return Settings(
        scene=pick("scene", cfg.scene, None),
        source=str(pick("source", cfg.source, DEFAULT_SOURCE)),
        sink=pick("sink", cfg.sink, DEFAULT_SINK),
        frames=pick("frames", cfg.frames, None),
        seed=int(pick("seed", cfg.seed, 0)),
        eye=pick("eye", cfg.eye, None),
        observer=pick("observer", cfg.observer, None),
        hold_s=pick("hold_s", cfg.hold_s, None),
        status_interval_s=0.0 if arg("no_progress") else float(interval),
        log_level=pick("log_level", cfg.log_level, "WARNING"),
        summary_json=arg("summary_json"),
        calibration_views=arg("calibration_views"),
        latency_ms=pick("latency_ms", cfg.latency_ms, None),
        motion=pick("motion", cfg.motion, None),
        measure_latency=bool(arg("measure_latency")),
        source_options=dict(cfg.camera),
        sink_options=sink_options,
    )
