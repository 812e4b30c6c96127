"""Fusing sensed RF images: the paper's two-frame fusion, and a global map in wall coordinates.

Both keep the same four per-pixel accumulators on a pixel grid, stacked as one ``(H, W, 4)``
float32 array so that a single ``cv2.warpPerspective`` moves them all:

====  =======================================================================================
 0    value: ``sum(w * v)`` for rule ``"mean"``, the largest ``v`` for ``"max"``, the newest
      ``v`` for ``"latest"``
 1    ``sum(w)``: how much the pixel has been observed (frame confidence x sensor window)
 2    ``sum(w * v * depth_mm)``  (response-weighted depth, so empty pixels' random depths vanish)
 3    ``sum(w * v)``
====  =======================================================================================

* :class:`WallMap` -- the grid is a rectangle of the wall (mm, x right, y up; pixel ``(i, j)``
  centre at ``(x0 + (i + 0.5) * s, y1 - (j + 0.5) * s)``, the layout of
  :class:`mpar_addon.overlay.Raster`).  Each scan is written where it was sensed
  (``wall_from_image``), so errors do not accumulate from frame to frame; it persists with
  :meth:`WallMap.save` / :meth:`WallMap.load` (one ``.npz``, written atomically, validated).
* :class:`TwoFrameFusion` -- the paper's §4.2: the grid is the current projector image (scaled,
  with a margin); every frame the previous fused image is warped into the current frame by the
  inter-frame homography (``projector_now_from_projector_prev``), then the current image is added
  through equation 5's ``projector_from_image``.  Inter-frame errors and resampling blur
  accumulate; content that leaves the canvas is lost.

Rules (``FUSION_RULES``): ``"latest"`` (newest observation wins), ``"max"`` (largest response
wins: keeps weak deep targets, but also every spike), ``"mean"`` (confidence-weighted mean:
averages noise down; the default).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError, GeometryError, ScanError
from ..fileio import atomic_write
from ..geometry import apply_homography, as_points2, estimate_homography, normalize_homography

__all__ = [
    "FUSION_RULES",
    "MapGeometry",
    "WallMap",
    "TwoFrameFusion",
    "sensor_window",
    "interframe_homography",
    "colorize",
    "color_scale",
]

FUSION_RULES = ("latest", "max", "mean")
MAP_FORMAT = "mpar-rf-map"
MAP_VERSION = 1
_EPS = 1e-6


def _check_rule(rule: str) -> str:
    if rule not in FUSION_RULES:
        raise ConfigError(f"fusion rule {rule!r} is not one of {', '.join(FUSION_RULES)}")
    return rule


def sensor_window(shape: tuple[int, int], edge_weight: float = 0.35) -> np.ndarray:
    """``(H, W)`` float32 weights of a sensed image: 1 at the centre, ``edge_weight`` at the rim.

    RF imaging is least reliable at the arena's edge (fewer antenna pairs see it), and the taper
    hides the seams between overlapping scans.
    """
    h, w = shape
    wy = np.sin(np.pi * (np.arange(h) + 0.5) / h)
    wx = np.sin(np.pi * (np.arange(w) + 0.5) / w)
    return (edge_weight + (1.0 - edge_weight) * np.outer(wy, wx)).astype(np.float32)


class _Grid:
    """The four accumulators on an ``(H, W)`` grid and the rule that combines new samples."""

    def __init__(self, shape: tuple[int, int], rule: str):
        self.rule = _check_rule(rule)
        self.acc = np.zeros((int(shape[0]), int(shape[1]), 4), np.float32)
        self.n_frames = 0
        self.bbox: tuple[int, int, int, int] | None = None  # union of written ROIs (x0, y0, x1, y1)
        self.last_roi: tuple[int, int, int, int] | None = None  # the last add's ROI

    def recompute_bbox(self) -> None:
        seen = self.acc[..., 1] > _EPS
        rows, cols = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
        self.bbox = (
            None if rows.size == 0 else (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
        )

    @property
    def shape(self) -> tuple[int, int]:
        return self.acc.shape[:2]

    def add(
        self,
        image: np.ndarray,
        grid_from_image: np.ndarray,
        weight: np.ndarray,
        depth_mm: np.ndarray | None = None,
    ) -> bool:
        """Warp one sensed image into the grid and fuse it; ``False`` if it falls outside."""
        return _add_grids(
            [self], image[None], grid_from_image, weight, None if depth_mm is None else depth_mm[None]
        )

    def _accumulate(self, patch: np.ndarray, roi: tuple[int, int, int, int], with_depth: bool) -> None:
        """Fuse one warped ``(h, w, 4)`` patch (value x weight, weight, value x weight x depth,
        coverage) into ``roi`` = ``(x0, y0, x1, y1)``."""
        x0, y0, x1, y1 = roi
        a, b, c, cov = patch[..., 0], patch[..., 1], patch[..., 2], patch[..., 3]
        acc = self.acc[y0:y1, x0:x1]
        if self.rule == "mean":
            acc[..., 0] += a
        else:
            inside = cov >= 0.5
            v_new = np.where(b > _EPS, a / np.maximum(b, _EPS), 0.0)
            if self.rule == "max":
                first = acc[..., 1] <= _EPS
                take = inside & (first | (v_new > acc[..., 0]))
            else:
                take = inside
            acc[..., 0] = np.where(take, v_new, acc[..., 0])
        acc[..., 1] += b
        if with_depth:
            acc[..., 2] += c
            acc[..., 3] += a
        self.n_frames += 1
        self.last_roi = roi
        bb = self.bbox
        self.bbox = roi if bb is None else (min(bb[0], x0), min(bb[1], y0), max(bb[2], x1), max(bb[3], y1))

    def value(self, bbox: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """``(H, W)`` float32 fused response, 0 where never observed (of the window ``bbox`` =
        ``(x0, y0, x1, y1)`` px only, when given)."""
        acc = self.acc if bbox is None else self.acc[bbox[1] : bbox[3], bbox[0] : bbox[2]]
        if self.rule == "mean":
            w = acc[..., 1]
            return np.where(w > _EPS, acc[..., 0] / np.maximum(w, _EPS), 0.0).astype(np.float32)
        return np.where(acc[..., 1] > _EPS, acc[..., 0], 0.0).astype(np.float32)

    def weight(self) -> np.ndarray:
        """``(H, W)`` float32 accumulated observation weight."""
        return self.acc[..., 1].copy()

    def depth_mm(self) -> np.ndarray:
        """``(H, W)`` float32 response-weighted depth, NaN where unknown."""
        den = self.acc[..., 3]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > _EPS, self.acc[..., 2] / den, np.nan).astype(np.float32)

    def has_depth(self) -> bool:
        return bool(np.any(self.acc[..., 3] > _EPS))


def _add_grids(
    grids: list[_Grid],
    images: np.ndarray,
    grid_from_image: np.ndarray,
    weight: np.ndarray,
    depths_mm: np.ndarray | None,
) -> bool:
    """Fuse ``images[k]`` ``(K, H, W)`` (and ``depths_mm[k]``) into ``grids[k]``, all of one
    shape, in one warp (OpenCV warps every channel alike: the same result as K warps, at a
    fraction of their cost); ``False`` (nothing written) if the images fall outside."""
    k, ih, iw = images.shape
    corners = np.array([[-0.5, -0.5], [iw - 0.5, -0.5], [iw - 0.5, ih - 0.5], [-0.5, ih - 0.5]])
    w_row = grid_from_image[2]
    if np.any(corners @ w_row[:2] + w_row[2] <= _EPS):
        return False
    px = apply_homography(grid_from_image, corners)
    gh, gw = grids[0].shape
    x0, y0 = (max(0, int(v)) for v in np.floor(px.min(axis=0)))
    x1 = min(gw, int(math.ceil(px[:, 0].max())) + 1)
    y1 = min(gh, int(math.ceil(px[:, 1].max())) + 1)
    if x1 <= x0 or y1 <= y0:
        return False
    src = np.empty((ih, iw, k, 4), np.float32)
    wv = weight * images  # (K, H, W)
    src[..., 0] = np.moveaxis(wv, 0, -1)
    src[..., 1] = weight[..., None]
    src[..., 2] = 0.0 if depths_mm is None else np.moveaxis(wv * depths_mm, 0, -1)
    src[..., 3] = 1.0
    shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    patch = cv2.warpPerspective(
        src.reshape(ih, iw, 4 * k),
        shift @ grid_from_image,
        (x1 - x0, y1 - y0),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0, 0, 0, 0),
    ).reshape(y1 - y0, x1 - x0, k, 4)
    for j, g in enumerate(grids):
        g._accumulate(patch[:, :, j], (x0, y0, x1, y1), depths_mm is not None)
    return True


class _Fused:
    """What both fusions share: their grid's rule and frame count."""

    _grid: _Grid

    @property
    def rule(self) -> str:
        return self._grid.rule

    @property
    def n_frames(self) -> int:
        """Sensed images fused so far."""
        return self._grid.n_frames


