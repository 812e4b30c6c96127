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

import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ..errors import ConfigError

__all__ = ["SiteConfig", "load_site_config", "site_config_from_dict", "LOG_LEVELS"]

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

# key -> (python types accepted, check) for each section; bool is not an int here.
_NUM = (int, float)
_CAMERA = {
    "width": (int,),
    "height": (int,),
    "fps": _NUM,
    "fourcc": (str,),
    "lock_focus": (bool,),
    "focus": _NUM,
    "lock_exposure": (bool,),
    "exposure": _NUM,
    "realtime": (bool,),
}
_HTTP = {
    "host": (str,),
    "port": (int,),
    "allow_remote": (bool,),
    "token": (str,),
    "max_clients": (int,),
    "jpeg_quality": (int,),
    "mode": (str,),
    "max_fps": _NUM,
}
_WINDOW = {"vsync": (bool,), "hold_s": _NUM, "driver": (str,)}
_TOP = {
    "scene": (str,),
    "source": (str, int),
    "sink": (str,),
    "hold_s": _NUM,
    "status_interval_s": _NUM,
    "log_level": (str,),
    "observer": (str,),
    "eye": (list,),
    "frames": (int,),
    "seed": (int,),
}
_SECTIONS = {"camera": _CAMERA, "http": _HTTP, "window": _WINDOW}


