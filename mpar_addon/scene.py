"""The projection scene file: everything the worker needs to run a wall, as one JSON document.

Written by the Blender extension's "export scene" operator or by hand; read by
``run_projection.py``.  Paths inside are relative to the scene file's folder.  Format
(``"mpar_scene": 1``)::

    {
      "mpar_scene": 1,
      "name": "demo wall",
      "layout": {"family": "tag36h11", "tags": [{"id": 0, "size_mm": 120, "center_mm": [0, 0]}, ...]}
                or "layout_path": "demo_layout.json",
      "projector": {"width": 1920, "height": 1080},
      "camera": {"intrinsics": {"fx": .., "fy": .., "cx": .., "cy": .., "width": 1280, "height": 720},
                 "gamma": 2.2, "distortion": [k1, k2, p1, p2, k3]},   (optional; the distortion
                                                                  also from the rig's camera_distortion)
      "rig": {RigModel.to_dict()},                                (optional: the simulator's rig)
             with "projector_calibration": {ProjectorCalibration.to_dict()}  (optional: the
                 calibrated projector, from python -m mpar_addon.calibrate projector)
      "wall": {"origin_m": [..], "x_axis": [..], "normal": [..]}, (optional: where the wall is in the world)
      "overlay": {"primitives": [...]} or "overlay_path": "pipes_overlay.json",
      "ifc": {"path": "demo_wall.ifc", "wall_global_id": "...", ...},   (optional: BIM content)
      "observers": [{"name": "eye", "eye_mm": [x, y, z]}],
      "surfaces": [{"name": "side", "origin_mm": [..], "x_axis": [..], "normal": [..],
                    "polygon_mm": [[x, y], ...], "ifc_global_id": "...", "overlay": {...}}, ...]
                  (optional: more surfaces to project on, in the room frame = the wall's 3D frame;
                   without origin_mm/x_axis/normal a surface is on the main wall; with only
                   ifc_global_id its geometry comes from the IFC model, mpar_addon.bim.surfaces)
      "session": {SessionConfig fields},
      "sim": {"noise_sigma": 2.0, "blur_px": 0.7, ...}            (optional: simulator settings)
    }

Every problem is a :class:`~mpar_addon.errors.ConfigError` naming the file and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError, GeometryError, MparError
from .fileio import atomic_write_json, read_json
from .overlay import OVERLAY, Overlay, load_overlay, overlay_from_dict, overlay_to_dict
from .projector_calibration import ProjectorCalibration
from .rig import Intrinsics, RigModel, lens_distortion
from .schema import Anything, Bool, Int, List, Num, Obj, Rule, Str, check, nullable, rule_for_default
from .session import SessionConfig
from .surfaces import Surface
from .tags import MAX_WALL_MM, TagLayout
from .wall import WallFrame

FORMAT_VERSION = 1


@dataclass
class Observer:
    name: str
    eye_mm: np.ndarray  # (3,) wall mm, z > 0 in the room

    def to_dict(self) -> dict:
        return {"name": self.name, "eye_mm": np.asarray(self.eye_mm).tolist()}


@dataclass
class SceneSurface:
    """One entry of the scene's ``surfaces``: its geometry (``None`` while it only names an IFC
    element, until :func:`mpar_addon.bim.surfaces.resolve_scene_surfaces` reads it from the
    model) and its content (surface mm)."""

    name: str
    surface: Surface | None
    ifc_global_id: str | None = None
    overlay: Overlay = field(default_factory=Overlay)
    overlay_path: str | None = None

    def to_dict(self) -> dict:
        d: dict = self.surface.to_dict() if self.surface is not None else {"name": self.name}
        if self.ifc_global_id:
            d["ifc_global_id"] = self.ifc_global_id
        if self.overlay_path:
            d["overlay_path"] = self.overlay_path
        elif self.overlay.primitives:
            d["overlay"] = overlay_to_dict(self.overlay)
        return d


@dataclass
class Scene:
    layout: TagLayout
    projector_size: tuple[int, int] = (1920, 1080)
    camera_intrinsics: Intrinsics | None = None
    camera_gamma: float = 2.2
    camera_distortion: np.ndarray | None = None
    rig: RigModel | None = None
    projector_calibration: ProjectorCalibration | None = None
    wall: WallFrame | None = None
    overlay: Overlay = field(default_factory=Overlay)
    overlay_path: str | None = None
    ifc: dict | None = None
    observers: list[Observer] = field(default_factory=list)
    session: SessionConfig = field(default_factory=SessionConfig)
    sim: dict = field(default_factory=dict)
    name: str = ""
    base_dir: Path | None = None
    surfaces: list[SceneSurface] = field(default_factory=list)

    def session_config(self) -> SessionConfig:
        cfg = SessionConfig.from_dict(self.session.to_dict())
        cfg.camera_gamma = self.camera_gamma
        return cfg

    def to_dict(self) -> dict:
        d: dict = {"mpar_scene": FORMAT_VERSION, "name": self.name, "layout": self.layout.to_dict()}
        d["projector"] = {"width": int(self.projector_size[0]), "height": int(self.projector_size[1])}
        cam: dict = {"gamma": self.camera_gamma}
        if self.camera_intrinsics is not None:
            cam["intrinsics"] = self.camera_intrinsics.to_dict()
        if self.camera_distortion is not None:
            cam["distortion"] = [float(v) for v in self.camera_distortion]
        d["camera"] = cam
        if self.rig is not None:
            d["rig"] = self.rig.to_dict()
        if self.projector_calibration is not None:
            cal = self.projector_calibration
            if "rig" not in d:  # a rig block is needed to hold it: the calibrated rig itself
                d["rig"] = RigModel(cal.camera, cal.projector, cal.projector_from_camera3d).to_dict()
            d["rig"]["projector_calibration"] = cal.to_dict()
        if self.wall is not None:
            d["wall"] = self.wall.to_dict()
        if self.overlay_path:
            d["overlay_path"] = self.overlay_path
        else:
            d["overlay"] = overlay_to_dict(self.overlay)
        if self.ifc:
            d["ifc"] = dict(self.ifc)
        d["observers"] = [o.to_dict() for o in self.observers]
        d["session"] = self.session.to_dict()
        if self.sim:
            d["sim"] = dict(self.sim)
        if self.surfaces:
            d["surfaces"] = [s.to_dict() for s in self.surfaces]
        return d


# ---------------------------------------------------------------------------------------------
# The scene file's schema (mpar_addon.schema): every key, its type and its range

_SIZE_PX = Int(1, 16384)
_WALL_MM = Num(-MAX_WALL_MM, MAX_WALL_MM)
_POINT_MM = List(_WALL_MM, length=2)


def _field_of_view_ok(d: dict) -> str | None:
    # A focal length far beyond the image (1e308) sees nothing: the worker would run blank forever.
    for f, size in (("fx", "width"), ("fy", "height")):
        if f in d and size in d and d[f] > 60.0 * d[size]:
            return f"{f} {d[f]:g} px is more than 60 x the image {size} ({d[size]}): a field of view below 1 degree (unit mistake?)"
    return None


INTRINSICS = Obj(
    {
        "fx": Num(0, 1e6, lo_open=True),
        "fy": Num(0, 1e6, lo_open=True),
        "cx": Num(-16384, 32768),
        "cy": Num(-16384, 32768),
        "width": _SIZE_PX,
        "height": _SIZE_PX,
    },
    required=("fx", "fy", "cx", "cy", "width", "height"),
    extra=_field_of_view_ok,
)
DISTORTION = nullable(List(Num(-1e3, 1e3), min_len=4, max_len=14))
LAYOUT = Obj(
    {
        "family": Str(64),
        "tags": List(
            Obj(
                {
                    "id": Int(0, 1_000_000),
                    "size_mm": Num(0, MAX_WALL_MM, lo_open=True),
                    "center_mm": _POINT_MM,
                    "rotation_deg": Num(-3600, 3600),
                    "surface": Str(256),
                },
                required=("id", "size_mm", "center_mm"),
            ),
            max_len=10_000,
        ),
    },
    required=("tags",),
)
_VEC3 = List(Num(-1e9, 1e9), length=3)
RIG = Obj(
    {
        "camera": INTRINSICS,
        "projector": INTRINSICS,
        "projector_from_camera3d": List(List(Num(-1e9, 1e9), length=4), length=4),
        "camera_distortion": DISTORTION,
        "projector_calibration": nullable(
            Obj(
                {
                    "projector": INTRINSICS,
                    "projector_from_camera3d": List(List(Num(-1e9, 1e9), length=4), length=4),
                    "camera": INTRINSICS,
                    "rms_px": nullable(Num(0, 1e6)),
                    "std": Obj(
                        {k: Num(0, 1e9) for k in ("fx", "fy", "cx", "cy", "rotation_deg", "translation_mm")}
                    ),
                    "views": Int(0, 1_000_000),
                },
                required=("projector", "projector_from_camera3d", "camera"),
            )
        ),
    },
    required=("camera", "projector", "projector_from_camera3d"),
)
IFC = Obj(
    {
        "path": Str(4096, min_len=1),
        "wall_global_id": nullable(Str(256)),
        "wall_side": Str(8, choices=("auto", "-y", "+y")),
        "classes": nullable(List(Str(128), max_len=1000)),
        "systems": nullable(List(Str(256), max_len=1000)),
        "processes": Int(0, 256),
        "kernel": nullable(Str(64)),
        "cull_openings": Bool(),
        "window_mm": nullable(List(_WALL_MM, length=4)),
        "resolution_mm": Num(0, 10_000, lo_open=True),
        "max_depth_mm": nullable(Num(0, MAX_WALL_MM, lo_open=True)),
        "style": Anything(),  # BimStyle.from_dict checks its own fields
    },
    required=("path",),
)

# The sim block: the simulator's keyword arguments (read from its signature), with these ranges.
SIM_RANGES: dict[str, Rule] = {
    "noise_sigma": Num(0, 255),
    "blur_px": Num(0, 50),
    "gamma": Num(0.5, 4.0),
    "ambient": Num(0, 1),
    "projector_gain": Num(0, 10),
    "paper_albedo": Num(0, 1),
    "ink_albedo": Num(0, 1),
    "supersample": Int(1, 8),
    "camera_distortion": DISTORTION,
}
_SIM_NOT_OPTIONS = ("self", "layout", "rig", "seed")  # given by the worker, not by the file


def sim_rule() -> Obj:
    """The ``sim`` block's rule: the keys of the simulator's constructor
    (:class:`mpar_addon.sim.rig.SimRig`, by :func:`inspect.signature`), typed by their defaults."""
    import inspect

    from .sim.rig import SimRig

    params = inspect.signature(SimRig.__init__).parameters
    return Obj(
        {
            name: rule_for_default(p.default, SIM_RANGES, name)
            for name, p in params.items()
            if name not in _SIM_NOT_OPTIONS and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
        }
    )


class _Deferred(Rule):
    """A rule built when first used (the sim block's needs the simulator's module)."""

    def __init__(self, make) -> None:
        self._make = make
        self._rule: Rule | None = None

    def check(self, value, path: str) -> None:
        if self._rule is None:
            self._rule = self._make()
        self._rule.check(value, path)


class _Session(Rule):
    """The ``session`` block: checked by :meth:`SessionConfig.from_dict` (its fields, by type)."""

    def check(self, value, path: str) -> None:
        if value is not None:
            SessionConfig.from_dict(value)


def _surface_entry_ok(d: dict) -> str | None:
    frame = [k for k in ("origin_mm", "x_axis", "normal") if k in d]
    if frame and len(frame) != 3:
        missing = sorted({"origin_mm", "x_axis", "normal"} - set(frame))
        return f"a surface's frame needs origin_mm, x_axis and normal (missing {', '.join(missing)})"
    if frame and "polygon_mm" not in d:
        return "a surface with a frame needs its polygon_mm"
    if "polygon_mm" not in d and not d.get("ifc_global_id"):
        return "a surface needs polygon_mm (its outline) or ifc_global_id (its IFC element)"
    if "overlay" in d and "overlay_path" in d:
        return "give a surface's content as overlay or overlay_path, not both"
    return None


SURFACE = Obj(
    {
        "name": Str(256, min_len=1),
        "ifc_global_id": nullable(Str(256)),
        "origin_mm": List(_WALL_MM, length=3),
        "x_axis": _VEC3,
        "normal": _VEC3,
        "polygon_mm": List(_POINT_MM, min_len=3, max_len=100_000),
        "overlay": OVERLAY,
        "overlay_path": Str(4096, min_len=1),
    },
    required=("name",),
    extra=_surface_entry_ok,
)


SCENE = Obj(
    {
        "mpar_scene": Int(1, 1),
        "name": Str(256),
        "layout": LAYOUT,
        "layout_path": Str(4096, min_len=1),
        "projector": Obj({"width": _SIZE_PX, "height": _SIZE_PX}, required=("width", "height")),
        "camera": Obj({"intrinsics": nullable(INTRINSICS), "gamma": Num(0.5, 4.0), "distortion": DISTORTION}),
        "rig": nullable(RIG),
        "wall": nullable(
            Obj(
                {"origin_m": _VEC3, "x_axis": _VEC3, "normal": _VEC3},
                required=("origin_m", "x_axis", "normal"),
            )
        ),
        "overlay": OVERLAY,
        "overlay_path": nullable(Str(4096, min_len=1)),
        "ifc": nullable(IFC),
        "observers": nullable(
            List(
                Obj({"name": Str(256), "eye_mm": List(_WALL_MM, length=3)}, required=("eye_mm",)),
                max_len=1000,
            )
        ),
        "session": _Session(),
        "sim": nullable(_Deferred(sim_rule)),
        "surfaces": nullable(List(SURFACE, max_len=254)),
    },
    required=("mpar_scene",),
)


def _need(d: dict, key: str, where: str):
    if key not in d:
        raise ConfigError(f"{where}: missing {key!r}")
    return d[key]


def scene_from_dict(data, base_dir: Path | None = None, where: str = "scene") -> Scene:
    """Build a :class:`Scene` from its JSON form; relative paths resolve against ``base_dir``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: the scene must be a JSON object")
    version = data.get("mpar_scene")
    if version != FORMAT_VERSION:
        raise ConfigError(
            f'{where}: not an MPAR scene (expected "mpar_scene": {FORMAT_VERSION}, got {version!r})'
        )
    try:
        check(data, SCENE)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    base = base_dir or Path(".")

    def resolve(p: str) -> Path:
        q = Path(p)
        return q if q.is_absolute() else base / q

    try:
        if "layout" in data:
            layout = TagLayout.from_dict(data["layout"])
        elif "layout_path" in data:
            layout_file = resolve(data["layout_path"])
            layout_data = read_json(layout_file, "tag layout file")
            try:
                check(layout_data, LAYOUT)
            except ConfigError as e:
                raise ConfigError(f"tag layout file {layout_file}: {e}") from None
            layout = TagLayout.from_dict(layout_data)
        else:
            raise ConfigError("missing 'layout' (or 'layout_path')")
        proj = data.get("projector", {"width": 1920, "height": 1080})
        try:
            size = (int(_need(proj, "width", "projector")), int(_need(proj, "height", "projector")))
        except (TypeError, ValueError):
            raise ConfigError("projector width/height must be integers") from None
        if size[0] <= 0 or size[1] <= 0 or size[0] > 16384 or size[1] > 16384:
            raise ConfigError(f"projector size {size[0]}x{size[1]} is out of range")
        cam = data.get("camera") or {}
        intr = Intrinsics.from_dict(cam["intrinsics"]) if cam.get("intrinsics") else None
        gamma = float(cam.get("gamma", 2.2))
        if not (math.isfinite(gamma) and 0.5 <= gamma <= 4.0):
            raise ConfigError(f"camera gamma {gamma} is out of range (0.5..4)")
        rig = RigModel.from_dict(data["rig"]) if data.get("rig") else None
        cal_raw = (data.get("rig") or {}).get("projector_calibration")
        projector_calibration = ProjectorCalibration.from_dict(cal_raw) if cal_raw else None
        # the calibration (python -m mpar_addon.calibrate) saves the rig's camera_distortion
        dist_raw = cam.get("distortion", (data.get("rig") or {}).get("camera_distortion"))
        distortion = lens_distortion(dist_raw)
        wall = WallFrame.from_dict(data["wall"]) if data.get("wall") else None
        overlay_path = data.get("overlay_path")
        if overlay_path:
            overlay = load_overlay(resolve(overlay_path))
        else:
            overlay = overlay_from_dict(data.get("overlay", {"primitives": []}), base)
        observers = []
        for i, o in enumerate(data.get("observers", []) or []):
            eye = np.asarray(_need(o, "eye_mm", f"observer {i}"), dtype=np.float64)
            if eye.shape != (3,) or not np.all(np.isfinite(eye)):
                raise ConfigError(f"observer {i}: eye_mm must be 3 finite numbers")
            observers.append(Observer(str(o.get("name", f"observer {i}")), eye))
        session = SessionConfig.from_dict(data.get("session"))
        sim = data.get("sim") or {}
        if not isinstance(sim, dict):
            raise ConfigError("'sim' must be an object")
        ifc = data.get("ifc")
        if ifc is not None:
            if not isinstance(ifc, dict) or "path" not in ifc:
                raise ConfigError("'ifc' must be an object with a 'path'")
            ifc = dict(ifc)
            ifc["path"] = str(resolve(ifc["path"]))
        surfaces = _surfaces_from(data.get("surfaces") or [], layout, resolve, base)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    except MparError as e:
        raise ConfigError(f"{where}: {e}") from None
    except (TypeError, ValueError, KeyError, AttributeError) as e:
        raise ConfigError(f"{where}: malformed value ({type(e).__name__}: {e})") from None
    return Scene(
        layout=layout,
        projector_size=size,
        camera_intrinsics=intr,
        camera_gamma=gamma,
        camera_distortion=distortion,
        rig=rig,
        projector_calibration=projector_calibration,
        wall=wall,
        overlay=overlay,
        overlay_path=overlay_path,
        ifc=ifc,
        observers=observers,
        session=session,
        sim=sim,
        name=str(data.get("name", "")),
        base_dir=base,
        surfaces=surfaces,
    )


