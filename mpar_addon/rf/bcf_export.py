"""Scan-versus-design disagreements as BCF topics (BCF 2.1 or 3.0, through IfcOpenShell's ``bcf`` library).

Each :class:`~mpar_addon.rf.design.Comparison` that is ``missing``, ``offset`` or ``unexpected``
becomes one topic: a title and description with the figures, labels (the status, ``MPAR scan``),
one viewpoint -- a perspective camera at the observer's eye looking at the disagreement at its
depth behind the face, the element's GlobalId (and the written-back detection's, when there is
one) as the selected component -- and a snapshot PNG: the wall preview of the disagreement's
region (the scan's overlay: fused map, detections, the design dashed) with the topic's items
framed.  ``agrees`` and ``not_scanned`` make no topic.  BCF tools (Bonsai's BCF panel, BIMcollab,
Solibri, ...) open the file, put the camera at the eye and select the element in the model.

Coordinates: the viewpoint is in the model's world, metres (BCF's), through the
:class:`~mpar_addon.wall.WallFrame` that places wall mm in it; the eye is in wall mm (x right,
y up, z out of the face into the room).

The file is written atomically (a temporary file beside it, then a rename): a folder that cannot
be written, or a failure while writing, leaves whatever was there before and no partial file.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError, GeometryError, ScanError
from ..fileio import atomic_write
from ..overlay import Overlay, Polyline, draw_overlay
from ..wall import WallFrame
from .design import Comparison

__all__ = [
    "DISAGREEMENTS",
    "SIM_WALL_FRAME",
    "Disagreement",
    "disagreements",
    "viewpoint_camera",
    "render_snapshot",
    "write_bcf",
    "export_pipeline_bcf",
    "guids_from_records",
    "is_ifc_guid",
]

#: The comparison statuses that become a topic.
DISAGREEMENTS = ("missing", "offset", "unexpected")

#: Distance of the default eye from the wall (mm) when no observer is given: straight in front
#: of the disagreement, at its height -- where someone checking it would stand.
DEFAULT_EYE_DISTANCE_MM = 1500.0

#: The world of a wall that no model places (the simulated one): origin at the wall's (0, 0),
#: x along it = world X, y up = world Z, the room on the world's -Y side; metres.
SIM_WALL_FRAME = WallFrame.vertical([0.0, 0.0, 0.0], [0.0, -1.0])

#: Topic GUIDs are name-based UUIDs in this namespace, so that the same disagreement exported
#: again gets the same topic (a BCF server or Bonsai then updates it instead of adding a copy).
_NAMESPACE = uuid.UUID("6f0b7d3e-6a52-4f0e-9d55-2f7f5b0c1a11")

_SNAPSHOT_SIZE_PX = (640, 480)
_HIGHLIGHT = (0, 230, 255)  # BGR yellow: the frame around the topic's items


@dataclass(frozen=True)
class Disagreement:
    """One topic's content, in wall mm.

    Attributes:
        status: ``"missing"``, ``"offset"`` or ``"unexpected"``.
        title, description: the topic's text.
        target_mm: ``(3,)`` the point the viewpoint looks at: the disagreement's centre on the
            face, at its depth behind it (z = -depth; 0 when the depth is unknown).
        items_mm: the polylines (each ``(N, 2)`` wall mm) of the detection and / or the element.
        guids: the selected components' IFC GlobalIds (the element's; the written-back
            detection's), possibly empty; a guid that is not an IFC GlobalId is left out.
        key: a stable text naming the disagreement (status, detection id, element): the topic's
            GUID derives from it.
    """

    status: str
    title: str
    description: str
    target_mm: np.ndarray
    items_mm: tuple
    guids: tuple
    key: str

    def region_mm(
        self, pad_mm: float = 120.0, min_size_mm: float = 400.0
    ) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` wall mm around the items, padded, at least ``min_size_mm`` on a
        side and of the snapshot's 4:3 aspect."""
        pts = np.vstack(self.items_mm)
        lo, hi = pts.min(axis=0) - pad_mm, pts.max(axis=0) + pad_mm
        c, size = (lo + hi) / 2, np.maximum(hi - lo, min_size_mm)
        aspect = _SNAPSHOT_SIZE_PX[0] / _SNAPSHOT_SIZE_PX[1]
        w, h = max(size[0], size[1] * aspect), max(size[1], size[0] / aspect)
        return (c[0] - w / 2, c[1] - h / 2, c[0] + w / 2, c[1] + h / 2)