@dataclass
class SiteConfig:
    """The settings a site file gives (``None``: not given, the worker's default applies).

    ``camera``, ``http`` and ``window`` hold the options of the source and the sinks by name
    (see :class:`mpar_addon.io.sources.CaptureSource`, :class:`mpar_addon.io.http.HttpSink`,
    :class:`mpar_addon.io.window.WindowSink`).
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
    camera: dict[str, Any] = field(default_factory=dict)
    http: dict[str, Any] = field(default_factory=dict)
    window: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def sink_options(self) -> dict[str, Any]:
        """Keyword options for :func:`mpar_addon.io.sinks.open_sink` (each sink takes its own)."""
        return {**self.window, **self.http}


def _type_ok(value: Any, types: tuple[type, ...]) -> bool:
    if isinstance(value, bool) and bool not in types:
        return False
    return isinstance(value, types)


def _type_names(types: tuple[type, ...]) -> str:
    names = {int: "an integer", float: "a number", str: "a string", bool: "true/false", list: "a list"}
    if types == _NUM:
        return "a number"
    return " or ".join(names[t] for t in types)


def _check_section(data: Any, spec: dict[str, tuple[type, ...]], where: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a table/object, got {type(data).__name__}")
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key not in spec:
            raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(spec))})")
        types = spec[key]
        if not _type_ok(value, types):
            raise ConfigError(f"{where}.{key}: expected {_type_names(types)}, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{where}.{key}: must be finite, got {value}")
        out[key] = value
    return out


def _positive(d: dict[str, Any], key: str, where: str, lo: float = 0.0, hi: float = math.inf) -> None:
    if key in d and not (lo < d[key] <= hi):
        raise ConfigError(f"{where}.{key}: must be in ({lo:g}, {hi:g}], got {d[key]}")


def site_config_from_dict(data: Any, base_dir: Path | None = None, where: str = "site config") -> SiteConfig:
    """Validate a parsed site file; relative ``scene`` paths resolve against ``base_dir``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a table/object at the top, got {type(data).__name__}")
    top = {k: v for k, v in data.items() if k not in _SECTIONS}
    cfg = SiteConfig(**_check_section(top, _TOP, where))
    for name, spec in _SECTIONS.items():
        if name in data:
            setattr(cfg, name, _check_section(data[name], spec, f"{where}: [{name}]"))
    if cfg.source is not None:
        cfg.source = str(cfg.source)
    if cfg.hold_s is not None and cfg.hold_s < 0:
        raise ConfigError(f"{where}: hold_s must be >= 0, got {cfg.hold_s}")
    if cfg.status_interval_s is not None and cfg.status_interval_s < 0:
        raise ConfigError(f"{where}: status_interval_s must be >= 0, got {cfg.status_interval_s}")
    if cfg.log_level is not None:
        cfg.log_level = cfg.log_level.upper()
        if cfg.log_level not in LOG_LEVELS:
            raise ConfigError(
                f"{where}: log_level must be one of {', '.join(LOG_LEVELS)}, got {cfg.log_level!r}"
            )
    if cfg.frames is not None and cfg.frames < 0:
        raise ConfigError(f"{where}: frames must be >= 0 (0 = until stopped), got {cfg.frames}")
    if cfg.eye is not None:
        eye = cfg.eye
        if len(eye) != 3 or not all(_type_ok(v, _NUM) and math.isfinite(v) for v in eye):
            raise ConfigError(f"{where}: eye must be three finite numbers [x, y, z] (wall mm), got {eye!r}")
        cfg.eye = [float(v) for v in eye]
    for sink in ("sink", "scene"):
        value = getattr(cfg, sink)
        if value is not None and not value.strip():
            raise ConfigError(f"{where}: {sink} must not be empty")
    if cfg.scene is not None and base_dir is not None:
        p = Path(cfg.scene).expanduser()
        cfg.scene = str(p if p.is_absolute() else base_dir / p)
    cam, http, win = cfg.camera, cfg.http, cfg.window
    _positive(cam, "width", f"{where}: [camera]", 0, 16384)
    _positive(cam, "height", f"{where}: [camera]", 0, 16384)
    _positive(cam, "fps", f"{where}: [camera]", 0, 1000)
    if "fourcc" in cam and len(cam["fourcc"]) != 4:
        raise ConfigError(
            f'{where}: [camera].fourcc must be 4 characters (e.g. "MJPG"), got {cam["fourcc"]!r}'
        )
    if "port" in http and not 0 <= http["port"] <= 65535:
        raise ConfigError(f"{where}: [http].port must be 0..65535, got {http['port']}")
    _positive(http, "max_clients", f"{where}: [http]", 0, 64)
    if "jpeg_quality" in http and not 1 <= http["jpeg_quality"] <= 100:
        raise ConfigError(f"{where}: [http].jpeg_quality must be 1..100, got {http['jpeg_quality']}")
    if "mode" in http and http["mode"] not in ("vector", "mjpeg"):
        raise ConfigError(f'{where}: [http].mode must be "vector" or "mjpeg", got {http["mode"]!r}')
    if "max_fps" in http and not (math.isfinite(http["max_fps"]) and 0 <= http["max_fps"] <= 1000):
        raise ConfigError(f"{where}: [http].max_fps must be 0..1000 (0: no cap), got {http['max_fps']}")
    if "token" in http and len(http["token"]) < 16:
        raise ConfigError(
            f"{where}: [http].token must be at least 16 characters (or leave it out for a random one)"
        )
    if "hold_s" in win and win["hold_s"] < 0:
        raise ConfigError(f"{where}: [window].hold_s must be >= 0, got {win['hold_s']}")
    return cfg


def load_site_config(path: str | Path) -> SiteConfig:
    """Read a site file (``.toml``, or ``.json``; by extension, TOML otherwise).

    Raises :class:`ConfigError` with one line naming the file (and line, for a syntax error).
    """
    path = Path(path).expanduser()
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"site config not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"site config is a folder, not a file: {path}") from None
    except OSError as e:
        raise ConfigError(f"cannot read site config {path}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"site config {path} is not UTF-8 text (byte {e.start})") from None
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text, parse_constant=_no_constant)
        except json.JSONDecodeError as e:
            raise ConfigError(f"site config {path} is not valid JSON (line {e.lineno}: {e.msg})") from None
        except ValueError as e:
            raise ConfigError(f"site config {path}: {e}") from None
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"site config {path} is not valid TOML ({str(e).splitlines()[0]})") from None
    cfg = site_config_from_dict(data, path.parent, where=str(path))
    cfg.path = path
    return cfg


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed (numbers must be finite)")


def known_keys() -> dict[str, list[str]]:
    """The keys a site file may have, by section (``""`` for the top level); for docs and tests."""
    out = {"": sorted(f.name for f in fields(SiteConfig) if f.name not in ("path", *_SECTIONS))}
    out.update({name: sorted(spec) for name, spec in _SECTIONS.items()})
    return out
