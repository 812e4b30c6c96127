"""The extension as users get it: Blender's validator passes, Blender's builder makes the
linux-x64 / Python 3.11 zip (under 150 MB, no tests or development files in it), and the zip
installs into bpy 5.0.1, enables, runs its operators and disables leaving nothing behind.

Blender runs in a subprocess with ``BLENDER_USER_RESOURCES`` in a temporary folder, so the test
never touches ``~/.config/blender`` and its extension repository starts empty.  The wheels are
fetched once into ./wheels (git-ignored; CI caches them there).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
pytest.importorskip("bpy")


def blender_ext_cli() -> Path:
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import build_extension
    finally:
        sys.path.pop(0)
    return build_extension.blender_ext_cli()


def build_zip(out_dir: Path) -> Path:
    """Build the linux-x64 cp311 zip with the README's command; returns its path."""
    res = subprocess.run(
        [PY, str(ROOT / "scripts" / "build_extension.py"), "--only", "linux-x64:cp311", "--out", str(out_dir / "dist"),
         "--build-dir", str(out_dir / "build")],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    zips = sorted((out_dir / "dist").glob("mpar-*-cp311-linux_x64.zip"))
    assert len(zips) == 1, res.stdout
    assert zips[0].name in res.stdout  # listed, with its size
    return zips[0]


def run_bpy(script: str, user_dir: Path, *args: str, timeout: float = 900) -> dict:
    """Run ``script`` in a fresh Python with bpy, Blender's user dirs in ``user_dir``.

    The script prints one line ``RESULT <json>``; that dict is returned.
    """
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(user_dir), "PYTHONPATH": ""}
    res = subprocess.run(
        [PY, "-c", script, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=user_dir
    )
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")]
    assert res.returncode == 0 and lines, f"exit {res.returncode}\n{res.stdout[-4000:]}\n{res.stderr[-4000:]}"
    return json.loads(lines[-1][len("RESULT ") :])


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory) -> Path:
    return build_zip(tmp_path_factory.mktemp("ext"))


