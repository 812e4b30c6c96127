"""Write-back: record a newly found element (e.g. a pipe the RF scanner found) into the IFC model.

Paper §4 task 2: "save the detected signal to BIM database for future information retrieval".
A detected pipe becomes, depending on the file's schema:

* IFC4 / IFC4X3: an ``IfcPipeSegment`` (``RIGIDSEGMENT``);
* IFC2X3: an ``IfcFlowSegment`` typed by an ``IfcPipeSegmentType`` (IFC2X3 has no
  ``IfcPipeSegment``), the type shared by every detection written to that file.

Each gets a body (a circle swept from ``start_m`` to ``end_m``, in the file's length unit), is
contained in a storey, optionally joins an existing system, and carries two property sets:
``Pset_PipeSegmentTypeCommon`` (``OuterDiameter``) and ``MPAR_Detection`` (``DetectedAt``,
``Confidence``, ``Source``).  Positions are world metres (use ``WallFrame.to_world_m`` for wall
mm).  The file is saved atomically (temporary file beside it, fsync, rename), so a crash
mid-save leaves the original intact; reading it back gives the same element (tested).
"""

from __future__ import annotations

import datetime as _dt
import math
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import IfcError
from ..fileio import atomic_write
from .model import open_ifc

__all__ = ["Detection", "add_detected_pipe", "record_detection", "save_ifc_atomic", "DETECTION_PSET"]

DETECTION_PSET = "MPAR_Detection"


@dataclass(frozen=True)
class Detection:
    """A pipe found behind the wall, in world metres.

    ``time`` is ISO 8601 (``2025-03-01T10:15:00``; default now, UTC), ``confidence`` in [0, 1],
    ``source`` names the instrument (``"Walabot RF scan"``).  ``system``: name or GlobalId of an
    existing system to join (``None``: none).  ``global_id``: default derived from the content.
    """

    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    diameter_mm: float
    confidence: float
    source: str = "RF scanner"
    time: str | None = None
    name: str = "Detected pipe"
    system: str | None = None
    global_id: str | None = None

    def checked(self) -> Detection:
        s = np.asarray(self.start_m, dtype=np.float64).reshape(-1)
        e = np.asarray(self.end_m, dtype=np.float64).reshape(-1)
        if s.shape != (3,) or e.shape != (3,) or not (np.all(np.isfinite(s)) and np.all(np.isfinite(e))):
            raise IfcError("detection start_m and end_m must be finite 3-vectors in world metres")
        if np.linalg.norm(e - s) < 1e-4:
            raise IfcError("detection start_m and end_m coincide: a pipe needs a length")
        if not (math.isfinite(self.diameter_mm) and 0 < self.diameter_mm < 5000):
            raise IfcError(f"detection diameter_mm must be in (0, 5000), got {self.diameter_mm}")
        if not (math.isfinite(self.confidence) and 0.0 <= self.confidence <= 1.0):
            raise IfcError(f"detection confidence must be in [0, 1], got {self.confidence}")
        t = self.time
        if t is None:
            t = _dt.datetime.now(_dt.UTC).replace(microsecond=0).strftime("%Y-%m-%dT%H:%M:%S")
        else:
            try:
                _dt.datetime.fromisoformat(t)
            except ValueError:
                raise IfcError(f"detection time {t!r} is not ISO 8601 (YYYY-MM-DDThh:mm:ss)") from None
        return Detection(
            tuple(s.tolist()),
            tuple(e.tolist()),
            float(self.diameter_mm),
            float(self.confidence),
            str(self.source),
            t,
            str(self.name),
            self.system,
            self.global_id,
        )


def _guid_for(det: Detection, salt: str) -> str:
    import ifcopenshell.guid

    key = f"{salt}|{det.start_m}|{det.end_m}|{det.diameter_mm}|{det.time}|{det.source}|{det.name}"
    return ifcopenshell.guid.compress(uuid.uuid5(uuid.NAMESPACE_URL, "mpar:" + key).hex)


