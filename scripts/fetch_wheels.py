"""Download the wheels the Blender extension bundles into ./wheels/ (git-ignored).

    python scripts/fetch_wheels.py                      # every platform x Python version
    python scripts/fetch_wheels.py --only linux-x64:cp311   # the CI build (~115 MB)

Blender ships numpy, so it is not bundled.  opencv-contrib-python-headless, pupil-apriltags and ifcopenshell are,
with the runtime dependencies ifcopenshell imports (shapely is platform specific; the rest are
pure Python and downloaded once), and IfcOpenShell's BCF library (bcf-client, with xsdata).  Every wheel comes from ``pip download --only-binary=:all:
--platform ... --python-version ...`` with the pins below; nothing is rebuilt or modified.

Availability checked on PyPI with ``pip download`` (2026-12): opencv-contrib-python-headless
4.11.0.86 is an abi3 wheel (cp37-abi3) for manylinux2014 x86_64, win_amd64 and macOS 13+ arm64,
so the same file serves cp311 and cp313; ifcopenshell 0.9.0.post1 and shapely 2.2.0 have
cp311 and cp313 wheels for all three platforms.  No pin had to be moved.  pupil-apriltags
1.0.4.post11 (AprilTag 3, the tag detector; MIT binding of the BSD-2 library) has cp311 and
cp313 wheels for manylinux2014 x86_64, win_amd64 and macOS 11+ arm64 (2-8 MB each).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WHEELS = ROOT / "wheels"

#: Binary packages: one wheel per (platform, Python version).  Exact pins.
BINARY = [
    "opencv-contrib-python-headless==4.11.0.86",
    "ifcopenshell==0.9.0.post1",
    "shapely==2.2.0",
    "pupil-apriltags==1.0.4.post11",
]
#: Pure-Python runtime dependencies of ifcopenshell (py3-none-any), same pins as requirements.
PURE = [
    "lark==1.3.1",
    "typing_extensions==4.16.0",
    "isodate==0.7.2",
    "python-dateutil==4.0.0",
    "tzdata==2026.6",
    "pyparsing==3.3.3",
    # the BCF export (IfcOpenShell's BCF library) and its XML binding; bcf-client's other
    # dependency, requests, is only imported by its BCF-API client, which MPAR does not use
    "bcf-client==0.9.0",
    "xsdata==26.12",
]

#: Blender platform -> pip platform tags it accepts (newest first is not needed; pip picks).
#: Linux: Blender 4.2+ needs glibc 2.28; ifcopenshell's wheels are manylinux_2_31, as Bonsai's.
PLATFORMS = {
    "linux-x64": [
        "manylinux2014_x86_64",
        "manylinux_2_17_x86_64",
        "manylinux_2_28_x86_64",
        "manylinux_2_31_x86_64",
    ],
    "windows-x64": ["win_amd64"],
    "macos-arm64": [f"macosx_{v}_0_arm64" for v in range(11, 16)],
}
#: Python tag -> Blender versions using it.  3.11: Blender 4.2-5.0; 3.13: Blender 5.1+.
PYTHONS = {"cp311": "3.11", "cp313": "3.13"}


def pip_download(specs: list[str], dest: Path, platform_tags: list[str] | None, python: str) -> None:
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", "-q"]
    cmd += ["--disable-pip-version-check", "--python-version", python, "--implementation", "cp"]
    for tag in platform_tags or []:
        cmd += ["--platform", tag]
    cmd += ["-d", str(dest), *specs]
    print("fetch_wheels:", " ".join(cmd[3:]), flush=True)
    subprocess.run(cmd, check=True)


def fetch(combos: list[tuple[str, str]], dest: Path = WHEELS) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    pip_download(PURE, dest, None, "3.11")
    for platform, py in combos:
        pip_download(BINARY, dest, PLATFORMS[platform], PYTHONS[py])


def parse_combos(values: list[str] | None) -> list[tuple[str, str]]:
    if not values:
        return [(p, py) for py in PYTHONS for p in PLATFORMS]
    out = []
    for v in values:
        platform, _, py = v.partition(":")
        if platform not in PLATFORMS or py not in PYTHONS:
            raise SystemExit(
                f"fetch_wheels: --only wants PLATFORM:PY with {list(PLATFORMS)} x {list(PYTHONS)}, got {v!r}"
            )
        out.append((platform, py))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--only", action="append", metavar="PLATFORM:PY", help="e.g. linux-x64:cp311 (repeatable)"
    )
    ap.add_argument("--dest", type=Path, default=WHEELS)
    args = ap.parse_args(argv)
    try:
        fetch(parse_combos(args.only), args.dest)
    except subprocess.CalledProcessError as e:
        print(f"fetch_wheels: pip download failed (exit {e.returncode})", file=sys.stderr)
        return 2
    for w in sorted(args.dest.glob("*.whl")):
        print(f"  {w.stat().st_size / 1e6:7.1f} MB  {w.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
