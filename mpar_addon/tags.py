"""AprilTag layouts on the wall: which tags, how big, where (wall millimetres).

A :class:`TagLayout` is the wall frame's definition (paper §4.1: "by placing markers on the wall,
the world coordinate can be defined").  Each :class:`Tag` is a tag36h11 marker with an id, the
edge length of its black square (``size_mm``, the part OpenCV detects), its centre on the wall
and a rotation about the wall normal.

Corner order is OpenCV aruco's: the marker image's top-left, top-right, bottom-right,
bottom-left.  Printed upright on the wall (y up), the image's top-left corner is at
``(cx - s/2, cy + s/2)``.

Ids 540..586 of tag36h11 are reserved for the markers the projector throws
(:mod:`mpar_addon.projector_markers`); a wall layout may not use them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError
from .fileio import read_json

FAMILY = "tag36h11"
ARUCO_DICT = cv2.aruco.DICT_APRILTAG_36h11
MAX_ID = 586
PROJECTOR_ID_RANGE = range(540, 587)
#: tag36h11: 6x6 data bits inside a 1-cell black border -> 8 cells across the black square.
CELLS_BLACK = 8


@dataclass(frozen=True)
class Tag:
    """One printed tag: ``id``, black-square edge ``size_mm``, ``center_mm`` (x, y), ``rotation_deg``.

    ``surface``: the name of the surface it is printed on (:mod:`mpar_addon.surfaces`; its
    centre is then in that surface's mm), ``""`` for the main wall.
    """

    id: int
    size_mm: float
    center_mm: tuple[float, float]
    rotation_deg: float = 0.0
    surface: str = ""

    def corners_mm(self) -> np.ndarray:
        """``(4, 2)`` float64 wall mm, OpenCV corner order (TL, TR, BR, BL of the tag image)."""
        h = self.size_mm / 2.0
        local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
        a = math.radians(self.rotation_deg)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return local @ rot.T + np.asarray(self.center_mm, dtype=np.float64)

    def wall_from_cells(self) -> np.ndarray:
        """3x3: tag image cell coordinates (0..8 across the black square, y down) -> wall mm.

        Cell coordinates are continuous: (0, 0) is the black square's top-left corner,
        (8, 8) its bottom-right one.
        """
        c = self.size_mm / CELLS_BLACK
        a = math.radians(self.rotation_deg)
        ca, sa = math.cos(a), math.sin(a)
        # local (u right, v down, from the top-left corner) -> wall: x = u*c - h, y = h - v*c
        h = self.size_mm / 2.0
        local = np.array([[c, 0, -h], [0, -c, h], [0, 0, 1.0]])
        rot = np.array([[ca, -sa, self.center_mm[0]], [sa, ca, self.center_mm[1]], [0, 0, 1.0]])
        return rot @ local

    def to_dict(self) -> dict:
        d = {
            "id": self.id,
            "size_mm": self.size_mm,
            "center_mm": list(self.center_mm),
            "rotation_deg": self.rotation_deg,
        }
        if self.surface:
            d["surface"] = self.surface
        return d


@dataclass
class TagLayout:
    """The tags on one wall.  ``tags`` are unique by id; ``family`` is always tag36h11 for now."""

    tags: list[Tag] = field(default_factory=list)
    family: str = FAMILY

    def __post_init__(self):
        validate_layout(self)

    @property
    def by_id(self) -> dict[int, Tag]:
        return {t.id: t for t in self.tags}

    def ids(self) -> list[int]:
        return [t.id for t in self.tags]

    def surface_names(self) -> set[str]:
        """The surfaces the tags lie on (``""``: the main wall)."""
        return {t.surface for t in self.tags}

    def on_surface(self, name: str = "") -> TagLayout:
        """The tags on one surface (``""``: the main wall, what a single-plane fit may use)."""
        return TagLayout([t for t in self.tags if t.surface == name], self.family)

    def corners_by_id(self) -> dict[int, np.ndarray]:
        """``{id: (4, 2) corners in wall mm}``, computed once per set of tags (read-only arrays)."""
        key = tuple(self.tags)
        cache = self.__dict__.get("_corners_cache")
        if cache is None or cache[0] != key:
            corners = {}
            for t in self.tags:
                c = t.corners_mm()
                c.flags.writeable = False
                corners[t.id] = c
            cache = (key, corners)
            self.__dict__["_corners_cache"] = cache
        return cache[1]

    def all_corners_mm(self) -> np.ndarray:
        """``(4 * N, 2)`` corners of every tag, in layout order."""
        if not self.tags:
            return np.zeros((0, 2))
        return np.vstack([t.corners_mm() for t in self.tags])

    def bounds_mm(self) -> np.ndarray:
        """``(2, 2)`` float64 ``[[x0, y0], [x1, y1]]`` wall mm: the box around every tag's corners.

        Raises ``ConfigError`` for a layout without tags (it has no extent).
        """
        if not self.tags:
            raise ConfigError("the tag layout has no tags, so it has no extent")
        corners = self.all_corners_mm()
        return np.array([corners.min(axis=0), corners.max(axis=0)])

    @property
    def center_mm(self) -> np.ndarray:
        """``(2,)`` float64 wall mm: the centre of :meth:`bounds_mm` (where a rig is aimed)."""
        lo, hi = self.bounds_mm()
        return (lo + hi) / 2.0

    def wall_extent_mm(self, margin_sizes: float = 2.0) -> np.ndarray:
        """``(2, 2)`` float64 ``[[x0, y0], [x1, y1]]`` wall mm: a wall that holds the tags.

        :meth:`bounds_mm` grown on every side by ``margin_sizes`` times the largest tag's
        ``size_mm`` (the default leaves room for the tags' white quiet zones and some wall
        around them for the camera to see).
        """
        if not (math.isfinite(margin_sizes) and margin_sizes >= 0):
            raise ConfigError(f"margin_sizes must be a finite number >= 0, got {margin_sizes}")
        margin = max(t.size_mm for t in self.tags) * margin_sizes if self.tags else 0.0
        lo, hi = self.bounds_mm()
        return np.array([lo - margin, hi + margin])

    def to_dict(self) -> dict:
        return {"family": self.family, "tags": [t.to_dict() for t in self.tags]}

    @classmethod
    def from_dict(cls, data) -> TagLayout:
        if not isinstance(data, dict):
            raise ConfigError("tag layout must be an object with 'family' and 'tags'")
        tags_raw = data.get("tags")
        if not isinstance(tags_raw, list):
            raise ConfigError("tag layout needs a 'tags' list")
        tags = []
        for i, t in enumerate(tags_raw):
            try:
                centre = t["center_mm"]
                if len(centre) != 2:
                    raise ConfigError(f"tag {i}: center_mm must be [x, y]")
                surface = t.get("surface", "")
                if not isinstance(surface, str):
                    raise ConfigError(f"tag {i}: surface must be a surface's name (a string)")
                tags.append(
                    Tag(
                        int(t["id"]),
                        float(t["size_mm"]),
                        (float(centre[0]), float(centre[1])),
                        float(t.get("rotation_deg", 0.0)),
                        surface,
                    )
                )
            except KeyError as e:
                raise ConfigError(f"tag {i}: missing field {e.args[0]!r}") from None
            except (TypeError, ValueError, OverflowError):  # OverflowError: int(inf)
                raise ConfigError(f"tag {i}: id, size_mm and center_mm must be numbers") from None
        return cls(tags, str(data.get("family", FAMILY)))

    @classmethod
    def grid(
        cls, cols: int, rows: int, pitch_mm: float, size_mm: float, origin_mm=(0.0, 0.0), first_id: int = 0
    ) -> TagLayout:
        """A ``cols`` x ``rows`` grid, ids row by row from the bottom-left, centres ``pitch_mm`` apart."""
        tags = [
            Tag(first_id + r * cols + c, size_mm, (origin_mm[0] + c * pitch_mm, origin_mm[1] + r * pitch_mm))
            for r in range(rows)
            for c in range(cols)
        ]
        return cls(tags)


MAX_WALL_MM = 1e6  # 1 km: any wall coordinate beyond is a typo (and would overflow pixel maths)


def validate_layout(layout: TagLayout) -> None:
    """Raise ``ConfigError`` naming the first problem of ``layout``."""
    if layout.family != FAMILY:
        raise ConfigError(f"tag family {layout.family!r} is not supported (only {FAMILY})")
    seen: set[int] = set()
    for t in layout.tags:
        if not (0 <= t.id <= MAX_ID):
            raise ConfigError(f"tag id {t.id} is outside tag36h11's 0..{MAX_ID}")
        if t.id in PROJECTOR_ID_RANGE:
            raise ConfigError(
                f"tag id {t.id} is reserved for projected markers ({PROJECTOR_ID_RANGE.start}..{PROJECTOR_ID_RANGE.stop - 1})"
            )
        if t.id in seen:
            raise ConfigError(f"tag id {t.id} is used twice in the layout")
        seen.add(t.id)
        if not (math.isfinite(t.size_mm) and 0 < t.size_mm <= MAX_WALL_MM):
            raise ConfigError(
                f"tag {t.id}: size_mm must be positive and at most {MAX_WALL_MM:g}, got {t.size_mm}"
            )
        if not all(math.isfinite(v) and abs(v) <= MAX_WALL_MM for v in (*t.center_mm, t.rotation_deg)):
            raise ConfigError(
                f"tag {t.id}: center_mm and rotation_deg must be finite and within +-{MAX_WALL_MM:g}"
            )


#: How far (mm) a tag may stand off the wall: its centre from the wall plane, and its corners
#: beyond the wall's edges.  A few millimetres cover a tag drawn on a plane object or printed
#: on paper a little larger than the wall mesh; a tag further off is a placement mistake.
ON_WALL_TOLERANCE_MM = 5.0


def quiet_zone_mm(tag: Tag) -> float:
    """The white margin a detector needs around ``tag``'s black square: one cell, mm."""
    return tag.size_mm / CELLS_BLACK


def _grown(tag: Tag, margin_mm: float) -> np.ndarray:
    return Tag(
        tag.id, tag.size_mm + 2.0 * margin_mm, tag.center_mm, tag.rotation_deg, tag.surface
    ).corners_mm()


def overlapping_pairs(layout: TagLayout) -> list[tuple[int, int]]:
    """``[(id_a, id_b), ...]`` (``id_a < id_b``) of tags where one's black square reaches into
    the other's square or quiet zone (:func:`quiet_zone_mm`) with a positive area: printed
    that way, neither is detected reliably.  Quiet zones may share the same white paper."""
    tags = sorted(layout.tags, key=lambda t: t.id)
    if len({t.surface for t in tags}) > 1:  # tags on different surfaces never share paper
        return sorted(
            p for name in {t.surface for t in tags} for p in overlapping_pairs(layout.on_surface(name))
        )
    if not tags:
        return []
    # Cheap reject first: centres further apart than both tags' outer radii cannot touch.
    centres = np.array([t.center_mm for t in tags], np.float64)
    radii = np.array([(t.size_mm / 2.0 + quiet_zone_mm(t)) * math.sqrt(2.0) for t in tags])
    out = []
    for i, a in enumerate(tags):
        d = np.linalg.norm(centres[i + 1 :] - centres[i], axis=1)
        for k in np.nonzero(d < radii[i] + radii[i + 1 :])[0]:
            b = tags[i + 1 + int(k)]
            for black, zone in ((a, b), (b, a)):
                p = black.corners_mm().astype(np.float32)
                q = _grown(zone, quiet_zone_mm(zone)).astype(np.float32)
                area, _ = cv2.intersectConvexConvex(p, q)
                if area > 1e-6 * black.size_mm**2:
                    out.append((a.id, b.id))
                    break
    return out


def check_tags_on_wall(
    layout: TagLayout,
    wall_window_mm: tuple[float, float, float, float] | None = None,
    tolerance_mm: float = ON_WALL_TOLERANCE_MM,
) -> None:
    """Raise ``ConfigError`` naming the first problem of ``layout`` as tags placed on one wall:
    two tags overlapping (:func:`overlapping_pairs`), or, with ``wall_window_mm`` = the wall's
    face ``(x0, y0, x1, y1)`` in wall mm, a tag whose corners lie more than ``tolerance_mm``
    beyond it.  (Duplicate and reserved ids are refused by :class:`TagLayout` itself.)"""
    if not (math.isfinite(tolerance_mm) and tolerance_mm >= 0):
        raise ConfigError(f"tolerance_mm must be a finite number >= 0, got {tolerance_mm}")
    if wall_window_mm is not None:
        x0, y0, x1, y1 = (float(v) for v in wall_window_mm)
        if not (x1 > x0 and y1 > y0):
            raise ConfigError(f"the wall's face {wall_window_mm} mm has no area")
        for t in sorted(layout.tags, key=lambda t: t.id):
            c = t.corners_mm()
            lo, hi = c.min(axis=0), c.max(axis=0)
            beyond = max(x0 - lo[0], y0 - lo[1], hi[0] - x1, hi[1] - y1)
            if beyond > tolerance_mm:
                raise ConfigError(
                    f"tag {t.id} at ({t.center_mm[0]:.0f}, {t.center_mm[1]:.0f}) mm is {beyond:.0f} mm off the wall "
                    f"(the wall's face is {x0:.0f}..{x1:.0f} x {y0:.0f}..{y1:.0f} mm; tolerance {tolerance_mm:g} mm)"
                )
    pairs = overlapping_pairs(layout)
    if pairs:
        a, b = pairs[0]
        more = f" (and {len(pairs) - 1} more pairs)" if len(pairs) > 1 else ""
        raise ConfigError(f"tags {a} and {b} overlap (a tag needs a one-cell white margin){more}")


def load_layout(path: str | Path) -> TagLayout:
    data = read_json(path, "tag layout file")
    if isinstance(data, dict) and "layout" in data and "tags" not in data:
        data = data["layout"]
    return TagLayout.from_dict(data)


_DICT = None


def aruco_dictionary():
    global _DICT
    if _DICT is None:
        _DICT = cv2.aruco.getPredefinedDictionary(ARUCO_DICT)
    return _DICT


def tag_cells(tag_id: int) -> np.ndarray:
    """The tag's 8x8 cells (black border included) as uint8, 0 = black ink, 255 = white."""
    if not (0 <= tag_id <= MAX_ID):
        raise ConfigError(f"tag id {tag_id} is outside tag36h11's 0..{MAX_ID}")
    return cv2.aruco.generateImageMarker(aruco_dictionary(), int(tag_id), CELLS_BLACK, borderBits=1)


def tag_image(tag_id: int, cell_px: int = 10, quiet_cells: int = 1) -> np.ndarray:
    """Printable grey image of a tag: ``cell_px`` pixels per cell and a white margin of ``quiet_cells``.

    The black square spans ``8 * cell_px`` pixels; the margin is needed for detection.
    """
    cells = tag_cells(tag_id)
    if quiet_cells:
        cells = cv2.copyMakeBorder(
            cells, quiet_cells, quiet_cells, quiet_cells, quiet_cells, cv2.BORDER_CONSTANT, value=255
        )
    return cv2.resize(cells, None, fx=cell_px, fy=cell_px, interpolation=cv2.INTER_NEAREST)