def test_manifest_passes_blenders_validator():
    res = subprocess.run([PY, str(blender_ext_cli()), "validate", str(ROOT)], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def test_zip_contents_and_size(built_zip):
    assert built_zip.stat().st_size < 150e6
    names = zipfile.ZipFile(built_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert any(n.startswith("operators/") for n in names) and any(n.startswith("mpar_addon/") for n in names)
    for banned in ("tests/", "bench/", "docs/", "samples/", "scripts/", ".venv/", "dist/", "build/"):
        assert not any(n.startswith(banned) for n in names), banned
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in names)
    wheels = [n for n in names if n.endswith(".whl")]
    assert any("opencv_contrib_python_headless" in w for w in wheels) and any(
        "ifcopenshell" in w for w in wheels
    )
    assert not any("numpy" in w for w in wheels)  # Blender ships its own
    assert all(("linux" in w or w.endswith("-any.whl") or "manylinux" in w) for w in wheels), wheels
    assert not any("cp313" in w or "py313" in w for w in wheels)
    manifest = zipfile.ZipFile(built_zip).read("blender_manifest.toml").decode()
    assert 'platforms = ["linux-x64"]' in manifest


INSTALL_SCRIPT = r"""
import json, sys
import bpy, addon_utils

zip_path, out_dir = sys.argv[1], sys.argv[2]
bpy.ops.wm.read_factory_settings(use_empty=True)
handlers = {n: len(getattr(bpy.app.handlers, n)) for n in dir(bpy.app.handlers) if not n.startswith("_") and isinstance(getattr(bpy.app.handlers, n), list)}
def mpar_types():
    return sorted(n for n in dir(bpy.types) if n.startswith(("MPAR_", "Mpar")))
before = {"types": mpar_types(), "scene_prop": hasattr(bpy.types.Scene, "mpar"), "ops": dir(bpy.ops.mpar)}

res = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
module = "bl_ext.user_default.mpar"
enabled = module in bpy.context.preferences.addons
during = {"types": mpar_types(), "scene_prop": hasattr(bpy.types.Scene, "mpar"), "ops": sorted(dir(bpy.ops.mpar))}

sc = bpy.context.scene
calls = {}
def call(name, **kw):
    try:
        calls[name] = sorted(getattr(bpy.ops.mpar, name)(**kw))
    except RuntimeError as e:
        calls[name] = str(e).strip().splitlines()[0]
call("add_wall")
call("add_tag_grid")
sc.mpar.tag_id = 3
call("add_tag")  # id 3 exists: refused with one message
call("add_rig")
sc.cursor.location = (1.5, -2.5, 0.0)
call("add_observer")
call("export_scene", filepath=out_dir + "/scene.json")
call("print_tag_sheet", directory=out_dir)

import os, sysconfig
site = os.path.join(bpy.utils.user_resource("EXTENSIONS"), ".local", "lib", "python3.11", "site-packages")
wheels_installed = sorted(d for d in os.listdir(site) if d in ("bcf", "cv2", "ifcopenshell", "shapely", "xsdata")) if os.path.isdir(site) else []

try:  # the bundled BCF library works inside Blender
    import bcf.v2.bcfxml
    bcf.v2.bcfxml.BcfXml.create_new("check").save(out_dir + "/check.bcf")
    bcf_ok = os.path.getsize(out_dir + "/check.bcf") > 0
except Exception as e:
    bcf_ok = repr(e)

bpy.ops.preferences.addon_disable(module=module)
after = {"types": mpar_types(), "scene_prop": hasattr(bpy.types.Scene, "mpar"), "ops": dir(bpy.ops.mpar)}
handlers_after = {n: len(getattr(bpy.app.handlers, n)) for n in handlers}
print("RESULT " + json.dumps(dict(install=sorted(res), enabled=enabled, before=before, during=during, after=after,
      calls=calls, handlers_same=handlers == handlers_after, still_enabled=module in bpy.context.preferences.addons,
      wheels_installed=wheels_installed, bcf_ok=bcf_ok)))
"""


def test_install_enable_use_disable(built_zip, tmp_path):
    user = tmp_path / "blender_user"
    user.mkdir()
    out = tmp_path / "out"
    out.mkdir()
    r = run_bpy(INSTALL_SCRIPT, user, str(built_zip), str(out))
    assert r["install"] == ["FINISHED"] and r["enabled"]
    assert r["before"] == {"types": [], "scene_prop": False, "ops": []}
    assert r["during"]["scene_prop"]
    assert "MPAR_OT_add_wall" in r["during"]["types"] and "MPAR_PT_wall" in r["during"]["types"]
    assert {"add_wall", "simulate_rig", "preview_observer", "compute_silhouettes"} <= set(r["during"]["ops"])
    calls = r["calls"]
    for name in ("add_wall", "add_tag_grid", "add_rig", "add_observer", "export_scene", "print_tag_sheet"):
        assert calls[name] == ["FINISHED"], (name, calls[name])
    assert "tag id 3 is used twice" in calls["add_tag"]
    assert json.loads((out / "scene.json").read_text())["layout"]["tags"]
    assert (out / "tags.pdf").is_file()
    # Blender unpacked the bundled wheels
    assert r["wheels_installed"] == ["bcf", "cv2", "ifcopenshell", "shapely", "xsdata"]
    assert r["bcf_ok"] is True, r["bcf_ok"]
    # disabled: nothing left
    assert not r["still_enabled"]
    assert r["after"] == {"types": [], "scene_prop": False, "ops": []}
    assert r["handlers_same"]


def test_package_imports_without_bpy():
    """The extension entry must import where bpy is absent (only ``register`` needs Blender)."""
    code = (
        "import importlib.util, sys; sys.modules['bpy'] = None; "
        f"spec = importlib.util.spec_from_file_location('mpar_ext', {str(ROOT / '__init__.py')!r}, "
        f"submodule_search_locations=[{str(ROOT)!r}]); m = importlib.util.module_from_spec(spec); "
        "sys.modules['mpar_ext'] = m; spec.loader.exec_module(m); print(callable(m.register), callable(m.unregister))"
    )
    res = subprocess.run([PY, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0 and res.stdout.strip() == "True True", res.stderr
