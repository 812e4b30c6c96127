"""The projection scene read from Blender: what :mod:`mpar_addon.scene` stores in its JSON file.

:func:`scene_of` reads the open file's wall, tags, rig, observers and silhouette curves into a
``mpar_addon.scene.Scene``, :func:`scene_dict` gives its scene file dict (``Scene.to_dict``);
:func:`scene_from_blend` opens a .blend first (the worker's ``python run_projection.py
scene.blend``) or reads the one Blender already has open (``blender -b scene.blend --python
run_projection.py``).  Both return a plain dict in the scene file's layout, which
``mpar_addon.scene`` turns into a ``Scene`` (``scene_from_dict`` / ``load_scene``).
"""

from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from . import _core as core
from . import adapters
from . import blender_tools as tools
from . import conventions as cv


def scene_of(scene=None):
    """The ``mpar_addon.scene.Scene`` of ``scene`` (default: the context's).

    The rig object's pose is not part of it (the worker measures the pose; the simulator's
    ``sim`` options are ``SimRig`` keyword arguments).  Raises ``ConfigError``.
    """
    scene_mod = core.scene()
    scene = scene or bpy.context.scene
    wall_obj = adapters.the_wall(scene)
    wall = adapters.wall_frame(wall_obj)
    layout = adapters.tag_layout(scene, wall)
    rigs = tools.objects_with_role(scene, cv.ROLE_RIG)
    model = adapters.rig_model(adapters.the_rig(scene)) if rigs else core.rig.RigModel.default()
    overlay = adapters.overlay_from_curves(scene, wall, kinds=("orthographic",))
    observers = [
        scene_mod.Observer(o["name"], np.asarray(o["eye_mm"])) for o in adapters.observers(scene, wall)
    ]
    if rigs:
        adapters.rig_pose(rigs[0], wall)  # a rig behind the wall or turned away is an error here too
    ifc_path = _ifc_path(scene)
    surfaces = _surfaces(scene, scene_mod)
    return scene_mod.Scene(
        surfaces=surfaces,
        layout=layout,
        projector_size=model.projector.size,
        camera_intrinsics=model.camera,
        camera_gamma=2.2,
        rig=model,
        wall=wall,
        overlay=overlay,
        ifc={"path": ifc_path} if ifc_path else None,
        observers=observers,
        name=Path(bpy.data.filepath).stem if bpy.data.filepath else scene.name,
    )


def _surfaces(scene, scene_mod) -> list:
    """The scene's projection surfaces with their faces (``SceneSurface``); one the model cannot
    give a face for is kept as its GlobalId alone (the worker then says so, and draws nothing there)."""
    from . import surface_ops

    entries = surface_ops.surface_entries(scene)
    found, _notes = surface_ops.ifc_surfaces(scene, entries)
    by_name = {s.name: s for s in found}
    return [scene_mod.SceneSurface(e["name"], by_name.get(e["name"]), e["ifc_global_id"]) for e in entries]


def scene_dict(scene=None) -> dict:
    """The scene file dict (``mpar_addon.scene`` format, ``Scene.to_dict``) of :func:`scene_of`."""
    return scene_of(scene).to_dict()


def _ifc_path(scene) -> str:
    props = getattr(scene, "mpar", None)
    raw = props.ifc_path if props is not None else (scene.get("mpar") or {}).get("ifc_path", "")
    return bpy.path.abspath(raw) if raw else ""


def scene_from_blend(path: str | os.PathLike | None = None, scene_name: str | None = None) -> dict:
    """Open the .blend at ``path`` (unless it is already the open file) and return :func:`scene_dict`.

    ``path=None`` reads the file Blender has open.  A missing or unreadable file raises
    ``ConfigError`` with one line, before anything is changed.
    """
    if path is not None:
        p = Path(path).expanduser().resolve()
        if not p.is_file():
            raise core.ConfigError(f".blend file not found: {p}")
        if p.suffix.lower() != ".blend":
            raise core.ConfigError(f"not a .blend file: {p}")
        current = Path(bpy.data.filepath).resolve() if bpy.data.filepath else None
        if current != p:
            try:
                bpy.ops.wm.open_mainfile(filepath=str(p), load_ui=False)
            except RuntimeError as e:
                first = str(e).strip().splitlines()[0] if str(e).strip() else "unreadable"
                raise core.ConfigError(f"cannot open {p}: {first}") from None
    scene = bpy.data.scenes.get(scene_name) if scene_name else bpy.context.scene
    if scene is None:
        raise core.ConfigError(f"the .blend has no scene named {scene_name!r}")
    return scene_dict(scene)


def save_scene_file(data: dict, path: str | os.PathLike) -> Path:
    """Validate ``data`` through ``mpar_addon.scene`` and write it there atomically."""
    scene_mod = core.scene()
    path = Path(path)
    return scene_mod.save_scene(scene_mod.scene_from_dict(data, path.parent, where=str(path)), path)