@dataclass(frozen=True)
class MapGeometry:
    """A wall rectangle ``rect_mm`` = ``[x0, y0, x1, y1]`` sampled every ``mm_per_px``.

    ``x1`` / ``y1`` are rounded up so that the rectangle holds whole pixels.
    """

    rect_mm: tuple[float, float, float, float]
    mm_per_px: float

    def __post_init__(self):
        x0, y0, x1, y1 = (float(v) for v in self.rect_mm)
        s = float(self.mm_per_px)
        if not all(map(math.isfinite, (x0, y0, x1, y1, s))) or s <= 0 or x1 <= x0 or y1 <= y0:
            raise ConfigError(f"map rect_mm {self.rect_mm} / mm_per_px {self.mm_per_px} are not a valid grid")
        w = int(math.ceil((x1 - x0) / s - 1e-9))
        h = int(math.ceil((y1 - y0) / s - 1e-9))
        if w * h > 40_000_000:
            raise ConfigError(f"map of {w} x {h} px is too large; raise mm_per_px")
        object.__setattr__(self, "rect_mm", (x0, y0, x0 + w * s, y0 + h * s))
        object.__setattr__(self, "mm_per_px", s)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` in px."""
        x0, y0, x1, y1 = self.rect_mm
        return (int(round((y1 - y0) / self.mm_per_px)), int(round((x1 - x0) / self.mm_per_px)))

    @property
    def wall_from_map(self) -> np.ndarray:
        """3x3: map pixels (OpenCV, y down) -> wall mm (y up)."""
        x0, _, _, y1 = self.rect_mm
        s = self.mm_per_px
        return np.array([[s, 0.0, x0 + 0.5 * s], [0.0, -s, y1 - 0.5 * s], [0.0, 0.0, 1.0]])

    @property
    def map_from_wall(self) -> np.ndarray:
        """3x3: wall mm -> map pixels (the inverse of :attr:`wall_from_map`, in closed form)."""
        x0, _, _, y1 = self.rect_mm
        s = self.mm_per_px
        return np.array([[1.0 / s, 0.0, -x0 / s - 0.5], [0.0, -1.0 / s, y1 / s - 0.5], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        return {"rect_mm": list(self.rect_mm), "mm_per_px": self.mm_per_px}


class WallMap(_Fused):
    """The global fused RF map in wall coordinates (see the module docstring)."""

    def __init__(self, geometry: MapGeometry, rule: str = "mean"):
        self.geometry = geometry
        self._grid = _Grid(geometry.shape, rule)
        self.last_timestamp_s: float | None = None
        self.first_timestamp_s: float | None = None

    def add(
        self,
        image: np.ndarray,
        wall_from_image: np.ndarray,
        weight: np.ndarray,
        depth_mm: np.ndarray | None = None,
        timestamp_s: float | None = None,
    ) -> bool:
        """Write one sensed image ``(H, W)`` where ``wall_from_image`` (3x3) puts it.

        ``weight`` ``(H, W)`` float32 per-pixel confidence (frame confidence x sensor window).
        Returns ``False`` if the image lies outside the map.
        """
        map_from_image = self.geometry.map_from_wall @ np.asarray(wall_from_image, np.float64)
        ok = self._grid.add(image, map_from_image, weight, depth_mm)
        if ok and timestamp_s is not None:
            self.last_timestamp_s = float(timestamp_s)
            if self.first_timestamp_s is None:
                self.first_timestamp_s = float(timestamp_s)
        return ok

    def value(self) -> np.ndarray:
        return self._grid.value()

    def weight(self) -> np.ndarray:
        return self._grid.weight()

    def depth_mm(self) -> np.ndarray:
        return self._grid.depth_mm()

    def has_depth(self) -> bool:
        return self._grid.has_depth()

    @property
    def accumulators(self) -> np.ndarray:
        """The ``(H, W, 4)`` float32 accumulators (read-only view; see the module docstring)."""
        view = self._grid.acc.view()
        view.flags.writeable = False
        return view

    @property
    def last_roi(self) -> tuple[int, int, int, int] | None:
        """``(x0, y0, x1, y1)`` map px written by the last :meth:`add`."""
        return self._grid.last_roi

    def observed_bbox(self) -> tuple[int, int, int, int] | None:
        """``(x0, y0, x1, y1)`` map px (exclusive ends) around everything written, or ``None``."""
        return self._grid.bbox

    def to_bgr(
        self,
        vmax: float | None = None,
        bbox: tuple[int, int, int, int] | None = None,
        vmin: float | None = None,
    ) -> np.ndarray:
        """``(H, W, 3)`` uint8 false-colour image of the map (black where unobserved); of the
        window ``bbox`` = ``(x0, y0, x1, y1)`` px only, when given (with the default scale, the
        same pixels as the whole map's image there when the window holds everything observed,
        e.g. :meth:`observed_bbox`)."""
        if bbox is None:
            return colorize(self.value(), self.weight(), vmax, vmin=vmin)
        x0, y0, x1, y1 = (int(v) for v in bbox)
        return colorize(self._grid.value((x0, y0, x1, y1)), self._grid.acc[y0:y1, x0:x1, 1], vmax, vmin=vmin)

    def color_scale(self) -> tuple[float, float]:
        """``(vmin, vmax)`` of :meth:`to_bgr`'s default scale over everything observed."""
        b = self.observed_bbox()
        if b is None:
            return 0.0, 1.0
        return color_scale(self._grid.value(b), self._grid.acc[b[1] : b[3], b[0] : b[2], 1])

    # -- persistence ----------------------------------------------------------------------

    def save(
        self, path: str | Path, extra: dict | None = None, maps: dict[str, WallMap] | None = None
    ) -> Path:
        """Write the map (and ``extra`` JSON-able metadata, and further ``maps`` by name, e.g. the
        depth bands) atomically into one ``.npz``."""
        meta = {
            "format": MAP_FORMAT,
            "version": MAP_VERSION,
            "geometry": self.geometry.to_dict(),
            "rule": self.rule,
            "n_frames": self.n_frames,
            "first_timestamp_s": self.first_timestamp_s,
            "last_timestamp_s": self.last_timestamp_s,
            "extra": extra or {},
            "maps": {
                k: {"geometry": m.geometry.to_dict(), "rule": m.rule, "n_frames": m.n_frames}
                for k, m in (maps or {}).items()
            },
        }
        text = json.dumps(meta)
        more = {f"map_{k}": m._grid.acc for k, m in (maps or {}).items()}

        def _write(p: Path) -> None:
            with open(p, "wb") as f:
                np.savez_compressed(f, acc=self._grid.acc, meta=np.array(text), **more)

        return atomic_write(path, _write)

    @classmethod
    def load(cls, path: str | Path) -> tuple[WallMap, dict]:
        """Read a saved map; returns ``(map, extra)``.  ``ScanError`` names what is wrong."""
        m, extra, _ = cls.load_all(path)
        return m, extra

    @classmethod
    def load_all(cls, path: str | Path) -> tuple[WallMap, dict, dict[str, WallMap]]:
        """Read a saved map with the further maps saved beside it: ``(map, extra, maps)``."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                if "acc" not in z.files or "meta" not in z.files:
                    raise ScanError(
                        f"saved map {path} is corrupt: missing {sorted({'acc', 'meta'} - set(z.files))}"
                    )
                acc = z["acc"]
                meta = json.loads(str(z["meta"]))
                more = {k[4:]: z[k] for k in z.files if k.startswith("map_")}
        except FileNotFoundError:
            raise ScanError(f"saved map {path} not found") from None
        except ScanError:
            raise
        except Exception as e:  # bad zip, truncated file, bad JSON
            raise ScanError(f"saved map {path} is corrupt: {e}") from None
        if not isinstance(meta, dict) or meta.get("format") != MAP_FORMAT:
            raise ScanError(f"saved map {path} is not an {MAP_FORMAT} file")
        if meta.get("version") != MAP_VERSION:
            raise ScanError(f"saved map {path}: version {meta.get('version')!r} is not {MAP_VERSION}")
        m = cls._from_saved(path, meta, acc, "")
        maps_meta = meta.get("maps") or {}
        if not isinstance(maps_meta, dict) or set(maps_meta) != set(more):
            raise ScanError(f"saved map {path} is corrupt: its further maps do not match their index")
        maps = {k: cls._from_saved(path, maps_meta[k], more[k], f" (map {k!r})") for k in sorted(more)}
        return m, meta.get("extra") or {}, maps

    @classmethod
    def _from_saved(cls, path, meta: dict, acc: np.ndarray, what: str) -> WallMap:
        try:
            g = meta["geometry"]
            geometry = MapGeometry(tuple(g["rect_mm"]), float(g["mm_per_px"]))
            rule = _check_rule(meta["rule"])
        except (KeyError, TypeError, ValueError, ConfigError) as e:
            raise ScanError(f"saved map {path}{what} is corrupt: bad geometry or rule ({e})") from None
        expected = (*geometry.shape, 4)
        if acc.dtype != np.float32 or acc.shape != expected:
            raise ScanError(
                f"saved map {path}{what} is corrupt: accumulators {acc.shape} {acc.dtype}, expected {expected} float32"
            )
        if not np.all(np.isfinite(acc)):
            raise ScanError(f"saved map {path}{what} is corrupt: NaN or infinite values")
        if np.any(acc[..., 1] < 0) or np.any(acc[..., 3] < -_EPS):
            raise ScanError(f"saved map {path}{what} is corrupt: negative weights")
        m = cls(geometry, rule)
        m._grid.acc = np.ascontiguousarray(acc)
        m._grid.n_frames = int(meta.get("n_frames", 0))
        m._grid.recompute_bbox()
        m.first_timestamp_s = meta.get("first_timestamp_s")
        m.last_timestamp_s = meta.get("last_timestamp_s")
        return m


def add_to_maps(
    maps: list[WallMap],
    images: np.ndarray,
    wall_from_image: np.ndarray,
    weight: np.ndarray,
    depths_mm: np.ndarray | None = None,
    timestamp_s: float | None = None,
) -> bool:
    """:meth:`WallMap.add` of ``images[k]`` ``(K, H, W)`` float32 (and ``depths_mm[k]``) into
    ``maps[k]``, one warp per group of maps on one grid (the same result as K adds, cheaper).
    Returns ``False`` if the images lie outside any of the maps."""
    images = np.asarray(images, np.float32)
    if images.ndim != 3 or images.shape[0] != len(maps):
        raise GeometryError(f"images {images.shape} must be ({len(maps)}, H, W), one per map")
    if depths_mm is not None:
        depths_mm = np.asarray(depths_mm, np.float32)
        if depths_mm.shape != images.shape:
            raise GeometryError(f"depths {depths_mm.shape} must be {images.shape}")
    wall_from_image = np.asarray(wall_from_image, np.float64)
    groups: list[list[int]] = []
    for k, m in enumerate(maps):
        for grp in groups:
            if maps[grp[0]].geometry == m.geometry and maps[grp[0]].rule == m.rule:
                grp.append(k)
                break
        else:
            groups.append([k])
    ok = True
    for grp in groups:
        g = maps[grp[0]].geometry
        done = _add_grids(
            [maps[k]._grid for k in grp],
            images[grp],
            g.map_from_wall @ wall_from_image,
            weight,
            None if depths_mm is None else depths_mm[grp],
        )
        ok &= done
        if done and timestamp_s is not None:
            for k in grp:
                maps[k].last_timestamp_s = float(timestamp_s)
                if maps[k].first_timestamp_s is None:
                    maps[k].first_timestamp_s = float(timestamp_s)
    return ok


class TwoFrameFusion(_Fused):
    """The paper's two-frame fusion, in the projector's image (scaled by ``scale``, plus a margin).

    Args:
        projector_size: ``(width, height)`` of the projector image in px.
        rule: fusion rule.
        scale: canvas px per projector px (0.25: a 1920 x 1080 projector gives a 480 x 270 core).
        margin: extra canvas on each side, as a fraction of the projector image, so that content
            just outside the picture is not lost at once.
        interpolation: ``cv2.INTER_LINEAR`` (the paper's ``warpPerspective``) or ``INTER_CUBIC``.
    """

    def __init__(
        self,
        projector_size: tuple[int, int] = (1920, 1080),
        rule: str = "mean",
        scale: float = 0.25,
        margin: float = 0.25,
        interpolation: int = cv2.INTER_LINEAR,
    ):
        pw, ph = projector_size
        self.projector_size = (int(pw), int(ph))
        self.scale = float(scale)
        self.margin = float(margin)
        self.interpolation = interpolation
        cw = int(round(pw * scale * (1 + 2 * margin)))
        ch = int(round(ph * scale * (1 + 2 * margin)))
        s = self.scale
        self.canvas_from_projector = np.array(
            [
                [s, 0.0, margin * pw * s + 0.5 * s - 0.5],
                [0.0, s, margin * ph * s + 0.5 * s - 0.5],
                [0, 0, 1.0],
            ]
        )
        self.projector_from_canvas = np.linalg.inv(self.canvas_from_projector)
        self._grid = _Grid((ch, cw), rule)
        self.last_timestamp_s: float | None = None
        #: the last ``projector_now_from_projector_prev`` applied (for drift accounting)
        self.last_advance: np.ndarray | None = None
        self.n_advances = 0

    def advance(self, projector_now_from_projector_prev: np.ndarray) -> None:
        """Warp the fused image of the previous frame into the current projector frame."""
        m = normalize_homography(projector_now_from_projector_prev)
        self.last_advance = m
        self.n_advances += 1
        canvas_now_from_prev = self.canvas_from_projector @ m @ self.projector_from_canvas
        ch, cw = self._grid.shape
        self._grid.acc = cv2.warpPerspective(
            self._grid.acc,
            canvas_now_from_prev,
            (cw, ch),
            flags=self.interpolation,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0, 0, 0, 0),
        )
        if self.interpolation != cv2.INTER_LINEAR:
            np.maximum(self._grid.acc[..., 1], 0.0, out=self._grid.acc[..., 1])

    def add(
        self,
        image: np.ndarray,
        projector_from_image: np.ndarray,
        weight: np.ndarray,
        depth_mm: np.ndarray | None = None,
        timestamp_s: float | None = None,
    ) -> bool:
        """Fuse the current sensed image, placed by equation 5's ``projector_from_image`` (3x3)."""
        ok = self._grid.add(image, self.canvas_from_projector @ projector_from_image, weight, depth_mm)
        if ok and timestamp_s is not None:
            self.last_timestamp_s = float(timestamp_s)
        return ok

    def value(self) -> np.ndarray:
        """``(Hc, Wc)`` fused response on the canvas."""
        return self._grid.value()

    def projector_image(self, vmax: float | None = None) -> np.ndarray:
        """``(H, W, 3)`` uint8: the fused image in projector pixels, to send as is (the paper)."""
        img = colorize(self._grid.value(), self._grid.weight(), vmax)
        pw, ph = self.projector_size
        return cv2.warpPerspective(img, self.projector_from_canvas, (pw, ph), flags=cv2.INTER_LINEAR)

    def to_wall_map(self, geometry: MapGeometry, wall_from_projector: np.ndarray) -> WallMap:
        """Resample the fused canvas into a :class:`WallMap` (for detection and saving)."""
        map_from_canvas = geometry.map_from_wall @ wall_from_projector @ self.projector_from_canvas
        h, w = geometry.shape
        out = WallMap(geometry, self.rule)
        out._grid.acc = cv2.warpPerspective(
            self._grid.acc, map_from_canvas, (w, h), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0, 0)
        )
        out._grid.n_frames = self.n_frames
        out._grid.recompute_bbox()
        out.last_timestamp_s = self.last_timestamp_s
        return out

    def seed_from_map(self, wall_map: WallMap, projector_from_wall: np.ndarray) -> None:
        """Start from a saved wall map seen through the current ``projector_from_wall``."""
        canvas_from_map = self.canvas_from_projector @ projector_from_wall @ wall_map.geometry.wall_from_map
        ch, cw = self._grid.shape
        if wall_map.rule != self.rule:
            raise ConfigError(f"saved map uses rule {wall_map.rule!r}, the fusion {self.rule!r}")
        self._grid.acc = cv2.warpPerspective(
            wall_map._grid.acc, canvas_from_map, (cw, ch), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0, 0)
        )


def interframe_homography(
    points_prev_px: dict[int, np.ndarray], points_now_px: dict[int, np.ndarray], min_points: int = 8
) -> np.ndarray:
    """``camera_now_from_camera_prev`` by DLT on the wall tags' corners seen in both frames (paper).

    Args:
        points_prev_px, points_now_px: ``{tag id: (4, 2) camera px}`` of the two frames.
        min_points: fewest common corners accepted (8 = two tags).

    Raises:
        GeometryError: too few common corners, or a degenerate set.
    """
    common = sorted(set(points_prev_px) & set(points_now_px))
    if 4 * len(common) < min_points:
        raise GeometryError(
            f"only {4 * len(common)} wall-tag corners are common to both frames (need {min_points})"
        )
    prev = np.vstack([as_points2(points_prev_px[i], f"tag {i} corners") for i in common])
    now = np.vstack([as_points2(points_now_px[i], f"tag {i} corners") for i in common])
    return estimate_homography(prev, now)


def color_scale(value: np.ndarray, weight: np.ndarray, min_weight: float = 1e-3) -> tuple[float, float]:
    """``(vmin, vmax)`` of :func:`colorize`'s default scale: the 5th and 99.5th percentiles of
    the observed pixels (``(0, 1)`` when none is)."""
    v = np.asarray(value, np.float32)
    seen = np.asarray(weight) > min_weight
    if not seen.any():
        return 0.0, 1.0
    lo, hi = np.percentile(v[seen], [5.0, 99.5])
    return float(lo), float(hi)


def colorize(
    value: np.ndarray,
    weight: np.ndarray,
    vmax: float | None = None,
    min_weight: float = 1e-3,
    vmin: float | None = None,
) -> np.ndarray:
    """False-colour ``(H, W, 3)`` uint8 of a fused response (inferno; black = no light, unobserved).

    ``vmax`` / ``vmin`` default to the 99.5th / 5th percentile of the observed pixels
    (:func:`color_scale`).
    """
    v = np.asarray(value, np.float32)
    if v.ndim != 2 or np.shape(weight) != v.shape:
        raise GeometryError(
            f"value and weight must be equal (H, W) arrays, got {v.shape} and {np.shape(weight)}"
        )
    seen = np.asarray(weight) > min_weight
    if vmax is None or vmin is None:
        lo, hi = color_scale(v, weight, min_weight)
        vmax = hi if vmax is None else vmax
        vmin = lo if vmin is None else vmin
    span = max(vmax - vmin, 1e-6)
    u8 = np.clip((v - vmin) * (255.0 / span), 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO)
    out[~seen] = 0
    return out