def _owner_history(f):
    """An ``IfcOwnerHistory`` for new entities: required in IFC2X3, used in IFC4 if the file uses them."""
    existing = f.by_type("IfcOwnerHistory")
    if f.schema != "IFC2X3" and not existing:
        return None
    user = existing[0].OwningUser if existing else None
    app = existing[0].OwningApplication if existing else None
    if user is None:
        person = f.create_entity("IfcPerson", FamilyName="MPAR")
        org = f.create_entity("IfcOrganization", Name="MPAR")
        user = f.create_entity("IfcPersonAndOrganization", ThePerson=person, TheOrganization=org)
    if app is None:
        app = f.create_entity(
            "IfcApplication",
            ApplicationDeveloper=user.TheOrganization,
            Version="1",
            ApplicationFullName="MPAR",
            ApplicationIdentifier="MPAR",
        )
    return f.create_entity(
        "IfcOwnerHistory",
        OwningUser=user,
        OwningApplication=app,
        ChangeAction="ADDED",
        CreationDate=int(time.time()),
    )


def _body_context(f):
    for c in f.by_type("IfcGeometricRepresentationSubContext"):
        if c.ContextIdentifier == "Body" and c.ContextType == "Model":
            return c
    for c in f.by_type("IfcGeometricRepresentationContext"):
        if not c.is_a("IfcGeometricRepresentationSubContext") and c.ContextType == "Model":
            return c
    raise IfcError("the file has no 3D model representation context to put geometry in")


def _storey(f):
    storeys = f.by_type("IfcBuildingStorey")
    if storeys:
        return min(storeys, key=lambda s: abs(s.Elevation or 0.0))
    for cls in ("IfcBuilding", "IfcSite"):
        found = f.by_type(cls)
        if found:
            return found[0]
    return None


def _find_system(f, key: str):
    for s in f.by_type("IfcSystem"):
        if s.GlobalId == key or (s.Name or "").lower() == key.lower():
            return s
    names = ", ".join(sorted({s.Name or s.GlobalId for s in f.by_type("IfcSystem")})) or "none"
    raise IfcError(f"system {key!r} is not in the file (systems: {names})")


def _pipe_type_ifc2x3(f, owner):
    for t in f.by_type("IfcPipeSegmentType"):
        if t.Name == "MPAR detected pipe":
            return t
    return f.create_entity(
        "IfcPipeSegmentType",
        GlobalId=_new_guid(),
        OwnerHistory=owner,
        Name="MPAR detected pipe",
        PredefinedType="RIGIDSEGMENT",
    )


def _new_guid() -> str:
    import ifcopenshell.guid

    return ifcopenshell.guid.new()