def _fmt(x: float, unit: str = " mm", digits: int = 0) -> str:
    return f"{x:.{digits}f}{unit}" if math.isfinite(x) else "unknown"


def _polyline_midpoint(points: np.ndarray) -> np.ndarray:
    """The point halfway along a polyline ``(N, 2)`` (its only point when N = 1)."""
    if len(points) == 1:
        return points[0].copy()
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    half, acc = 0.5 * float(seg.sum()), 0.0
    for a, b, s in zip(points[:-1], points[1:], seg, strict=True):
        if acc + s >= half and s > 0:
            return a + (b - a) * ((half - acc) / s)
        acc += s
    return points[-1].copy()


_GUID_CHARS = frozenset("0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_$")


def is_ifc_guid(text: str | None) -> bool:
    """An IFC GlobalId: 22 characters of IFC's base-64 alphabet (what BCF's ``IfcGuid`` takes)."""
    return bool(text) and len(text) == 22 and set(text) <= _GUID_CHARS


def disagreements(
    comparisons: list[Comparison], detection_guids: dict[str, str] | None = None
) -> list[Disagreement]:
    """The comparisons that disagree, as topic contents, in comparison order.

    Args:
        comparisons: from :func:`~mpar_addon.rf.design.compare_with_design` (or
            ``ScanPipeline.comparisons()``).
        detection_guids: detection id -> GlobalId of the element the write-back made of it
            (``ScanPipeline.bim_save``'s records), selected beside the designed element.
    """
    detection_guids = detection_guids or {}
    out = []
    for c in comparisons:
        if c.status not in DISAGREEMENTS:
            continue
        det, el = c.detection, c.element
        items, guids = [], []
        # only real GlobalIds are selected: a BCF tool refuses any other IfcGuid (the
        # description still names the element's)
        if el is not None:
            items.append(el.points_2d)
            if is_ifc_guid(el.guid):
                guids.append(el.guid)
        if det is not None:
            items.append(det.points_mm)
            if is_ifc_guid(detection_guids.get(det.id)):
                guids.append(detection_guids[det.id])
        if c.status == "missing":
            depth = el.depth_mm if el.depth_mm is not None else float("nan")
            centre = _polyline_midpoint(el.points_2d)
            title = f"Missing: {el.name}"
            description = (
                f"The designed {el.name} (GlobalId {el.guid or 'none'}, depth {_fmt(depth)}) lies in "
                "the scanned area, but the RF scan found nothing there."
            )
            key = f"missing|{el.guid or el.name}"
        elif c.status == "offset":
            depth = det.depth_mm
            centre = det.center_mm
            title = f"Offset: {el.name}, {c.offset_mm:.0f} mm from its design"
            description = (
                f"The RF scan found {el.name} (detection {det.id}, depth {_fmt(det.depth_mm)}, "
                f"confidence {det.confidence:.2f}) {c.offset_mm:.0f} mm from its designed place"
                + (f", {c.angle_deg:.1f} deg off its direction" if math.isfinite(c.angle_deg) else "")
                + (
                    f", {abs(c.depth_diff_mm):.0f} mm {'deeper' if c.depth_diff_mm > 0 else 'shallower'} than designed"
                    if math.isfinite(c.depth_diff_mm)
                    else ""
                )
                + f" (GlobalId {el.guid or 'none'})."
            )
            key = f"offset|{el.guid or el.name}"
        else:
            depth = det.depth_mm
            centre = det.center_mm
            what = f"a {det.length_mm:.0f} mm run" if det.kind == "line" else "a compact target"
            title = f"Unexpected: {what} at depth {_fmt(det.depth_mm)} ({det.id})"
            description = (
                f"The RF scan found {what} (detection {det.id}, depth {_fmt(det.depth_mm)}, "
                f"confidence {det.confidence:.2f}, signal-to-noise {det.snr:.1f}) that matches no "
                "designed element."
            )
            key = f"unexpected|{det.id}|{np.round(det.center_mm).astype(int).tolist()}"
        z = -depth if math.isfinite(depth) else 0.0
        target = np.array([float(centre[0]), float(centre[1]), z])
        out.append(Disagreement(c.status, title, description, target, tuple(items), tuple(guids), key))
    return out


