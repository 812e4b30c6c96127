"""Markers the projector throws, so the camera can measure ``camera_from_projector``.

The paper projects one marker once.  The homography between the camera's and the projector's
pixels depends on where the wall is relative to the rig, so it changes whenever the rig moves;
one marker also covers a small part of the picture, and extrapolating its four corners to the
whole picture is the largest error of the plain method.

:class:`MarkerTiles` instead keeps a few tag36h11 markers (ids 540..586, never used on the wall)
in the picture's border, every frame: at its corners and along its edges, each on a white quiet
zone.  Tiles are moved off the printed tags as the rig moves (:meth:`MarkerTiles.select`).  The camera sees them together with the wall tags in one detection pass, the homography is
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

    Tiles live in fixed *slots* along the picture's border, each slot with its own marker id, so a
    detected id always says where its marker was drawn, whatever frame the camera happened to
    see.  :meth:`select` activates, among the slots, a spread-out set that does not cover any
    printed wall tag (the session calls it with its latest ``projector_from_wall``): a projected
    marker on a printed tag spoils both.

    Args:
        projector_size: ``(width, height)`` pixels.
        cell_px: projector pixels per tag cell (the black square is 8 cells).
        quiet_cells: white margin around each black square, in cells.
        max_active: how many tiles are shown at once (content is hidden under them).
        mode: ``"tiles"`` (border tiles, every frame) or ``"single"`` (one centred marker, the
            paper's plain variant).
    """

    def __init__(
        self,
        projector_size: tuple[int, int],
        cell_px: int = 14,
        quiet_cells: float = 1.5,
        max_active: int = 10,
        mode: str = "tiles",
        single_cell_px: int = 20,
    ):
        w, h = (int(v) for v in projector_size)
        if w < 64 or h < 64:
            raise ConfigError(f"projector size {w}x{h} is too small for projected markers")
        if mode not in ("tiles", "single"):
            raise ConfigError(f"marker mode must be 'tiles' or 'single', got {mode!r}")
        self.size = (w, h)
        self.mode = mode
        cell = cell_px if mode == "tiles" else single_cell_px
        self.quiet_px = int(round(quiet_cells * cell))
        s = CELLS_BLACK * cell
        q = self.quiet_px
        box = s + 2 * q
        if box * 3 > min(w, h):
            raise ConfigError(f"projected markers of {box} px do not fit a {w}x{h} picture; lower cell_px")
        ids = iter(PROJECTOR_ID_RANGE)
        slots: list[Tile] = []
        if mode == "single":
            slots.append(Tile(next(ids), (w - s) // 2, (h - s) // 2, cell))
        else:
            # Each picture corner gets a 3 x 3 cluster of overlapping slots (so one of them is
            # clear of the printed tags wherever the rig stands), each edge's middle a few more;
            # the id budget (47) bounds the count.
            step = 0.6 * box
            spots = []
            for cx, cy in ((0, 0), (1, 0), (1, 1), (0, 1)):
                for j in range(3):
                    for i in range(3):
                        x = q + i * step if cx == 0 else w - q - s - i * step
                        y = q + j * step if cy == 0 else h - q - s - j * step
                        spots.append((x, y))
            for k in (-1, 0, 1):
                spots.append(((w - s) / 2 + k * 0.75 * box, q))
                spots.append(((w - s) / 2 + k * 0.75 * box, h - q - s))
            for k in (-0.5, 0.5):
                spots.append((q, (h - s) / 2 + k * 0.75 * box))
                spots.append((w - q - s, (h - s) / 2 + k * 0.75 * box))
            slots = [Tile(next(ids), int(round(x)), int(round(y)), cell) for x, y in spots]
        self.slots = slots
        self.by_id = {t.id: t for t in slots}
        self.max_active = int(max_active)
        self._centres = np.array([[t.x0 + t.size_px / 2, t.y0 + t.size_px / 2] for t in slots]).reshape(-1, 2)
        self._slot_boxes = np.array([self._box(t) for t in slots], dtype=np.float64).reshape(-1, 4)
        self._layout_key = None
        self._layout_quads_mm = np.zeros((0, 2))
        self.tiles: list[Tile] = []
        self._patches: dict[int, np.ndarray] = {}
        self._template = np.zeros((h, w, 3), np.uint8)
        self._activate(self._spread(list(range(len(slots)))))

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

    def _spread(self, candidates: list[int], keep: list[int] | None = None) -> list[int]:
        """Choose up to ``max_active`` non-overlapping slots: one in each corner zone, then spread.

        Each picture corner's cluster must hold a tile, or the homography would be extrapolated
        there; when no candidate (free) slot lies in a cluster, its corner slot is taken anyway (it may cover a printed tag, which then drops out: a lost tag costs less
        than an extrapolated corner).  The rest are added farthest-point first.  Slots in
        ``keep`` (shown now and still usable) stay, so tiles do not hop while the rig moves.
        """
        if self.mode == "single":
            return candidates[:1]
        centres = self._centres
        w, h = self.size
        chosen: list[int] = list(keep or [])
        cand = set(candidates)
        for k, a in enumerate(((0, 0), (w, 0), (w, h), (0, h))):
            in_zone = list(range(9 * k, 9 * k + 9))  # the corner's cluster
            if any(i in in_zone for i in chosen):
                continue
            usable = [i for i in in_zone if all(not self._overlap(i, c) for c in chosen)]
            pool = [i for i in usable if i in cand] or usable
            if pool:
                chosen.append(min(pool, key=lambda i: float(np.hypot(*(centres[i] - a)))))
        free = [i for i in candidates if i not in chosen]
        while free and len(chosen) < self.max_active:
            free = [i for i in free if all(not self._overlap(i, c) for c in chosen)]
            if not free:
                break
            d = (
                np.min(np.linalg.norm(centres[free][:, None] - centres[chosen][None], axis=2), axis=1)
                if chosen
                else np.zeros(len(free))
            )
            chosen.append(free.pop(int(np.argmax(d))))
        return chosen

    def _overlap(self, i: int, j: int) -> bool:
        a, b = self._box(self.slots[i]), self._box(self.slots[j])
        return not (a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1])

    def _patch(self, t: Tile) -> np.ndarray:
        """The tile's pixels (quiet zone included), rendered once per slot."""
        p = self._patches.get(t.id)
        if p is None:
            x0, y0, x1, y1 = self._box(t)
            p = np.full((y1 - y0, x1 - x0, 3), 255, np.uint8)
            s = t.size_px
            cells = cv2.resize(tag_cells(t.id), (s, s), interpolation=cv2.INTER_NEAREST)
            p[t.y0 - y0 : t.y0 - y0 + s, t.x0 - x0 : t.x0 - x0 + s] = cells[..., None]
            self._patches[t.id] = p
        return p

    def _activate(self, slot_indices: list[int]) -> None:
        new = [self.slots[i] for i in sorted(slot_indices)]
        for t in self.tiles:  # clear the tiles that go (only their boxes)
            if t not in new:
                x0, y0, x1, y1 = self._box(t)
                self._template[y0:y1, x0:x1] = 0
        for t in new:  # overlapping neighbours may have been cleared: redraw all shown tiles
            x0, y0, x1, y1 = self._box(t)
            self._template[y0:y1, x0:x1] = self._patch(t)
        self.tiles = new

    def select(
        self, projector_from_wall: np.ndarray | None, layout: TagLayout, margin_px: float = 8.0
    ) -> bool:
        """Re-choose the active tiles so none covers a printed tag; returns whether they changed."""
        if projector_from_wall is None or self.mode == "single":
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
        tag_lo = p.min(axis=1) - margin_px  # (T, 2)
        tag_hi = p.max(axis=1) + margin_px
        slot_boxes = self._slot_boxes  # (S, 4)
        overlap = (
            (slot_boxes[:, None, 0] < tag_hi[None, :, 0])
            & (tag_lo[None, :, 0] < slot_boxes[:, None, 2])
            & (slot_boxes[:, None, 1] < tag_hi[None, :, 1])
            & (tag_lo[None, :, 1] < slot_boxes[:, None, 3])
        )
        free = [int(i) for i in np.flatnonzero(~overlap.any(axis=1))]
        active = [self.slots.index(t) for t in self.tiles]
        chosen = self._spread(free, keep=[i for i in active if i in free])
        if len(chosen) < 4:  # too crowded: keep what works best, even over a tag
            chosen = self._spread(list(range(len(self.slots))))
        new = sorted(chosen)
        old = sorted(self.slots.index(t) for t in self.tiles)
        if new == old:
            return False
        self._activate(new)
        return True

    # -- frames and fits --------------------------------------------------------------------

    @property
    def template(self) -> np.ndarray:
        """BGR uint8 projector frame holding only the active markers (read-only view)."""
        v = self._template.view()
        v.flags.writeable = False
        return v

    def tile_boxes(self) -> list[tuple[int, int, int, int]]:
        """``(x0, y0, x1, y1)`` pixel boxes (quiet zone included) that content must not cover."""
        return [self._box(t) for t in self.tiles]

    def stamp(self, frame: np.ndarray) -> np.ndarray:
        """Put the active tiles onto ``frame`` (projector BGR uint8) in place."""
        if frame.shape[:2] != (self.size[1], self.size[0]):
            raise GeometryError(f"frame {frame.shape[:2]} does not match the projector size {self.size}")
        for x0, y0, x1, y1 in self.tile_boxes():
            frame[y0:y1, x0:x1] = self._template[y0:y1, x0:x1]
        return frame

    def estimate_camera_from_projector(self, detections: Detections, reject_px: float = 1.5) -> PlaneFit:
        """``camera_from_projector`` from the projected markers among ``detections``.

        Any slot's id counts (not only the active ones): the camera may see a frame shown
        before the last re-selection.
        """
        ids, src, dst = [], [], []
        for i, c in zip(detections.ids, detections.corners, strict=True):
            t = self.by_id.get(int(i))
            if t is not None:
                ids.append(int(i))
                src.append(t.corners_px())
                dst.append(c)
        if not ids:
            raise GeometryError("no projected marker visible")
        return fit_homography_robust(ids, src, dst, reject_px)
