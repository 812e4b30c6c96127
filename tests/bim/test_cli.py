"""mpar_addon.bim.cli: the commands, and bad input as one line on stderr with exit code 2."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mpar_addon.bim.cli import main
from mpar_addon.overlay import load_overlay

REPO = Path(__file__).resolve().parents[2]
DEMO = REPO / "samples" / "demo_wall.ifc"
LAYOUT = REPO / "samples" / "demo_layout.json"
SHARED_IFC = Path(__file__).resolve().parents[3] / "shared" / "ifc"
needs_shared = pytest.mark.skipif(
    not SHARED_IFC.is_dir(), reason=f"the shared real IFC models are not at {SHARED_IFC}"
)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    """The command line as a user runs it (exit code and stderr are what is tested)."""
    return subprocess.run(
        [sys.executable, "-m", "mpar_addon.bim.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_info(capsys):
    assert main(["info", str(DEMO), "--quiet", "-v"]) == 0
    out = capsys.readouterr().out
    assert "IFC4, length unit millimetre" in out
    assert "IfcFlowSegment" in out and "by_type    6  loaded    6" in out
    assert "P-CW-1" in out and "systems=Domestic cold water" in out


def test_info_json(capsys):
    assert main(["info", str(DEMO), "--json", "--quiet", "--processes", "1"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["schema"] == "IFC4" and data["elements"] == 10 and data["skipped"] == []


def test_all_openings_gives_the_same_model(capsys):
    args = ["info", str(DEMO), "--json", "--quiet", "--processes", "1", "--classes", "IfcElement"]
    assert main(args) == 0
    fast = json.loads(capsys.readouterr().out)
    assert main([*args, "--all-openings"]) == 0
    ordinary = json.loads(capsys.readouterr().out)
    assert fast["counts"] == ordinary["counts"] and fast["triangles"] == ordinary["triangles"]
    assert "pass_first" in fast["timings_s"] and "pass_first" not in ordinary["timings_s"]


def test_silhouettes_json_and_overlay(tmp_path, capsys):
    out, ov = tmp_path / "s.json", tmp_path / "o.json"
    assert (
        main(
            [
                "silhouettes",
                str(DEMO),
                "--eye",
                "1000",
                "1600",
                "1500",
                "--out",
                str(out),
                "--overlay",
                str(ov),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert data["mode"] == "observer" and data["eye_mm"] == [1000.0, 1600.0, 1500.0]
    assert len(data["elements"]) == 9 and data["excluded"][0]["reason"] == "in front of the wall face"
    assert "W-01 demo wall" in data["wall"]
    overlay = load_overlay(ov)
    assert overlay.name == "bim observer" and overlay.primitives
    assert main(["silhouettes", str(DEMO), "--orthographic", "--out", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["mode"] == "orthographic"


def test_explicit_wall(tmp_path):
    out = tmp_path / "s.json"
    args = ["silhouettes", str(DEMO), "--orthographic", "--out", str(out), "--quiet"]
    assert main([*args, "--wall-origin", "0", "0", "0", "--wall-normal", "0", "-1", "0"]) == 0
    data = json.loads(out.read_text())
    assert data["wall_frame"]["normal"] == [0.0, -1.0, 0.0] and len(data["elements"]) == 9


def test_preview_writes_both_modes(tmp_path):
    assert main(["preview", str(DEMO), "--layout", str(LAYOUT), "--out-dir", str(tmp_path), "--quiet"]) == 0
    ortho = cv2.imread(str(tmp_path / "demo_wall_orthographic.png"))
    observer = cv2.imread(str(tmp_path / "demo_wall_observer.png"))
    both = cv2.imread(str(tmp_path / "demo_wall_both.png"))
    assert ortho is not None and observer is not None and both is not None
    assert ortho.shape == observer.shape
    differ = np.abs(ortho.astype(int) - observer).sum(axis=2) > 30
    assert 0.005 < differ.mean() < 0.5  # the content moved, the wall and tags did not


def test_record_then_info(tmp_path, capsys):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    assert (
        main(
            [
                "record",
                str(path),
                "--frame",
                "wall",
                "--wall",
                "W-01 demo wall",
                "--start",
                "500",
                "1500",
                "-350",
                "--end",
                "1500",
                "1500",
                "-350",
                "--diameter-mm",
                "22",
                "--confidence",
                "0.7",
                "--time",
                "2025-03-01T10:15:00",
            ]
        )
        == 0
    )
    assert "recorded Detected pipe" in capsys.readouterr().out
    assert main(["info", str(path), "--quiet", "--classes", "IfcPipeSegment", "-v"]) == 0
    assert "Detected pipe" in capsys.readouterr().out


@pytest.mark.parametrize(
    "make, args, message",
    [
        (lambda p: p.write_text("this is not an IFC file\n"), ["info"], "not a readable IFC file"),
        (lambda p: p.write_bytes(DEMO.read_bytes()[:4000]), ["info"], "truncated"),
        (
            lambda p: p.write_bytes(DEMO.read_bytes().replace(b"('IFC4')", b"('IFC7')")),
            ["info"],
            "unknown IFC schema",
        ),
        (lambda p: shutil.copy(DEMO, p), ["preview", "--wall", "2XXXXXXXXXXXXXXXXXXXXX"], "not found"),
        (
            lambda p: shutil.copy(DEMO, p),
            ["info", "--classes", "IfcNoSuchClass"],
            "does not exist in schema IFC4",
        ),
        (
            lambda p: shutil.copy(DEMO, p),
            ["silhouettes", "--eye", "0", "0", "-5", "--out", "x.json"],
            "behind the wall",
        ),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, make, args, message):
    path = tmp_path / "in.ifc"
    make(path)
    cmd, *rest = args
    r = run_cli(cmd, str(path), "--quiet", *rest)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.stderr


@needs_shared
def test_ifc2x3_class_that_does_not_exist():
    r = run_cli("info", str(SHARED_IFC / "Duplex_A_20110907.ifc"), "--classes", "IfcPipeSegment", "--quiet")
    assert r.returncode == 2
    assert r.stderr.strip() == (
        "error: class 'IfcPipeSegment' does not exist in schema IFC2X3 "
        "(IFC2X3 has only the generic IfcFlowSegment/IfcFlowFitting...)"
    )


def test_missing_file_exit_code():
    r = run_cli("info", "/nonexistent.ifc")
    assert r.returncode == 2 and r.stderr.strip() == "error: IFC file not found: /nonexistent.ifc"
