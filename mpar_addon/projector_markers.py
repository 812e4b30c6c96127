"""Markers the projector throws, so the camera can measure ``camera_from_projector``.

The paper projects one marker once.  The homography between the camera's and the projector's
pixels depends on where the wall is relative to the rig, so it changes whenever the rig moves;
one marker also covers a small part of the picture, and extrapolating its four corners to the
whole picture is the largest error of the plain method.

:class:`MarkerTiles` instead keeps a few tag36h11 markers (ids 540..586, never used on the wall)
in the picture's border, every frame: at its corners and along its edges, each on a white quiet
zone.  Tiles are moved off the printed tags as the rig moves (:meth:`MarkerTiles.select`).  The
camera sees them together with the wall tags in one detection pass, the homography is
fitted to all their corners (spanning the whole picture, so content is interpolated, never
extrapolated) and re-estimated in every frame as the rig moves.  Content is drawn everywhere but
on the tiles, so the picture stays readable.

``mode="single"`` is the paper's plain variant: one larger marker at the picture's centre.

Projector pixel coordinates are OpenCV's: a tile whose black square covers pixel columns
``x0 .. x0 + n - 1`` has its left edge at ``x0 - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ConfigError, GeometryError
from .geometry import apply_homography
from .registration import Detections, PlaneFit, fit_homography_robust
from .tags import CELLS_BLACK, PROJECTOR_ID_RANGE, TagLayout, tag_cells


@dataclass(frozen=True)
class Tile:
    id: int
    x0: int  # top-left pixel of the black square
    y0: int
    cell_px: int

    @property
    def size_px(self) -> int:
        return CELLS_BLACK * self.cell_px

    def corners_px(self) -> np.ndarray:
        """``(4, 2)`` corners of the black square in projector pixels, OpenCV order."""
        a, b = self.x0 - 0.5, self.y0 - 0.5
        s = self.size_px
        return np.array([[a, b], [a + s, b], [a + s, b + s], [a, b + s]])


class MarkerTiles:
    """The projected marker pattern, its template image and its ``camera_from_projector`` fit.

    Tiles are placed on a fine grid of candidate positions in the picture's four corner zones and
    along its edges.  :meth:`select` (called by the session with its latest
    ``projector_from_wall``) keeps one tile in every corner zone and spreads the rest, all on
    positions clear of the printed wall tags: a projected marker on a printed tag spoils both.

    A tile's id says where it was drawn: an id keeps its position while shown and is not given a
    new position until it has been off the picture for ``cooldown_frames`` frames, longer than
    the camera's latency, so a detection always maps to the right place whatever frame the
    camera happened to see.

    Args:
        projector_size: ``(width, height)`` pixels.
        cell_px: projector pixels per tag cell (the black square is 8 cells).
        quiet_cells: white margin around each black square, in cells.
        max_active: how many tiles are shown at once (content is hidden under them).
        mode: ``"tiles"`` (tiles every frame) or ``"single"`` (one centred marker, the paper's
            plain variant).
        adaptive: re-place tiles as the rig moves (``False``: the initial tiles stay, e.g. to
            replay camera frames recorded while the projector showed them).
        cooldown_frames: frames an id stays retired before it may move (when ids run short, ids
            retired for at least ``min_cooldown_frames``, longer than a camera's latency, move).
    """

    def __init__(
        self,
        projector_size: tuple[int, int],
        cell_px: int = 14,
        quiet_cells: float = 1.5,
        max_active: int = 10,
        mode: str = "tiles",
        single_cell_px: int = 20,
        cooldown_frames: int = 12,
        min_cooldown_frames: int = 4,
        adaptive: bool = True,
    ):
        w, h = (int(v) for v in projector_size)
        if w < 64 or h < 64:
            raise ConfigError(f"projector size {w}x{h} is too small for projected markers")
        if mode not in ("tiles", "single"):
            raise ConfigError(f"marker mode must be 'tiles' or 'single', got {mode!r}")
        self.size = (w, h)
        self.mode = mode
        self.cell_px = int(cell_px if mode == "tiles" else single_cell_px)
        self.quiet_px = int(round(quiet_cells * self.cell_px))
        s = CELLS_BLACK * self.cell_px
        q = self.quiet_px
        box = s + 2 * q
        if box * 3 > min(w, h):
            raise ConfigError(f"projected markers of {box} px do not fit a {w}x{h} picture; lower cell_px")
        self.max_active = int(max_active)
        self.adaptive = bool(adaptive)
        self.cooldown_frames = int(cooldown_frames)
        self.min_cooldown_frames = int(min(min_cooldown_frames, cooldown_frames))
        # candidate top-left corners of the black square, and their zone (0..3 corners, 4 edges)
        # Corner zones reach ~600 px in: on a regular tag grid (~460 px pitch at 2 m) a clear spot
        # then always exists along each axis.
        step = 0.4 * box
        cand, zone = [], []
        for k, (cx, cy) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
            for j in range(8):
                for i in range(8):
                    cand.append(
                        (
                            q + i * step if cx == 0 else w - q - s - i * step,
                            q + j * step if cy == 0 else h - q - s - j * step,
                        )
                    )
                    zone.append(k)
        for k in range(-3, 4):
            cand += [((w - s) / 2 + k * step, q), ((w - s) / 2 + k * step, h - q - s)]
            zone += [4, 4]
        for k in range(-2, 3):
            cand += [(q, (h - s) / 2 + k * step), (w - q - s, (h - s) / 2 + k * step)]
            zone += [4, 4]
        self._cand = np.round(np.array(cand)).astype(int)
        self._cand_zone = np.array(zone)
        self._cand_boxes = np.column_stack([self._cand - q, self._cand + s + q]).astype(np.float64)
        self._corner_of_zone = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
        self._ids = list(PROJECTOR_ID_RANGE)
        self._rng = np.random.default_rng(0)
        self._frame = 0
        self._history: dict[int, tuple[Tile, int]] = {}  # id -> (tile, last frame it was drawn)
        self.tiles: list[Tile] = []
        self._patches: dict[tuple[int, int], np.ndarray] = {}
        self._template = np.zeros((h, w, 3), np.uint8)
        self._layout_key = None
        self._layout_quads_mm = np.zeros((0, 2))
        if mode == "single":
            self._set([((w - s) // 2, (h - s) // 2)])
        else:
            self._set([tuple(p) for p in self._choose(np.ones(len(self._cand), bool), [])])

    # -- layout -----------------------------------------------------------------------------

    def _box(self, t: Tile) -> tuple[int, int, int, int]:
        w, h = self.size
        q = self.quiet_px
        return (
            max(t.x0 - q, 0),
            max(t.y0 - q, 0),
            min(t.x0 + t.size_px + q, w),
            min(t.y0 + t.size_px + q, h),
        )

    def _choose(self, free: np.ndarray, keep: list[tuple[int, int]]) -> list[tuple[int, int]]:
        """Positions to show: ``keep`` plus one free position per empty corner zone (nearest its
        corner), then free positions farthest from those chosen, up to ``max_active``."""
        s, q = CELLS_BLACK * self.cell_px, self.quiet_px
        chosen = [np.array(p, float) for p in keep]
        boxes = self._cand_boxes

        def clear_of(idx: np.ndarray) -> np.ndarray:
            if not chosen or len(idx) == 0:
                return idx
            c = np.array(chosen)
            b = boxes[idx]
            sep = (
                (b[:, None, 2] <= c[None, :, 0] - q)
                | (c[None, :, 0] + s + q <= b[:, None, 0])
                | (b[:, None, 3] <= c[None, :, 1] - q)
                | (c[None, :, 1] + s + q <= b[:, None, 1])
            )
            return idx[sep.all(axis=1)]

        have = {self._zone_of(p) for p in chosen}
        for k in range(4):
            if k in have:
                continue
            idx = clear_of(np.flatnonzero(free & (self._cand_zone == k)))
            if len(idx):
                d = np.linalg.norm(self._cand[idx] + s / 2 - self._corner_of_zone[k], axis=1)
                chosen.append(self._cand[idx[int(np.argmin(d))]].astype(float))
        while len(chosen) < self.max_active:
            idx = clear_of(np.flatnonzero(free))
            if not len(idx):
                break
            if chosen:
                d = np.min(np.linalg.norm(self._cand[idx][:, None] - np.array(chosen)[None], axis=2), axis=1)
                pick = idx[int(np.argmax(d))]
            else:
                pick = idx[0]
            chosen.append(self._cand[pick].astype(float))
        return [(int(p[0]), int(p[1])) for p in chosen]

    def _free_ids(self) -> list[int]:
        """Ids that may take a new position: never shown, or retired longest ago first.

        An id retired for fewer than ``cooldown_frames`` frames is given out only when no other is
        left, and never one retired for fewer than ``min_cooldown_frames`` (the camera's latency).
        """
        active = {t.id for t in self.tiles}
        age = {
            i: (self._frame - self._history[i][1]) if i in self._history else 1 << 30
            for i in self._ids
            if i not in active
        }
        ready = sorted((i for i, a in age.items() if a > self.cooldown_frames), key=lambda i: -age[i])
        late = sorted(
            (i for i, a in age.items() if self.min_cooldown_frames < a <= self.cooldown_frames),
            key=lambda i: -age[i],
        )
        return ready + late

    def _set(self, positions: list[tuple[int, int]]) -> bool:
        """Show tiles at ``positions``: tiles already there keep their ids, new ones get free ids."""
        current = {(t.x0, t.y0): t for t in self.tiles}
        free_ids = self._free_ids()
        new: list[Tile] = []
        for p in positions:
            if p in current:
                new.append(current[p])
            elif free_ids:
                new.append(Tile(free_ids.pop(0), p[0], p[1], self.cell_px))
        changed = {(t.id, t.x0, t.y0) for t in new} != {(t.id, t.x0, t.y0) for t in self.tiles}
        if changed:
            for t in self.tiles:
                if t not in new:
                    x0, y0, x1, y1 = self._box(t)
                    self._template[y0:y1, x0:x1] = 0
            for t in new:
                x0, y0, x1, y1 = self._box(t)
                self._template[y0:y1, x0:x1] = self._patch(t)
            self.tiles = new
        for t in self.tiles:
            self._history[t.id] = (t, self._frame)
        return changed

    def _patch(self, t: Tile) -> np.ndarray:
        """The tile's pixels (quiet zone included), rendered once per id and size."""
        key = (t.id, t.cell_px)
        p = self._patches.get(key)
        if p is None:
            s, q = t.size_px, self.quiet_px
            p = np.full((s + 2 * q, s + 2 * q, 3), 255, np.uint8)
            cells = cv2.resize(tag_cells(t.id), (s, s), interpolation=cv2.INTER_NEAREST)
            p[q : q + s, q : q + s] = cells[..., None]
            self._patches[key] = p
        x0, y0, x1, y1 = self._box(t)
        ox, oy = x0 - (t.x0 - self.quiet_px), y0 - (t.y0 - self.quiet_px)
        return p[oy : oy + (y1 - y0), ox : ox + (x1 - x0)]

    def select(
        self,
        projector_from_wall: np.ndarray | None,
        layout: TagLayout,
        margin_px: float = 8.0,
        avoid_mm: list[np.ndarray] | None = None,
    ) -> bool:
        """Re-place the tiles clear of every printed tag (and of the ``avoid_mm`` wall polygons,
        e.g. a handheld scanner kept dark); returns whether they changed."""
        if projector_from_wall is None or self.mode == "single" or not self.adaptive:
            return False
        key = id(layout)
        if self._layout_key != key:
            quads = layout.all_corners_mm().reshape(-1, 4, 2)
            # the tag's own quiet zone (1 cell) must stay clear too: grow the square by 25 %
            centre = quads.mean(axis=1, keepdims=True)
            self._layout_quads_mm = (centre + (quads - centre) * 1.25).reshape(-1, 2)
            self._layout_key = key
        if len(self._layout_quads_mm) == 0:
            return False
        p = apply_homography(projector_from_wall, self._layout_quads_mm).reshape(-1, 4, 2)
        p = p[np.all(np.isfinite(p), axis=(1, 2))]
        lo = p.min(axis=1) - margin_px
        hi = p.max(axis=1) + margin_px
        for poly in avoid_mm or []:
            q = apply_homography(projector_from_wall, np.asarray(poly, dtype=np.float64))
            if np.all(np.isfinite(q)):
                lo = np.vstack([lo, q.min(axis=0) - margin_px])
                hi = np.vstack([hi, q.max(axis=0) + margin_px])

        def overlaps(boxes: np.ndarray) -> np.ndarray:
            return (
                (boxes[:, None, 0] < hi[None, :, 0])
                & (lo[None, :, 0] < boxes[:, None, 2])
                & (boxes[:, None, 1] < hi[None, :, 1])
                & (lo[None, :, 1] < boxes[:, None, 3])
            ).any(axis=1)

        q, s = self.quiet_px, CELLS_BLACK * self.cell_px
        act = np.array([[t.x0 - q, t.y0 - q, t.x0 + s + q, t.y0 + s + q] for t in self.tiles], float).reshape(
            -1, 4
        )
        bad = overlaps(act)
        if not bad.any() and len(self.tiles) >= self.max_active and self._zones_filled():
            self._set([(t.x0, t.y0) for t in self.tiles])  # all clear: nothing to move
            return False
        free = ~overlaps(self._cand_boxes)
        keep = [(t.x0, t.y0) for t, b in zip(self.tiles, bad, strict=True) if not b]
        return self._set(self._choose(free, keep))

    def _zones_filled(self) -> bool:
        zones = {self._zone_of((t.x0, t.y0)) for t in self.tiles}
        return all(k in zones for k in range(4))

    def _zone_of(self, p) -> int:
        return int(self._cand_zone[int(np.argmin(np.abs(self._cand - np.asarray(p, float)).sum(axis=1)))])

    def shuffle(self) -> bool:
        """Show tiles at other positions (one random spot per zone), when none is seen at all and
        no pose tells where the printed tags are."""
        if self.mode == "single" or not self.adaptive:
            return False
        free = self._rng.random(len(self._cand)) < 0.5
        return self._set(self._choose(free, []))

    # -- frames and fits --------------------------------------------------------------------

    @property
    def template(self) -> np.ndarray:
        """BGR uint8 projector frame holding only the shown markers (read-only view)."""
        v = self._template.view()
        v.flags.writeable = False
        return v

    def tile_boxes(self) -> list[tuple[int, int, int, int]]:
        """``(x0, y0, x1, y1)`` pixel boxes (quiet zone included) that content must not cover."""
        return [self._box(t) for t in self.tiles]

    def stamp(self, frame: np.ndarray, only: set[int] | None = None) -> np.ndarray:
        """Put the shown tiles (or only those with ids in ``only``) onto ``frame`` (projector BGR
        uint8) in place; counts a shown frame."""
        if frame.shape[:2] != (self.size[1], self.size[0]):
            raise GeometryError(f"frame {frame.shape[:2]} does not match the projector size {self.size}")
        for t, (x0, y0, x1, y1) in zip(self.tiles, self.tile_boxes(), strict=True):
            if only is None or t.id in only:
                frame[y0:y1, x0:x1] = self._template[y0:y1, x0:x1]
        self._frame += 1
        for t in self.tiles:
            self._history[t.id] = (t, self._frame)
        return frame

    def tile_for(self, marker_id: int) -> Tile | None:
        """Where marker ``marker_id`` was last drawn (an id moves only after its cool-down, so a
        camera frame within the camera's latency always maps it right), or ``None``."""
        rec = self._history.get(int(marker_id))
        return None if rec is None else rec[0]

    def recent_tiles(self, within_frames: int | None = None) -> list[Tile]:
        """Every tile the camera may still be seeing: shown within ``within_frames`` frames
        (default ``cooldown_frames``)."""
        n = self.cooldown_frames if within_frames is None else int(within_frames)
        return [t for t, f in self._history.values() if self._frame - f <= n]

    def estimate_camera_from_projector(self, detections: Detections, reject_px: float = 1.5) -> PlaneFit:
        """``camera_from_projector`` from the projected markers among ``detections``."""
        ids, src, dst = [], [], []
        for i, c in zip(detections.ids, detections.corners, strict=True):
            t = self.tile_for(int(i)) if int(i) in PROJECTOR_ID_RANGE else None
            if t is not None:
                ids.append(int(i))
                src.append(t.corners_px())
                dst.append(c)
        if not ids:
            raise GeometryError("no projected marker visible")
        return fit_homography_robust(ids, src, dst, reject_px)
