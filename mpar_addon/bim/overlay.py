"""BIM silhouettes styled as an :class:`mpar_addon.overlay.Overlay` for the projection session.

:class:`BimOverlayProvider` implements the session's ``OverlayProvider`` protocol:
``overlay_for(eye_mm)`` returns the overlay for an observer at ``eye_mm`` (wall mm, see
:mod:`mpar_addon.bim.silhouettes`), or the observer-independent one when ``eye_mm`` is ``None``.
Its :meth:`BimOverlayProvider.draw_live` is the fast path that draws the outlines straight into
projector pixels for a moving eye (for sessions that redraw at camera rate).

Styling (:class:`BimStyle`)
    * colour by system (default) or by IFC class/kind; a system's colour follows its predefined
      type where there is a convention (cold water blue, heating orange, ventilation green,
      electrical yellow ...); a second system of the same type gets a lighter shade;
    * depth: elements whose nearest point is within ``near_depth_mm`` of the face get a solid
      outline (the ones a drill meets first), deeper ones a dashed one; the fill gets dimmer with
      depth;
    * labels: name, nominal size and nearest depth (``P-CW-1 DN25 213mm``), for the
      ``max_labels`` nearest elements;
    * a legend: one swatch per colour group and the line-style key, placed right of the wall
      (outside the tag area) unless ``legend_origin_mm`` says otherwise.

Colours are BGR tuples in memory and ``#rrggbb`` in files, as everywhere in MPAR.  Projector
content is light on black: dark fills cost little light and keep the wall readable.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, GeometryError
from ..overlay import Overlay, Polygon, Polyline, Text, parse_color
from .model import ElementInfo
from .outline_renderer import OutlineRenderer
from .projection import check_eye
from .silhouettes import SilhouetteSet, silhouettes
from .wall_scene import WallScene

__all__ = [
    "BimStyle",
    "BimOverlayProvider",
    "assign_colors",
    "style_overlay",
    "legend_entries",
    "default_eye_mm",
    "provider_from_scene",
    "preview_bounds_mm",
    "render_preview",
]

#: Conventional colours by IfcDistributionSystem predefined type (RGB hex).
SYSTEM_TYPE_COLORS: dict[str, str] = {
    "DOMESTICCOLDWATER": "#2f9bff",
    "WATERSUPPLY": "#2f9bff",
    "DOMESTICHOTWATER": "#ff3b3b",
    "HEATING": "#ff8c1a",
    "CHILLEDWATER": "#29e0e0",
    "VENTILATION": "#4cff6a",
    "AIRCONDITIONING": "#4cff6a",
    "EXHAUST": "#a6ff4c",
    "ELECTRICAL": "#ffe14d",
    "POWERGENERATION": "#ffe14d",
    "LIGHTING": "#fff27a",
    "COMMUNICATION": "#c27aff",
    "DATA": "#c27aff",
    "DRAINAGE": "#c8925a",
    "SEWAGE": "#c8925a",
    "STORMWATER": "#c8925a",
    "GAS": "#ff66cc",
    "FIREPROTECTION": "#ff2020",
    "SPRINKLER": "#ff2020",
}
#: Colours by element kind (used when colouring by class, and for elements in no system).
KIND_COLORS: dict[str, str] = {
    "pipe": "#2f9bff",
    "duct": "#4cff6a",
    "conduit": "#ffe14d",
    "cable carrier": "#ffd24d",
    "cable": "#fff27a",
    "terminal": "#ff66cc",
    "proxy": "#b0b0b0",
    "other": "#e0e0e0",
}
_PALETTE = ["#2f9bff", "#ff8c1a", "#4cff6a", "#ffe14d", "#ff66cc", "#29e0e0", "#c27aff", "#ff3b3b", "#c8925a"]
NO_SYSTEM = "(no system)"


@dataclass
class BimStyle:
    """How BIM outlines look on the wall.  Lengths in wall mm.

    ``color_by``: ``"system"`` or ``"class"``.  ``colors``: overrides, group label -> ``#rrggbb``
    (a system name, or an IFC class / kind when colouring by class).
    """

    color_by: str = "system"
    colors: dict[str, str] = field(default_factory=dict)
    line_width_mm: float = 4.0
    near_depth_mm: float = 100.0
    fill: bool = True
    fill_near: float = 0.45
    fill_deep: float = 0.2
    labels: bool = True
    label_height_mm: float = 28.0
    label_depth: bool = True
    max_labels: int = 40
    legend: bool = True
    legend_origin_mm: tuple[float, float] | None = None
    legend_height_mm: float = 40.0

    def __post_init__(self):
        if self.color_by not in ("system", "class"):
            raise ConfigError(f"color_by must be 'system' or 'class', got {self.color_by!r}")
        for v in self.colors.values():
            parse_color(v)  # raises ConfigError naming the bad one
        if not (self.line_width_mm > 0 and self.label_height_mm > 0 and self.near_depth_mm >= 0):
            raise ConfigError("line_width_mm and label_height_mm must be positive, near_depth_mm >= 0")

    @classmethod
    def from_dict(cls, d: dict) -> BimStyle:
        if not isinstance(d, dict):
            raise ConfigError("BIM style must be an object")
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown BIM style keys: {', '.join(sorted(unknown))}")
        d = dict(d)
        if d.get("legend_origin_mm") is not None:
            d["legend_origin_mm"] = tuple(float(v) for v in d["legend_origin_mm"])
        return cls(**d)


def _group_of(info: ElementInfo, style: BimStyle) -> str:
    if style.color_by == "system":
        return info.system_label or NO_SYSTEM
    return info.ifc_class if info.kind == "other" else f"{info.kind} ({info.ifc_class})"


def _lighter(hex_color: str, amount: float) -> str:
    b, g, r = parse_color(hex_color)
    mix = [int(round(c + (255 - c) * amount)) for c in (r, g, b)]
    return "#{:02x}{:02x}{:02x}".format(*mix)


def assign_colors(infos: Sequence[ElementInfo], style: BimStyle) -> tuple[list[str], dict[str, str]]:
    """Colour group of each element and the colour (``#rrggbb``) of each group.

    Deterministic: groups are coloured in sorted order, by convention where one exists.
    """
    groups = [_group_of(i, style) for i in infos]
    first: dict[str, ElementInfo] = {}
    for g, info in zip(groups, infos, strict=True):
        first.setdefault(g, info)
    colors: dict[str, str] = {}
    used: dict[str, int] = {}
    pal = 0
    for g in sorted(first):
        info = first[g]
        if g in style.colors:
            colors[g] = style.colors[g]
            continue
        base = None
        if style.color_by == "system" and g != NO_SYSTEM and info.systems:
            base = SYSTEM_TYPE_COLORS.get((info.systems[0].predefined_type or "").upper())
        elif style.color_by == "class" or g == NO_SYSTEM:
            base = KIND_COLORS.get(info.kind)
        if base is None:
            base = _PALETTE[pal % len(_PALETTE)]
            pal += 1
        n = used.get(base, 0)
        used[base] = n + 1
        colors[g] = base if n == 0 else _lighter(base, min(0.7, 0.35 * n))
    return groups, colors


def _scale(bgr: tuple[int, int, int], k: float) -> tuple[int, int, int]:
    return tuple(int(round(c * k)) for c in bgr)  # type: ignore[return-value]


def _label_text(info: ElementInfo, depth_min_mm: float, depth_max_mm: float, style: BimStyle) -> str:
    parts = [info.name or info.type_name or info.ifc_class]
    size = info.nominal_size_label()
    if size:
        parts.append(size)
    if style.label_depth:
        if depth_min_mm >= 0:
            parts.append(f"{depth_min_mm + 0.0:.0f}mm")  # + 0.0: no "-0mm"
        else:
            parts.append("at face" if depth_max_mm > 0 else "in room")
    # OpenCV's Hershey fonts draw ASCII only
    return " ".join(parts).encode("ascii", "replace").decode("ascii")


def text_box_mm(anchor: np.ndarray, text: str, height: float) -> np.ndarray:
    """``[x0, y0, x1, y1]`` wall mm covered by a Hershey-simplex label (baseline at ``anchor``)."""
    w = 0.62 * height * len(text)
    return np.array([anchor[0], anchor[1] - 0.3 * height, anchor[0] + w, anchor[1] + 1.1 * height])


def _overlap_area(box: np.ndarray, boxes: np.ndarray) -> float:
    """Total area where ``box`` ``[x0, y0, x1, y1]`` overlaps the rows of ``boxes`` ``(N, 4)``."""
    if not len(boxes):
        return 0.0
    dx = np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0])
    dy = np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1])
    return float((np.clip(dx, 0.0, None) * np.clip(dy, 0.0, None)).sum())


def legend_entries(infos: Sequence[ElementInfo], style: BimStyle) -> list[tuple[str, str]]:
    """``[(group label, #rrggbb), ...]`` in legend order (sorted)."""
    groups, colors = assign_colors(infos, style)
    return [(g, colors[g]) for g in sorted(set(groups))]


def style_overlay(
    sil: SilhouetteSet,
    infos: Sequence[ElementInfo],
    style: BimStyle | None = None,
    name: str = "bim",
    note: str | None = None,
) -> Overlay:
    """Turn silhouettes into overlay primitives: fills, outlines, labels and a legend.

    ``infos``: all elements of the scene (the colour assignment uses them all, so colours do not
    change when an element drops out of view).
    """
    style = style or BimStyle()
    groups, colors = assign_colors(infos, style)
    bgr = {g: parse_color(c) for g, c in colors.items()}
    fills, lines, texts = [], [], []
    boxes: list[np.ndarray] = []
    outline_boxes = np.array([o.bounds_mm().reshape(-1) for o in sil.outlines]).reshape(-1, 4)
    # labels for the nearest elements only (a busy model would be unreadable otherwise)
    labelled = {id(o) for o in sorted(sil.outlines, key=lambda o: o.depth_min_mm)[: max(0, style.max_labels)]}
    # deep first, so nearer elements are drawn over deeper ones
    for o in sorted(sil.outlines, key=lambda o: -o.depth_min_mm):
        g = groups[o.index]
        color = bgr[g]
        near = o.depth_min_mm <= style.near_depth_mm
        layer = f"bim/{o.info.global_id}"
        if style.fill:
            k = style.fill_near if near else style.fill_deep
            for p in o.polygons_mm:
                fills.append(Polygon(p, _scale(color, k), None, 0.0, layer))
            for h in o.holes_mm:
                fills.append(Polygon(h, (0, 0, 0), None, 0.0, layer))
        for p in list(o.polygons_mm) + list(o.holes_mm):
            lines.append(Polyline(p, color, style.line_width_mm, closed=True, dashed=not near, layer=layer))
        if style.labels and id(o) in labelled:
            text = _label_text(o.info, o.depth_min_mm, o.depth_max_mm, style)
            lo, hi = o.bounds_mm()
            hgt = style.label_height_mm
            width = 0.62 * hgt * len(text)
            mid = 0.5 * (lo[1] + hi[1]) - 0.4 * hgt
            candidates = [
                np.array([lo[0], hi[1] + 0.5 * hgt]),  # above, left end
                np.array([lo[0], lo[1] - 1.4 * hgt]),  # below, left end
                np.array([lo[0] - width - 0.5 * hgt, mid]),  # left of it
                np.array([hi[0] + 0.5 * hgt, mid]),  # right of it
                np.array([hi[0] - width, hi[1] + 0.5 * hgt]),  # above, right end
                np.array([hi[0] - width, lo[1] - 1.4 * hgt]),  # below, right end
                np.array([lo[0], hi[1] + 1.8 * hgt]),  # a line higher
                np.array([lo[0], lo[1] - 2.7 * hgt]),  # a line lower
            ]
            # least overlap with labels placed so far and with other elements' outlines
            placed = np.array(boxes).reshape(-1, 4)
            best = min(
                candidates,
                key=lambda c: (
                    4.0 * _overlap_area(text_box_mm(c, text, hgt), placed)
                    + _overlap_area(text_box_mm(c, text, hgt), outline_boxes)
                ),
            )
            boxes.append(text_box_mm(best, text, hgt))
            texts.append(Text(text, best, hgt, color, f"bim/label/{o.info.global_id}"))
    prims = fills + lines + texts
    if style.legend:
        prims += _legend(sil, groups, colors, style, note)
    return Overlay(prims, name)


def _legend(sil: SilhouetteSet, groups, colors, style: BimStyle, note: str | None) -> list:
    h = style.legend_height_mm
    if style.legend_origin_mm is not None:
        x0, y = style.legend_origin_mm
    else:
        if sil.window_mm is not None:
            x0, y = sil.window_mm[2] + 1.5 * h, sil.window_mm[3]
        else:
            allp = [p for o in sil.outlines for p in o.polygons_mm]
            if allp:
                pts = np.vstack(allp)
                x0, y = pts[:, 0].max() + 1.5 * h, pts[:, 1].max()
            else:
                x0, y = 0.0, 0.0
    white = (255, 255, 255)
    out: list = []
    y -= h
    title = "BIM behind the wall: " + ("orthographic" if sil.mode == "orthographic" else "observer view")
    out.append(Text(title, np.array([x0, y]), h, white, "bim/legend"))
    if sil.eye_mm is not None:
        y -= 1.3 * h
        e = sil.eye_mm
        out.append(
            Text(
                f"eye at ({e[0]:.0f}, {e[1]:.0f}, {e[2]:.0f}) mm",
                np.array([x0, y]),
                0.8 * h,
                white,
                "bim/legend",
            )
        )
    if note:
        y -= 1.3 * h
        out.append(Text(note, np.array([x0, y]), 0.8 * h, (80, 80, 255), "bim/legend"))
    for g in sorted(set(groups)):
        y -= 1.5 * h
        c = parse_color(colors[g])
        sw = np.array([[x0, y], [x0 + 1.5 * h, y], [x0 + 1.5 * h, y + 0.8 * h], [x0, y + 0.8 * h]])
        out.append(Polygon(sw, c, None, 0.0, "bim/legend"))
        label = g.encode("ascii", "replace").decode("ascii")
        out.append(Text(label, np.array([x0 + 2.0 * h, y]), 0.8 * h, c, "bim/legend"))
    for dashed, text in (
        (False, f"solid: nearest point <= {style.near_depth_mm:.0f} mm deep"),
        (True, f"dashed: deeper than {style.near_depth_mm:.0f} mm"),
    ):
        y -= 1.5 * h
        line = np.array([[x0, y + 0.4 * h], [x0 + 1.5 * h, y + 0.4 * h]])
        out.append(Polyline(line, white, style.line_width_mm, False, dashed, "bim/legend"))
        out.append(Text(text, np.array([x0 + 2.0 * h, y]), 0.8 * h, white, "bim/legend"))
    return out


class BimOverlayProvider:
    """The session's ``OverlayProvider`` for a BIM scene (``overlay_for(eye_mm) -> Overlay``).

    Args:
        scene: the model's meshes in the wall frame (:meth:`WallScene.build`).
        style: :class:`BimStyle`.
        resolution_mm: raster cell of non-convex outlines.
        eye_quantum_mm: eye positions are rounded to this before computing, so a jittering eye
            tracker does not recompute for sub-millimetre moves; the last result is cached.
        max_depth_mm: leave out elements deeper than this (``None``: all behind the face).
        base: other content drawn first under the BIM overlay (e.g. the scene's own overlay).
    """

    def __init__(
        self,
        scene: WallScene,
        style: BimStyle | None = None,
        resolution_mm: float = 2.0,
        eye_quantum_mm: float = 5.0,
        max_depth_mm: float | None = None,
        base: Overlay | None = None,
    ):
        self.scene = scene
        self.base = base if base is not None and base.primitives else None
        self.style = style or BimStyle()
        self.resolution_mm = float(resolution_mm)
        self.eye_quantum_mm = float(eye_quantum_mm)
        self.max_depth_mm = max_depth_mm
        self.groups, self.colors = assign_colors(scene.infos, self.style)
        self._ortho: Overlay | None = None
        self._ortho_sil: SilhouetteSet | None = None
        self._last_key: tuple | None = None
        self._last: Overlay | None = None
        self._last_sil: SilhouetteSet | None = None
        self._renderer: OutlineRenderer | None = None
        self.note: str | None = None

    # -- the OverlayProvider protocol -------------------------------------------------------

    def overlay_for(self, eye_mm: np.ndarray | None) -> Overlay:
        """Overlay for an observer at ``eye_mm`` (wall mm), or orthographic for ``None``.

        An eye on or behind the wall plane cannot see through the wall: the orthographic
        overlay is returned with a note in its legend (and in :attr:`note`) instead of an error,
        so a live session keeps projecting.
        """
        self.note = None
        if eye_mm is None:
            return self._orthographic()
        try:
            eye = check_eye(eye_mm)
        except GeometryError as e:
            self.note = f"observer view off: {e}"
            return self._orthographic(note="eye not in front of the wall: orthographic view")
        q = self.eye_quantum_mm
        key = tuple(float(np.round(v / q) * q) for v in eye) if q > 0 else tuple(eye)
        if key != self._last_key:
            sil = self.silhouettes_for(np.array(key))
            self._last = self._with_base(
                style_overlay(sil, self.scene.infos, self.style, name="bim observer")
            )
            self._last_sil = sil
            self._last_key = key
        return self._last  # type: ignore[return-value]

    def _with_base(self, overlay: Overlay) -> Overlay:
        if self.base is None:
            return overlay
        return Overlay(self.base.primitives + overlay.primitives, overlay.name)

    # -- the rest ----------------------------------------------------------------------------

    def silhouettes_for(self, eye_mm: np.ndarray | None) -> SilhouetteSet:
        if eye_mm is None:
            if self._ortho_sil is None:
                self._ortho_sil = silhouettes(
                    self.scene, None, self.resolution_mm, max_depth_mm=self.max_depth_mm
                )
            return self._ortho_sil
        return silhouettes(self.scene, eye_mm, self.resolution_mm, max_depth_mm=self.max_depth_mm)

    def _orthographic(self, note: str | None = None) -> Overlay:
        if note is not None:
            return self._with_base(
                style_overlay(
                    self.silhouettes_for(None), self.scene.infos, self.style, "bim orthographic", note
                )
            )
        if self._ortho is None:
            self._ortho = self._with_base(
                style_overlay(self.silhouettes_for(None), self.scene.infos, self.style, "bim orthographic")
            )
        return self._ortho

    def legend(self) -> list[tuple[str, str]]:
        """``[(group label, #rrggbb), ...]`` for a UI."""
        return [(g, self.colors[g]) for g in sorted(set(self.groups))]

    @property
    def renderer(self) -> OutlineRenderer:
        if self._renderer is None:
            mask = self.scene.depth_max_mm > 0
            if self.max_depth_mm is not None:
                mask &= self.scene.depth_min_mm <= self.max_depth_mm
            cols = [parse_color(self.colors[g]) for g in self.groups]
            self._renderer = OutlineRenderer(self.scene, cols, mask)
        return self._renderer

    def draw_live(
        self,
        canvas: np.ndarray,
        projector_from_wall: np.ndarray,
        eye_mm: np.ndarray | None = None,
        thickness_px: int = 2,
    ) -> np.ndarray:
        """Fast path: draw the outlines for ``eye_mm`` straight into projector pixels.

        For a moving eye at camera rate (the styled :meth:`overlay_for` recomputes the polygon
        outlines, labels and legend and suits eye updates of a few per second).  An eye that is
        not in front of the wall draws the orthographic outlines.
        """
        if eye_mm is not None:
            try:
                check_eye(eye_mm)
            except GeometryError:
                eye_mm = None
        return self.renderer.draw(canvas, projector_from_wall, eye_mm, thickness_px)


_SCENE_IFC_KEYS = {
    "path",
    "wall_global_id",
    "wall_side",
    "classes",
    "systems",
    "processes",
    "kernel",
    "cull_openings",
    "window_mm",
    "resolution_mm",
    "max_depth_mm",
    "style",
}


def provider_from_scene(scene) -> BimOverlayProvider:
    """The BIM overlay of a projection scene (``mpar_addon.scene.Scene``) that names an IFC model.

    ``scene.ifc`` (the scene file's ``"ifc"`` object)::

        {"path": "demo_wall.ifc",            the model (resolved against the scene file)
         "wall_global_id": "...",            the IfcWall to project on (GlobalId or name)
         "wall_side": "auto" | "-y" | "+y",  its room side (default auto)
         "classes": [...], "systems": [...], the selection (default: flow elements and proxies)
         "processes": 2, "kernel": null,     geometry extraction (and "cull_openings": true,
                                             see ifc_model.load_model)
         "window_mm": [x0, y0, x1, y1],      the wall area to keep (default: the wall's face)
         "resolution_mm": 2.0, "max_depth_mm": null,
         "style": {BimStyle fields}}

    The wall: ``wall_global_id``, else the scene's own ``wall`` frame, else the file's only
    ``IfcWall``, else a plane in front of the model.  The scene's overlay is drawn under the
    BIM content.  Raises :class:`~mpar_addon.errors.ConfigError` for a malformed ``"ifc"``
    object and :class:`~mpar_addon.errors.IfcError` for the model.
    """
    from .model import load_model
    from .wall_face import auto_wall_frame, wall_face

    cfg = getattr(scene, "ifc", None)
    if not isinstance(cfg, dict) or "path" not in cfg:
        raise ConfigError("scene 'ifc' must be an object with a 'path'")
    unknown = set(cfg) - _SCENE_IFC_KEYS
    if unknown:
        raise ConfigError(f"scene 'ifc': unknown keys {', '.join(sorted(unknown))}")
    try:
        style = BimStyle.from_dict(cfg.get("style") or {})
        window = tuple(float(v) for v in cfg["window_mm"]) if cfg.get("window_mm") is not None else None
        resolution = float(cfg.get("resolution_mm", 2.0))
        max_depth = None if cfg.get("max_depth_mm") is None else float(cfg["max_depth_mm"])
        processes = int(cfg.get("processes", 2))
    except (TypeError, ValueError) as e:
        raise ConfigError(f"scene 'ifc': {e}") from None
    model = load_model(
        cfg["path"],
        classes=cfg.get("classes"),
        systems=cfg.get("systems"),
        processes=processes,
        kernel=cfg.get("kernel"),
        cull_openings=bool(cfg.get("cull_openings", True)),
    )
    walls = model.file.by_type("IfcWall") if model.file is not None else []
    if cfg.get("wall_global_id"):
        ws = WallScene.build(
            model, wall_face(model, str(cfg["wall_global_id"]), cfg.get("wall_side", "auto")), window
        )
    elif getattr(scene, "wall", None) is not None:
        ws = WallScene.build(model, scene.wall, window)
        if ws.window_mm is None:
            ws.window_mm = ws.extent_mm(ws.depth_max_mm > 0)
    elif len(walls) == 1:
        ws = WallScene.build(model, wall_face(model, walls[0].GlobalId, cfg.get("wall_side", "auto")), window)
    else:
        frame, auto_window = auto_wall_frame(model)
        ws = WallScene.build(model, frame, window or auto_window)
    return BimOverlayProvider(
        ws, style, resolution, max_depth_mm=max_depth, base=getattr(scene, "overlay", None)
    )


def default_eye_mm(window_mm: tuple[float, float, float, float], distance_mm: float = 1500.0) -> np.ndarray:
    """An observer ``distance_mm`` in front of the window, left of its centre, at eye height.

    Eye height is 1600 mm when the window spans it (a wall measured from the floor), else the
    window's middle.
    """
    x0, y0, x1, y1 = (float(v) for v in window_mm)
    eye_y = 1600.0 if y0 <= 1600.0 <= y1 else 0.5 * (y0 + y1)
    return np.array([x0 + 0.3 * (x1 - x0), eye_y, float(distance_mm)])


def preview_bounds_mm(
    overlays: Sequence[Overlay],
    window_mm: tuple[float, float, float, float] | None,
    layout=None,
    eye_mm: np.ndarray | None = None,
    margin_mm: float = 150.0,
) -> np.ndarray:
    """``[[x0, y0], [x1, y1]]`` wall mm framing the overlays (labels included), wall, tags, eye."""
    boxes = []
    for overlay in overlays:
        b = overlay.bounds_mm()
        if b is not None:
            boxes.append(b)
        for p in overlay.primitives:
            if isinstance(p, Text):
                boxes.append(text_box_mm(p.anchor_mm, p.text, p.height_mm).reshape(2, 2))
    if window_mm is not None:
        boxes.append(np.array([[window_mm[0], window_mm[1]], [window_mm[2], window_mm[3]]]))
    if layout is not None and layout.tags:
        c = layout.all_corners_mm()
        boxes.append(np.array([c.min(axis=0), c.max(axis=0)]))
    if eye_mm is not None:
        boxes.append(np.array([eye_mm[:2], eye_mm[:2]]))
    if not boxes:
        boxes.append(np.array([[0.0, 0.0], [1000.0, 1000.0]]))
    allb = np.vstack(boxes)
    return np.array([allb.min(axis=0) - margin_mm, allb.max(axis=0) + margin_mm])


def render_preview(
    overlay: Overlay,
    window_mm: tuple[float, float, float, float] | None,
    layout=None,
    eye_mm: np.ndarray | None = None,
    max_width_px: int = 1600,
    title: str | None = None,
    bounds_mm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A front view of the wall with the overlay, tags and eye marker: ``(BGR image, image_from_wall)``.

    The wall face (``window_mm``) is dark grey, tags (a :class:`mpar_addon.tags.TagLayout`) are
    drawn as printed, the observer's foot point on the wall is marked.  This is what a
    projector perpendicular to the wall would show; for checking and documentation.
    ``bounds_mm`` (from :func:`preview_bounds_mm`) fixes the framing, so that several previews
    line up pixel for pixel.
    """
    import cv2

    from ..overlay import Raster, draw_overlay
    from ..tags import tag_image

    if bounds_mm is None:
        bounds_mm = preview_bounds_mm([overlay], window_mm, layout, eye_mm)
    lo, hi = np.asarray(bounds_mm, dtype=np.float64)
    size = hi - lo
    s = max_width_px / size[0]
    width = int(math.ceil(size[0] * s))
    height = int(math.ceil(size[1] * s))
    if height > 2 * max_width_px:
        s *= 2 * max_width_px / height
        width, height = int(math.ceil(size[0] * s)), int(math.ceil(size[1] * s))
    # wall mm (y up) -> image px (y down)
    image_from_wall = np.array([[s, 0.0, -s * lo[0]], [0.0, -s, s * hi[1]], [0.0, 0.0, 1.0]])
    canvas = np.zeros((height, width, 3), np.uint8)
    base = []
    if window_mm is not None:
        x0, y0, x1, y1 = window_mm
        rect = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)
        base.append(Polygon(rect, (48, 48, 48), (110, 110, 110), 3.0 / s, "preview/wall"))
    if layout is not None:
        for t in layout.tags:
            img = tag_image(t.id, cell_px=6)
            half = t.size_mm * (img.shape[0] / (8 * 6)) / 2.0
            cx, cy = t.center_mm
            base.append(Raster(img, (cx - half, cy - half, cx + half, cy + half), "preview/tags"))
    draw_overlay(Overlay(base), image_from_wall, canvas)
    draw_overlay(overlay, image_from_wall, canvas)
    if eye_mm is not None:
        p = image_from_wall @ np.array([eye_mm[0], eye_mm[1], 1.0])
        u, v = int(round(p[0])), int(round(p[1]))
        cv2.drawMarker(canvas, (u, v), (255, 255, 255), cv2.MARKER_CROSS, 28, 2, cv2.LINE_AA)
        cv2.circle(canvas, (u, v), 16, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.putText(
            canvas,
            f"eye {eye_mm[2]:.0f} mm in front",
            (u + 22, v - 10),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    if title:
        cv2.putText(canvas, title, (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    return canvas, image_from_wall
