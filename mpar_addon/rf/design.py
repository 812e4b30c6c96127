"""Scan versus design: RF detections matched with the as-designed elements of the model.

A :class:`DesignedElement` is an element of the design projected on the wall (``(N, 2)`` wall mm,
or ``(N, 3)`` with z < 0 behind the face); :func:`compare_with_design` pairs detections
(:class:`~mpar_addon.rf.detections.Detection`) with them and reports what matches, what is
displaced, what was found but not designed and what was designed but not found, as a
:class:`Comparison`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError
from .detections import Detection, polyline_distance, sample_segment

__all__ = ["DesignedElement", "Comparison", "compare_with_design"]


@dataclass(frozen=True)
class DesignedElement:
    """An as-designed element from the model, projected on the wall.

    ``points_mm``: ``(N, 2)`` wall mm, or ``(N, 3)`` with z < 0 behind the face (depth = -z);
    ``kind`` ``"line"`` (a run's centreline) or ``"point"``.
    """

    name: str
    points_mm: np.ndarray
    kind: str = "line"
    guid: str | None = None
    radius_mm: float | None = None

    def __post_init__(self):
        p = np.asarray(self.points_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3) or len(p) < 1 or not np.all(np.isfinite(p)):
            raise GeometryError(
                f"designed element {self.name!r}: points_mm must be finite (N, 2|3), got {p.shape}"
            )
        object.__setattr__(self, "points_mm", p)

    @property
    def points_2d(self) -> np.ndarray:
        return self.points_mm[:, :2]

    @property
    def depth_mm(self) -> float | None:
        return float(-self.points_mm[:, 2].mean()) if self.points_mm.shape[1] == 3 else None


@dataclass(frozen=True)
class Comparison:
    """How one detection and/or one designed element agree.

    ``status``: ``"agrees"`` (within tolerance), ``"offset"`` (matched, but off by more than the
    tolerance), ``"unexpected"`` (detected, not in the model), ``"missing"`` (in the model, in the
    scanned area, not detected), ``"not_scanned"`` (in the model, outside the scanned area).
    """

    status: str
    detection: Detection | None
    element: DesignedElement | None
    offset_mm: float = float("nan")
    angle_deg: float = float("nan")
    depth_diff_mm: float = float("nan")

    @property
    def is_disagreement(self) -> bool:
        """``"missing"``, ``"offset"`` or ``"unexpected"`` (what an issue report is made of)."""
        return self.status in ("missing", "offset", "unexpected")

    @property
    def element_guid(self) -> str | None:
        """The designed element's GlobalId, if matched or missing and the design gave one."""
        return self.element.guid if self.element is not None else None

    @property
    def position_mm(self) -> np.ndarray:
        """``(2,)`` wall mm where it is: the detection's centre, else the designed element's
        (its points' mean)."""
        if self.detection is not None:
            return self.detection.center_mm
        return self.element.points_2d.mean(axis=0)

    @property
    def points_mm(self) -> np.ndarray:
        """``(N, 2)`` wall mm: the detection's ends (or centre), else the designed element's points."""
        return self.detection.points_mm if self.detection is not None else self.element.points_2d

    @property
    def depth_mm(self) -> float:
        """Depth of the centre behind the wall face (mm): the detection's (near surface + radius,
        or the near surface if the radius is unknown), else the designed element's; NaN if unknown."""
        if self.detection is not None:
            d = self.detection
            return d.center_depth_mm if math.isfinite(d.radius_mm) else d.depth_mm
        return self.element.depth_mm if self.element.depth_mm is not None else float("nan")

    def to_dict(self) -> dict:
        def r(x):
            return None if not math.isfinite(x) else round(float(x), 2)

        return {
            "status": self.status,
            "detection": self.detection.id if self.detection else None,
            "element": self.element.name if self.element else None,
            "element_guid": self.element_guid,
            "offset_mm": r(self.offset_mm),
            "angle_deg": r(self.angle_deg),
            "depth_diff_mm": r(self.depth_diff_mm),
            "position_mm": [round(float(v), 2) for v in self.position_mm],
            "depth_mm": r(self.depth_mm),
        }


def compare_with_design(
    detections: list[Detection],
    designed: list[DesignedElement],
    scanned=None,
    tol_mm: float = 25.0,
    tol_deg: float = 10.0,
    match_mm: float = 120.0,
    match_deg: float = 30.0,
) -> list[Comparison]:
    """Match detections with designed elements (greedy by distance, one to one).

    Args:
        detections: from :func:`detect`.
        designed: as-designed elements on this wall.
        scanned: optional callable ``(N, 2) wall mm -> (N,) bool``: inside the scanned area.  An
            undetected designed element is ``"missing"`` if half its length or 150 mm of it was
            scanned, else ``"not_scanned"``.  ``None``: everything counts as scanned.
        tol_mm, tol_deg: within these a match ``"agrees"``, beyond it is an ``"offset"``.
        match_mm, match_deg: farther than this, the two are unrelated.
    """
    pairs = []
    for i, det in enumerate(detections):
        samples = sample_segment(det.points_mm, 5.0)
        for j, el in enumerate(designed):
            if el.kind != det.kind:
                continue
            if det.kind == "line":
                el_pts = el.points_2d
                dist = float(polyline_distance(samples, el_pts).mean())
                # direction of the designed run near the detection: its closest segment
                seg_angle = _closest_segment_angle(el_pts, det.center_mm)
                ang = abs(((det.angle_deg - seg_angle) + 90.0) % 180.0 - 90.0)
                if ang > match_deg:
                    continue
            else:
                dist = float(polyline_distance(det.points_mm, el.points_2d)[0])
                ang = float("nan")
            if dist <= match_mm:
                pairs.append((dist, i, j, ang))
    pairs.sort(key=lambda p: (p[0], p[1], p[2]))
    used_d, used_e = set(), set()
    out: list[Comparison] = []
    for dist, i, j, ang in pairs:
        if i in used_d or j in used_e:
            continue
        used_d.add(i)
        used_e.add(j)
        det, el = detections[i], designed[j]
        ok = dist <= tol_mm and (det.kind != "line" or ang <= tol_deg)
        # the design gives centres: compare the detection's centre depth (near surface + radius)
        det_depth = det.center_depth_mm if math.isfinite(det.radius_mm) else det.depth_mm
        dd = det_depth - el.depth_mm if el.depth_mm is not None else float("nan")
        out.append(Comparison("agrees" if ok else "offset", det, el, dist, ang, dd))
    for i, det in enumerate(detections):
        if i not in used_d:
            out.append(Comparison("unexpected", det, None))
    for j, el in enumerate(designed):
        if j in used_e:
            continue
        status = "missing"
        if scanned is not None:
            samples = sample_segment(el.points_2d, 5.0)
            inside = np.asarray(scanned(samples), bool)
            length = (
                float(np.sum(np.linalg.norm(np.diff(el.points_2d, axis=0), axis=1)))
                if len(samples) > 1
                else 0.0
            )
            # missing only where enough of it was scanned to have been seen
            if inside.mean() * length < min(0.5 * length, 150.0) or not inside.any():
                status = "not_scanned"
        out.append(Comparison(status, None, el))
    return out


def _closest_segment_angle(polyline: np.ndarray, p: np.ndarray) -> float:
    if len(polyline) == 1:
        return 0.0
    best, ang = np.inf, 0.0
    for a, b in zip(polyline[:-1], polyline[1:], strict=True):
        d = float(polyline_distance(p[None], np.array([a, b]))[0])
        if d < best:
            best = d
            u = b - a
            ang = math.degrees(math.atan2(u[1], u[0])) % 180.0
    return ang