def _surfaces_from(entries: list, layout: TagLayout, resolve, base: Path) -> list[SceneSurface]:
    """The scene's surface list, checked: unique names, valid polygons, every tag's surface listed."""
    out: list[SceneSurface] = []
    for d in entries:
        name = d["name"]
        if any(s.name == name for s in out):
            raise ConfigError(f"surface {name!r} is listed twice")
        try:
            surface = Surface.from_dict(d) if "polygon_mm" in d else None
        except GeometryError as e:
            raise ConfigError(str(e)) from None
        where = f"surface {name!r}"
        if d.get("overlay_path"):
            overlay = load_overlay(resolve(d["overlay_path"]))
        else:
            try:
                overlay = overlay_from_dict(d.get("overlay", {"primitives": []}), base)
            except ConfigError as e:
                raise ConfigError(f"{where}: {e}") from None
        out.append(SceneSurface(name, surface, d.get("ifc_global_id"), overlay, d.get("overlay_path")))
    names = {s.name for s in out}
    for t in layout.tags:
        if t.surface and t.surface not in names:
            known = ", ".join(sorted(names)) or "none"
            raise ConfigError(
                f"tag {t.id} lies on surface {t.surface!r}, which the scene's surfaces do not list (listed: {known})"
            )
    return out


def load_scene(path: str | Path) -> Scene:
    """Read a scene file.  Raises :class:`ConfigError` with the file's name on any problem."""
    path = Path(path)
    data = read_json(path, "scene file")
    return scene_from_dict(data, path.parent, where=str(path))


def save_scene(scene: Scene, path: str | Path) -> Path:
    """Write atomically (temporary file + rename)."""
    return atomic_write_json(path, scene.to_dict())
