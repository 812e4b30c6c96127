"""The site file (mpar_addon.worker.site_config) and its merge with the worker's command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.worker.site_config import (
    DEFAULT_SINK,
    known_keys,
    load_site_config,
    resolve_settings,
    site_config_from_dict,
)

ROOT = Path(__file__).resolve().parents[2]

SITE_TOML = """
scene = "walls/north.json"
source = "0"
sink = "window:1+http"
hold_s = 0.4
status_interval_s = 2.0
log_level = "info"
observer = "eye"

[camera]
width = 1280
height = 720
fps = 60
fourcc = "MJPG"
lock_focus = true
focus = 0
exposure = -6

[http]
host = "0.0.0.0"
port = 8081
allow_remote = true
token = "0123456789abcdef0123"
jpeg_quality = 80

[window]
vsync = false
"""


def test_toml_site_file(tmp_path: Path) -> None:
    p = tmp_path / "site.toml"
    p.write_text(SITE_TOML)
    cfg = load_site_config(p)
    assert cfg.scene == str(tmp_path / "walls" / "north.json")  # relative to the site file
    assert cfg.source == "0" and cfg.sink == "window:1+http" and cfg.hold_s == 0.4
    assert cfg.log_level == "INFO" and cfg.status_interval_s == 2.0
    assert cfg.camera == {
        "width": 1280,
        "height": 720,
        "fps": 60,
        "fourcc": "MJPG",
        "lock_focus": True,
        "focus": 0,
        "exposure": -6,
    }
    opts = cfg.sink_options()
    assert opts["host"] == "0.0.0.0" and opts["port"] == 8081 and opts["vsync"] is False


def test_json_site_file_and_integer_source(tmp_path: Path) -> None:
    p = tmp_path / "site.json"
    p.write_text(json.dumps({"source": 2, "http": {"port": 9000}}))
    cfg = load_site_config(p)
    assert cfg.source == "2" and cfg.http == {"port": 9000}


@pytest.mark.parametrize(
    "data, msg",
    [
        ({"sorce": "0"}, "unknown key 'sorce'"),
        ({"camera": {"widht": 10}}, "unknown key 'widht'"),
        ({"camera": {"width": "1280"}}, "[camera].width: expected an integer"),
        ({"camera": {"width": True}}, "[camera].width: expected an integer"),
        ({"camera": {"width": -5}}, "[camera].width must be in (0, 16384]"),
        ({"camera": {"fourcc": "MJPEG"}}, "fourcc must be 4 characters"),
        ({"camera": 5}, "[camera]: must be a table"),
        ({"http": {"port": 70000}}, "[http].port must be 0..65535"),
        ({"http": {"token": "short"}}, "at least 16 characters"),
        ({"http": {"jpeg_quality": 0}}, "jpeg_quality must be 1..100"),
        ({"http": {"max_clients": 65}}, "[http].max_clients must be 1..64, got 65"),
        ({"http": {"mode": "h264"}}, "[http].mode must be one of vector, mjpeg, got 'h264'"),
        ({"window": {"hold_s": -1}}, "[window].hold_s must be >= 0"),
        ({"hold_s": -1}, "hold_s must be >= 0"),
        ({"hold_s": "soon"}, "hold_s: expected a number"),
        ({"log_level": "LOUD"}, "log_level must be one of"),
        ({"eye": [1, 2]}, "eye [1, 2]: expected three finite numbers"),
        ({"eye": [1, 2, True]}, "eye [1, 2, True]: expected three finite numbers"),
        ({"frames": -3}, "frames must be >= 0"),
        ({"sink": " "}, "sink must not be empty"),
        ([1, 2], "must be a table/object at the top"),
    ],
)
def test_bad_values_one_line(data, msg: str) -> None:
    with pytest.raises(ConfigError) as e:
        site_config_from_dict(data, where="site.toml")
    text = str(e.value)
    assert msg in text and "\n" not in text and text.startswith("site.toml")


@pytest.mark.parametrize(
    "name, text, msg",
    [
        ("site.toml", "source = ", "is not valid TOML"),
        ("site.json", "{", "is not valid JSON (line 1"),
        ("site.json", '{"hold_s": NaN}', "NaN is not allowed"),
        ("site.toml", "hold_s = nan", "must be finite"),
    ],
)
def test_syntax_errors_name_the_file(tmp_path: Path, name: str, text: str, msg: str) -> None:
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_site_config(p)
    assert msg in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)


def test_missing_and_folder(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="site config not found"):
        load_site_config(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="is a folder"):
        load_site_config(tmp_path)


def test_command_line_overrides_the_site_file(tmp_path: Path) -> None:
    p = tmp_path / "site.toml"
    p.write_text(SITE_TOML)
    s = resolve_settings({"config": str(p)})
    assert (s.source, s.sink, s.hold_s, s.status_interval_s, s.log_level) == (
        "0",
        "window:1+http",
        0.4,
        2.0,
        "INFO",
    )
    assert s.source_options["fps"] == 60 and s.sink_options["allow_remote"] is True
    s = resolve_settings(
        {"scene": "x.json", "config": str(p), "source": "sim", "sink": "null", "hold_s": 1.0}
        | {"log_level": "ERROR", "frames": None}  # None: not given
    )
    assert (s.scene, s.source, s.sink, s.hold_s, s.log_level) == ("x.json", "sim", "null", 1.0, "ERROR")
    s = resolve_settings({"no_progress": True, "config": str(p)})
    assert s.status_interval_s == 0
    defaults = resolve_settings({})
    assert defaults.source == "sim" and defaults.sink == DEFAULT_SINK
    assert defaults.sink_options == {"allow_remote": False}


def test_known_keys_are_documented() -> None:
    doc = (ROOT / "docs" / "SITE.md").read_text()
    for section, keys in known_keys().items():
        for k in keys:
            assert k in doc, (section, k)


def test_worker_runs_from_a_site_file(tmp_path: Path) -> None:
    p = tmp_path / "site.json"
    scene = ROOT / "samples" / "pipes_scene.json"
    p.write_text(json.dumps({"scene": str(scene), "sink": "null", "frames": 3, "status_interval_s": 0}))
    r = subprocess.run(
        [sys.executable, str(ROOT / "run_projection.py"), "--config", str(p)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert "frames: 3" in r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nwidth = 'wide'\n")
    r = subprocess.run(
        [sys.executable, str(ROOT / "run_projection.py"), "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "[camera].width" in lines[0]


# -- hostile files: devices, FIFOs, deep nesting, huge values -----------------------------------
@pytest.mark.parametrize("name", ["/dev/zero", "/dev/urandom", "fifo"])
def test_site_config_must_be_a_regular_file(tmp_path, name):
    import os
    import time

    if name == "fifo":
        name = str(tmp_path / "site.toml")
        os.mkfifo(name)
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match="not a regular file"):
        load_site_config(name)
    assert time.monotonic() - t0 < 2.0


def test_site_config_deep_nesting_and_long_values_are_one_short_line(tmp_path):
    deep = tmp_path / "site.json"
    deep.write_text('{"scene": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(ConfigError, match="nested deeper than 64 levels"):
        load_site_config(deep)
    deep_toml = tmp_path / "site.toml"
    deep_toml.write_text("scene = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ConfigError, match="site.toml"):
        load_site_config(deep_toml)
    big = tmp_path / "big.json"
    big.write_text(json.dumps({"camera": {"width": "9" * 900_000}}))
    with pytest.raises(ConfigError, match=r"\[camera\].width: expected an integer") as e:
        load_site_config(big)
    assert len(str(e.value)) < 300
    typo = tmp_path / "typo.json"
    typo.write_text(json.dumps({"x" * 900_000: 1}))
    with pytest.raises(ConfigError, match="unknown key") as e:
        load_site_config(typo)
    assert len(str(e.value)) < 600


def test_site_config_over_its_size_limit_is_refused(tmp_path):
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * 2_000_000 + "\n")
    with pytest.raises(ConfigError, match="too large"):
        load_site_config(big)