def viewpoint_camera(
    wall_frame: WallFrame, eye_wall_mm, target_wall_mm, fov_deg: float = 60.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A BCF perspective camera at the eye, looking at the target.

    Args:
        wall_frame: places wall mm in the model's world (metres).
        eye_wall_mm: ``(3,)`` the observer's eye, wall mm (z > 0: in front of the face).
        target_wall_mm: ``(3,)`` what it looks at, wall mm.
        fov_deg: field of view; BCF 2.1 limits it to 45..60 degrees, so it is clipped there.

    Returns:
        ``(position_m (3,), direction (3,) unit, up (3,) unit, fov_deg)`` in world coordinates;
        ``up`` is the wall's y axis made perpendicular to the direction.
    """
    eye = np.asarray(eye_wall_mm, np.float64).reshape(-1)
    target = np.asarray(target_wall_mm, np.float64).reshape(-1)
    if eye.shape != (3,) or target.shape != (3,) or not np.all(np.isfinite(np.r_[eye, target])):
        raise GeometryError(
            f"eye and target must be finite 3-vectors in wall mm, got {np.shape(eye_wall_mm)} and {np.shape(target_wall_mm)}"
        )
    if eye[2] <= 0:
        raise GeometryError(f"the eye must be in front of the wall (z > 0 wall mm), got z = {eye[2]:.0f} mm")
    pos, tgt = wall_frame.to_world_m(np.stack([eye, target]))
    d = tgt - pos
    direction = d / np.linalg.norm(d)
    up = wall_frame.y_axis - direction * float(wall_frame.y_axis @ direction)
    if np.linalg.norm(up) < 1e-6:  # looking straight up or down the wall: the wall's x for up
        up = np.cross(direction, wall_frame.x_axis)
    up = up / np.linalg.norm(up)
    return pos, direction, up, float(np.clip(fov_deg, 45.0, 60.0))


def render_snapshot(
    overlay: Overlay | None, d: Disagreement, size_px: tuple[int, int] = _SNAPSHOT_SIZE_PX
) -> np.ndarray:
    """The wall preview of ``d``'s region: ``overlay`` (wall mm) drawn straight on, the topic's
    items framed in yellow, the title across the top.

    Returns:
        ``(H, W, 3)`` uint8 BGR, ``size_px = (W, H)``.
    """
    w, h = int(size_px[0]), int(size_px[1])
    x0, y0, x1, y1 = d.region_mm()
    s = w / (x1 - x0)  # px per mm (the region has the image's aspect)
    px_from_wall = np.array([[s, 0.0, -s * x0], [0.0, -s, s * y1], [0.0, 0.0, 1.0]])
    canvas = np.full((h, w, 3), 24, np.uint8)  # not black: black is "not scanned" on the map
    if overlay is not None:
        draw_overlay(overlay, px_from_wall, canvas)
    items = np.vstack(d.items_mm)
    lo, hi = items.min(axis=0) - 30.0, items.max(axis=0) + 30.0
    frame = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    draw_overlay(
        Overlay([Polyline(frame, _HIGHLIGHT, 3.0 / s, closed=True, dashed=True)]), px_from_wall, canvas
    )
    cv2.rectangle(canvas, (0, 0), (w, 26), (0, 0, 0), -1)
    cv2.putText(canvas, d.title[:70], (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(
        canvas,
        f"{x1 - x0:.0f} mm wide",
        (8, h - 10),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (200, 200, 200),
        1,
        cv2.LINE_AA,
    )
    return canvas


def _check_target(path: Path) -> None:
    """Refuse, before anything is made, a target whose folder cannot hold it."""
    if path.suffix.lower() not in (".bcf", ".bcfzip"):
        raise ConfigError(f"BCF file {path} must end in .bcf or .bcfzip")
    if path.is_dir():
        raise ScanError(f"BCF target {path} is a folder, not a file")
    folder = path.parent
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ScanError(f"BCF target folder {folder} cannot be made: {probe} is a file")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ScanError(f"BCF target folder {probe} is not writable")


def write_bcf(
    path: str | Path,
    comparisons: list[Comparison],
    wall_frame: WallFrame,
    overlay: Overlay | None = None,
    eye_wall_mm=None,
    detection_guids: dict[str, str] | None = None,
    project_name: str = "MPAR RF scan",
    author: str = "MPAR",
    model_path: str | None = None,
    scan_time_utc: str | None = None,
    version: str = "2.1",
) -> list[Disagreement]:
    """Write the disagreements of ``comparisons`` as a BCF file (``.bcf`` / ``.bcfzip``).

    Args:
        path: the BCF file, replaced atomically.
        comparisons: scan versus design (:func:`~mpar_addon.rf.design.compare_with_design`).
        wall_frame: places wall mm in the model's world (the viewpoints are in world metres).
        overlay: the wall content the snapshots show (``ScanPipeline.overlay()``); ``None``:
            the topic's items alone.
        eye_wall_mm: ``(3,)`` the observer's eye (wall mm) shared by every viewpoint;
            ``None``: for each topic, straight in front of it at its height,
            :data:`DEFAULT_EYE_DISTANCE_MM` from the wall.
        detection_guids: detection id -> GlobalId written back for it (selected as well).
        project_name, author: the BCF project's name, the topics' author.
        model_path: the IFC model the GlobalIds refer to, named in each topic's header.
        scan_time_utc: ISO time of the scan (``...Z``), the topics' creation date; ``None``: now.
        version: ``"2.1"`` (read by every BCF tool) or ``"3.0"`` (with its extensions: the
            topic type, status and labels used).

    Returns:
        the disagreements written, one per topic, in topic order (none: a file without topics).

    Raises:
        ConfigError: ``path`` does not end in ``.bcf`` / ``.bcfzip``; an unknown ``version``.
        ScanError: the target folder cannot be written (nothing is written), or the library
            is missing.
    """
    path = Path(path)
    if version not in ("2.1", "3.0"):
        raise ConfigError(f"BCF version must be 2.1 or 3.0, got {version!r}")
    _check_target(path)
    v3 = version == "3.0"
    try:
        import importlib

        from xsdata.models.datatype import XmlDateTime

        pkg = "bcf.v3" if v3 else "bcf.v2"
        mdl = importlib.import_module(f"{pkg}.model")
        BcfXml = importlib.import_module(f"{pkg}.bcfxml").BcfXml
        TopicHandler = importlib.import_module(f"{pkg}.topic").TopicHandler
        visinfo = importlib.import_module(f"{pkg}.visinfo")
    except ImportError as e:
        raise ScanError(f"BCF export needs the bcf-client package ({e})") from None
    eye = None if eye_wall_mm is None else np.asarray(eye_wall_mm, np.float64).reshape(-1)
    if eye is not None and (eye.shape != (3,) or not np.all(np.isfinite(eye))):
        raise GeometryError(f"eye_wall_mm must be a finite 3-vector, got shape {np.shape(eye_wall_mm)}")
    when = _dt.datetime.now(_dt.UTC).replace(microsecond=0)
    if scan_time_utc:
        try:
            when = _dt.datetime.fromisoformat(scan_time_utc.replace("Z", "+00:00"))
        except ValueError:
            raise ConfigError(f"scan_time_utc {scan_time_utc!r} is not an ISO time") from None
    created = XmlDateTime.from_datetime(when)
    found = disagreements(comparisons, detection_guids)
    project = BcfXml.create_new(project_name)
    project.project_info.project.project_id = str(uuid.uuid5(_NAMESPACE, f"project|{project_name}"))
    if v3:  # 3.0 declares the topic types, statuses and labels a file uses
        project.extensions = mdl.Extensions(
            topic_types=mdl.ExtensionsTopicTypes(topic_type=["Issue"]),
            topic_statuses=mdl.ExtensionsTopicStatuses(topic_status=["Open"]),
            topic_labels=mdl.ExtensionsTopicLabels(topic_label=[*DISAGREEMENTS, "MPAR scan"]),
            users=mdl.ExtensionsUsers(user=[author]),
        )
    for i, d in enumerate(found):
        guid = str(uuid.uuid5(_NAMESPACE, f"{project_name}|{d.key}"))
        labels = [d.status, "MPAR scan"]
        topic = mdl.Topic(
            guid=guid, title=d.title, description=d.description, creation_author=author,
            creation_date=created, topic_type="Issue", topic_status="Open", index=i + 1,
            labels=mdl.TopicLabels(label=labels) if v3 else labels,
        )  # fmt: skip
        header = None
        if model_path:
            name, ref = Path(model_path).name, str(model_path)
            header = (
                mdl.Header(files=mdl.HeaderFiles(file=[mdl.File(filename=name, reference=ref)]))
                if v3
                else mdl.Header(file=[mdl.HeaderFile(filename=name, reference=ref)])
            )
        handler = TopicHandler(topic_dir=Path(guid))
        handler.markup = mdl.Markup(header=header, topic=topic)
        project.topics[guid] = handler
        topic_eye = (
            eye if eye is not None else np.array([d.target_mm[0], d.target_mm[1], DEFAULT_EYE_DISTANCE_MM])
        )
        pos, direction, up, fov = viewpoint_camera(wall_frame, topic_eye, d.target_mm)
        components = visinfo.build_components(*d.guids)
        for comp in components.selection.component:
            comp.originating_system = "MPAR"
        if not d.guids:  # nothing in the model to select (an unexpected find not written back)
            components.selection = None
        info = mdl.VisualizationInfo(
            guid=str(uuid.uuid5(_NAMESPACE, f"{guid}|viewpoint")),
            components=components,
            perspective_camera=visinfo.build_camera_from_vectors(
                pos.tolist(), direction.tolist(), up.tolist()
            ),
        )
        info.perspective_camera.field_of_view = fov
        if v3:  # 3.0 also says the picture's shape
            info.perspective_camera.aspect_ratio = _SNAPSHOT_SIZE_PX[0] / _SNAPSHOT_SIZE_PX[1]
        ok, png = cv2.imencode(".png", render_snapshot(overlay, d))
        if not ok:
            raise ScanError(f"snapshot of {d.title!r} cannot be encoded")
        handler.add_visinfo_handler(
            visinfo.VisualizationInfoHandler(info, snapshot=png.tobytes()), "snapshot.png"
        )
    try:
        atomic_write(path, lambda tmp: project.save(tmp))
    except OSError as e:
        raise ScanError(f"BCF file {path} cannot be written: {e.strerror or e}") from None
    finally:
        project.close()
    return found


def guids_from_records(records: list[dict]) -> dict[str, str]:
    """Detection id -> GlobalId from ``ScanPipeline.bim_save``'s records (those written back)."""
    return {r["psets"]["MPAR_RFScan"]["DetectionId"]: r["global_id"] for r in records if r.get("global_id")}


def export_pipeline_bcf(
    pipeline,
    path: str | Path,
    wall_frame: WallFrame,
    eye_wall_mm=None,
    detection_guids: dict[str, str] | None = None,
    model_path: str | None = None,
    version: str = "2.1",
) -> list[Disagreement]:
    """:func:`write_bcf` of a :class:`~mpar_addon.rf.pipeline.ScanPipeline`: its comparisons
    (full detection pass), its overlay as the snapshots' wall, its sensor in the project name,
    its scan time as the topics' date."""
    return write_bcf(
        path,
        pipeline.comparisons(),
        wall_frame,
        overlay=pipeline.overlay(),
        eye_wall_mm=eye_wall_mm,
        detection_guids=detection_guids,
        project_name=f"MPAR RF scan ({pipeline.spec.name})",
        model_path=model_path,
        scan_time_utc=pipeline.scan_time_utc(),
        version=version,
    )