def add_detected_pipe(f, detection: Detection):
    """Add ``detection`` to the open ``ifcopenshell.file`` ``f`` (in memory); return the new element."""
    import ifcopenshell.util.placement as up
    import ifcopenshell.util.unit as uu

    det = detection.checked()
    unit = float(uu.calculate_unit_scale(f))  # metres per file unit
    owner = _owner_history(f)
    ctx = _body_context(f)
    s = np.asarray(det.start_m) / unit
    e = np.asarray(det.end_m) / unit
    axis = (e - s) / np.linalg.norm(e - s)
    ref = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    ref = ref - axis * (ref @ axis)
    ref /= np.linalg.norm(ref)
    world = np.eye(4)
    world[:3, 0] = ref
    world[:3, 1] = np.cross(axis, ref)
    world[:3, 2] = axis
    world[:3, 3] = s
    container = _storey(f)
    rel_to = getattr(container, "ObjectPlacement", None) if container is not None else None
    local = world
    if rel_to is not None:
        local = np.linalg.inv(np.asarray(up.get_local_placement(rel_to), dtype=np.float64)) @ world

    def pt(v):
        return f.create_entity("IfcCartesianPoint", Coordinates=tuple(float(c) for c in v))

    def direction(v):
        return f.create_entity("IfcDirection", DirectionRatios=tuple(float(c) for c in v))

    placement = f.create_entity(
        "IfcLocalPlacement",
        PlacementRelTo=rel_to,
        RelativePlacement=f.create_entity(
            "IfcAxis2Placement3D",
            Location=pt(local[:3, 3]),
            Axis=direction(local[:3, 2]),
            RefDirection=direction(local[:3, 0]),
        ),
    )
    radius = det.diameter_mm / 2000.0 / unit
    profile = f.create_entity(
        "IfcCircleProfileDef",
        ProfileType="AREA",
        Position=f.create_entity("IfcAxis2Placement2D", Location=pt((0.0, 0.0))),
        Radius=radius,
    )
    solid = f.create_entity(
        "IfcExtrudedAreaSolid",
        SweptArea=profile,
        Position=f.create_entity("IfcAxis2Placement3D", Location=pt((0.0, 0.0, 0.0))),
        ExtrudedDirection=direction((0.0, 0.0, 1.0)),
        Depth=float(np.linalg.norm(e - s)),
    )
    shape = f.create_entity(
        "IfcShapeRepresentation",
        ContextOfItems=ctx,
        RepresentationIdentifier="Body",
        RepresentationType="SweptSolid",
        Items=(solid,),
    )
    rep = f.create_entity("IfcProductDefinitionShape", Representations=(shape,))
    gid = det.global_id or _guid_for(det, f.schema)
    try:
        f.by_guid(gid)
        raise IfcError(f"GlobalId {gid} is already used in the file (was this detection recorded before?)")
    except RuntimeError:
        pass
    common = dict(
        GlobalId=gid, OwnerHistory=owner, Name=det.name, ObjectPlacement=placement, Representation=rep
    )
    if f.schema == "IFC2X3":
        element = f.create_entity("IfcFlowSegment", ObjectType="RF detected pipe", **common)
        ptype = _pipe_type_ifc2x3(f, owner)
        rels = [r for r in f.by_type("IfcRelDefinesByType") if r.RelatingType == ptype]
        if rels:
            rels[0].RelatedObjects = tuple(rels[0].RelatedObjects) + (element,)
        else:
            f.create_entity(
                "IfcRelDefinesByType",
                GlobalId=_new_guid(),
                OwnerHistory=owner,
                RelatedObjects=(element,),
                RelatingType=ptype,
            )
    else:
        element = f.create_entity("IfcPipeSegment", PredefinedType="RIGIDSEGMENT", **common)

    def single(name, measure, value):
        return f.create_entity(
            "IfcPropertySingleValue", Name=name, NominalValue=f.create_entity(measure, value)
        )

    time_measure = "IfcDateTime" if f.schema != "IFC2X3" else "IfcLabel"
    psets = (
        ("Pset_PipeSegmentTypeCommon", (single("OuterDiameter", "IfcPositiveLengthMeasure", 2.0 * radius),)),
        (
            DETECTION_PSET,
            (
                single("DetectedAt", time_measure, det.time),
                single("Confidence", "IfcNormalisedRatioMeasure", det.confidence),
                single("Source", "IfcLabel", det.source),
            ),
        ),
    )
    for pname, props in psets:
        pset = f.create_entity(
            "IfcPropertySet", GlobalId=_new_guid(), OwnerHistory=owner, Name=pname, HasProperties=props
        )
        f.create_entity(
            "IfcRelDefinesByProperties",
            GlobalId=_new_guid(),
            OwnerHistory=owner,
            RelatedObjects=(element,),
            RelatingPropertyDefinition=pset,
        )
    if container is not None:
        rels = [r for r in f.by_type("IfcRelContainedInSpatialStructure") if r.RelatingStructure == container]
        if rels:
            rels[0].RelatedElements = tuple(rels[0].RelatedElements) + (element,)
        else:
            f.create_entity(
                "IfcRelContainedInSpatialStructure",
                GlobalId=_new_guid(),
                OwnerHistory=owner,
                RelatedElements=(element,),
                RelatingStructure=container,
            )
    if det.system:
        system = _find_system(f, det.system)
        groups = [r for r in f.by_type("IfcRelAssignsToGroup") if r.RelatingGroup == system]
        if groups:
            groups[0].RelatedObjects = tuple(groups[0].RelatedObjects) + (element,)
        else:
            f.create_entity(
                "IfcRelAssignsToGroup",
                GlobalId=_new_guid(),
                OwnerHistory=owner,
                RelatedObjects=(element,),
                RelatingGroup=system,
            )
    return element


def save_ifc_atomic(f, path: str | Path) -> Path:
    """Write ``f`` to ``path`` through a temporary file and a rename (never half-written)."""
    path = Path(path)
    if path.suffix.lower() != ".ifc":
        raise IfcError(f"write-back saves STEP .ifc files, got {path.name}")
    try:
        return atomic_write(path, lambda p: f.write(str(p)))
    except OSError as e:
        raise IfcError(f"cannot write {path}: {e}") from None


def record_detection(path: str | Path, detection: Detection, out_path: str | Path | None = None) -> str:
    """Open ``path``, add ``detection``, save atomically to ``out_path`` (default: in place).

    Returns the new element's GlobalId.
    """
    f = open_ifc(path)
    element = add_detected_pipe(f, detection)
    save_ifc_atomic(f, out_path or path)
    return element.GlobalId
