"""Scan results as IFC-ready records: one per detection, in world metres, with its property set.

:func:`detections_to_records` turns the comparisons of a scan
(:class:`~mpar_addon.rf.design.Comparison`) into write-back records; a pipe's axis is placed at
its centre: the near-surface depth the scanner measured plus the estimated radius, with the
depth's uncertainty saved beside it.  :func:`add_simple_pset` attaches such a property set to an
IFC element.
"""

from __future__ import annotations

import csv
import io
import math

import numpy as np

from ..wall import WallFrame
from .design import Comparison

__all__ = ["detections_to_records", "add_simple_pset", "log_csv_text"]


def detections_to_records(
    comparisons: list[Comparison],
    wall_frame: WallFrame,
    sensor: str,
    scan_time_utc: str | None,
    map_image: str | None,
    timestamp_s: float | None = None,
) -> list[dict]:
    """One write-back record per detection (world metres, IFC-ready), in detection order.

    Record: ``{"name", "ifc_class", "kind", "axis_world_m" (N, 3) list, "radius_m", "psets":
    {"MPAR_RFScan": {...}}, "designed_guid"}``; lines are ``IfcPipeSegment``, points
    ``IfcBuildingElementProxy``.  The axis lies at the target's centre behind the wall face: the
    measured (near-surface) depth plus the estimated radius (``AxisDepthMm``, with its one-sigma
    ``AxisDepthSigmaMm``; the near surface alone if the radius is unknown).
    """
    out = []
    for c in comparisons:
        d = c.detection
        if d is None:
            continue
        depth = d.depth_mm if math.isfinite(d.depth_mm) else 0.0
        radius = d.radius_mm if math.isfinite(d.radius_mm) else 0.0
        axis_depth = depth + radius
        axis_sigma = d.center_depth_sigma_mm if math.isfinite(d.radius_mm) else d.depth_sigma_mm
        pts = np.hstack([d.points_mm, np.full((len(d.points_mm), 1), -axis_depth)])
        world = wall_frame.to_world_m(pts)
        pset = {
            "ScanTime": scan_time_utc
            if scan_time_utc is not None
            else f"t={timestamp_s or 0.0:.3f} s (session clock)",
            "Confidence": round(float(d.confidence), 4),
            "Sensor": sensor,
            "DetectionId": d.id,
            "Kind": d.kind,
            "DepthMm": None if not math.isfinite(d.depth_mm) else round(float(d.depth_mm), 2),
            "DepthSource": d.depth_source,
            "DepthSigmaMm": _round(d.depth_sigma_mm, 2),
            "AxisDepthMm": round(float(axis_depth), 2) if math.isfinite(d.depth_mm) else None,
            "AxisDepthSigmaMm": _round(axis_sigma, 2) if math.isfinite(d.depth_mm) else None,
            "SignalToNoise": round(float(d.snr), 3),
            "RadiusEstimateMm": None if not math.isfinite(d.radius_mm) else round(float(d.radius_mm), 1),
            "RadiusSigmaMm": _round(d.radius_sigma_mm, 1),
            "Status": c.status,
            "DesignedElement": c.element.name if c.element else "",
            "FusedMapImage": map_image or "",
        }
        out.append(
            {
                "name": f"MPAR scan {d.id}",
                "ifc_class": "IfcPipeSegment" if d.kind == "line" else "IfcBuildingElementProxy",
                "kind": d.kind,
                "axis_world_m": np.round(world, 6).tolist(),
                "radius_m": round((d.radius_mm if math.isfinite(d.radius_mm) else 10.0) * 1e-3, 5),
                "psets": {"MPAR_RFScan": pset},
                "designed_guid": c.element.guid if c.element else None,
            }
        )
    return out


def add_simple_pset(f, element, name: str, values: dict) -> None:
    """Attach a property set of simple values (text, reals, integers; ``None`` and ``""`` left out)."""
    import ifcopenshell.guid

    props = []
    for key, v in values.items():
        if v is None or v == "":
            continue
        if isinstance(v, bool):
            nominal = f.create_entity("IfcBoolean", bool(v))
        elif isinstance(v, int):
            nominal = f.create_entity("IfcInteger", int(v))
        elif isinstance(v, float):
            nominal = f.create_entity("IfcReal", float(v))
        else:
            nominal = f.create_entity("IfcLabel", str(v))
        props.append(f.create_entity("IfcPropertySingleValue", Name=str(key), NominalValue=nominal))
    owner = element.OwnerHistory
    pset = f.create_entity(
        "IfcPropertySet",
        GlobalId=ifcopenshell.guid.new(),
        OwnerHistory=owner,
        Name=name,
        HasProperties=tuple(props),
    )
    f.create_entity(
        "IfcRelDefinesByProperties",
        GlobalId=ifcopenshell.guid.new(),
        OwnerHistory=owner,
        RelatedObjects=(element,),
        RelatingPropertyDefinition=pset,
    )


def _round(x: float, nd: int):
    return None if not math.isfinite(x) else round(float(x), nd)


def log_csv_text(log: dict) -> str:
    """The scan log (:meth:`~mpar_addon.rf.pipeline.ScanPipeline.log_dict`) as CSV: one row per
    detection (depths of the near surface, mm)."""
    cols = [
        "id", "kind", "x0_mm", "y0_mm", "x1_mm", "y1_mm", "angle_deg", "length_mm", "depth_mm",
        "depth_source", "confidence", "snr", "width_mm", "status", "element", "scan_time_utc", "sensor",
    ]  # fmt: skip
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for d in log["detections"]:
        p = d["points_mm"]
        end = p[-1]
        w.writerow(
            [
                d["id"],
                d["kind"],
                p[0][0],
                p[0][1],
                end[0],
                end[1],
                d["angle_deg"],
                d["length_mm"],
                "" if d["depth_mm"] is None else d["depth_mm"],
                d["depth_source"],
                d["confidence"],
                d["snr"],
                d["width_mm"],
                d["status"] or "",
                d["element"] or "",
                log["scan_time_utc"] or "",
                log["sensor"],
            ]  # fmt: skip
        )
    return buf.getvalue()
