"""BIM facility models from IFC files: selected elements as world-coordinate triangle meshes.

Reads IFC2X3, IFC4 and IFC4X3 files with ifcopenshell, in any length unit.  Meshes come out in
**world metres** (ifcopenshell's ``use-world-coords`` with its default SI output; sizes read from
property sets are scaled by :func:`ifcopenshell.util.unit.calculate_unit_scale`).  A map
conversion (``IfcMapConversion``) is not applied: coordinates stay in the project's engineering
frame, which is the frame the wall and its tag anchors are measured in.

Selection
    By IFC class (subtypes included, as ``file.by_type``) and optionally by system.  The default
    classes are :data:`DEFAULT_CLASSES`: the flow segments, fittings and terminals plus proxies.
    They exist in every schema, so in IFC4 they cover ``IfcPipeSegment``, ``IfcDuctFitting``,
    ``IfcCableCarrierSegment`` ... and in IFC2X3 the generic ``IfcFlowSegment`` occurrences whose
    kind lives on their type object (``IfcPipeSegmentType`` ...); :attr:`ElementInfo.kind` names
    it either way.  Openings and virtual elements are never loaded (they are voids, not things).

Geometry
    ``processes`` processes mesh the elements (default 2: this one and one worker, forkserver on
    POSIX, spawn elsewhere); each takes the next chunk of elements when it is free, the worker
    opens the file itself, and each chunk runs ``ifcopenshell.geom.iterator`` (``include=``).
    ifcopenshell's own threads gave no speed-up here, processes do.  Models of fewer than
    :data:`MIN_PARALLEL` elements are meshed in the calling process alone.  The kernel is
    ifcopenshell's ``hybrid-cgal-simple-opencascade`` when available (CGAL for what it can do,
    OpenCASCADE for the rest); ``kernel="opencascade"`` forces the default.  Work that cannot
    change the result is skipped (``cull_openings``, on by default): a first pass meshes every
    element without its openings on the CGAL half; an element none of whose openings' bounding
    boxes reaches its own keeps that mesh (subtracting a disjoint solid changes nothing); the
    openings of straight-edged extrusions (walls, slabs) are subtracted by ifcopenshell's
    ``manifold`` mesh-boolean kernel, checked for plausibility; everything else takes the
    ordinary pass.  On Duplex_A the meshes equal the ordinary pass's to 0.0001 mm in bounding
    box and 0.0001 % in area, in half the time.  An element whose geometry fails is listed in
    :attr:`IfcModel.skipped` with the reason; the model never fails as a whole because one
    element did.  A worker that crashes (a segfault in a geometry kernel) has its unfinished
    chunk retried once with plain OpenCASCADE in a new worker, then skipped; a crash in the
    calling process's own share is not caught (as with ``processes=1``).

Errors: anything wrong with the file or the request raises :class:`mpar_addon.errors.IfcError`
with a one-line message.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import queue as queue_mod
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import GeometryError, IfcError
from ..wall import WallFrame

__all__ = [
    "DEFAULT_CLASSES",
    "NEVER_LOADED",
    "SystemRef",
    "ElementInfo",
    "ElementMesh",
    "SkippedElement",
    "IfcModel",
    "WallFace",
    "open_ifc",
    "check_classes",
    "select_elements",
    "element_info",
    "extract_meshes",
    "load_model",
    "wall_face",
    "wall_face_from_file",
    "auto_wall_frame",
    "default_kernel",
    "check_kernel",
]

#: Classes loaded when none are given: what a worker cares about behind a wall.
DEFAULT_CLASSES: tuple[str, ...] = (
    "IfcFlowSegment",
    "IfcFlowFitting",
    "IfcFlowTerminal",
    "IfcBuildingElementProxy",
)
#: Never loaded, even when a selected class includes them: voids and non-physical elements.
NEVER_LOADED: tuple[str, ...] = ("IfcOpeningElement", "IfcVirtualElement")

ProgressCallback = Callable[[int, int], None]
#: Below this many elements, geometry runs in the calling process (see :func:`extract_meshes`).
MIN_PARALLEL = 24

_LENGTH_MEASURES = {"IfcLengthMeasure", "IfcPositiveLengthMeasure", "IfcNonNegativeLengthMeasure"}
_TRUNCATION_TAIL = 4096


# ---------------------------------------------------------------------------------------------
# Records


@dataclass(frozen=True)
class SystemRef:
    """A system an element belongs to (``IfcSystem`` / ``IfcDistributionSystem`` ...)."""

    global_id: str
    name: str
    ifc_class: str = "IfcSystem"
    predefined_type: str | None = None

    @property
    def label(self) -> str:
        return self.name or self.predefined_type or self.global_id

    def to_dict(self) -> dict:
        return {
            "global_id": self.global_id,
            "name": self.name,
            "ifc_class": self.ifc_class,
            "predefined_type": self.predefined_type,
        }


@dataclass(frozen=True)
class ElementInfo:
    """Metadata of one element.  Sizes are millimetres whatever the file's unit.

    ``kind`` is one of ``pipe``, ``duct``, ``conduit``, ``cable carrier``, ``cable``,
    ``terminal``, ``proxy`` or ``other`` (from the class in IFC4, from the type object in IFC2X3).
    ``properties`` holds the property sets (occurrence over type) with JSON-able values only.
    """

    global_id: str
    ifc_class: str
    name: str | None = None
    kind: str = "other"
    role: str = "element"
    predefined_type: str | None = None
    type_class: str | None = None
    type_name: str | None = None
    systems: tuple[SystemRef, ...] = ()
    material: str | None = None
    storey: str | None = None
    sizes_mm: dict[str, float] = field(default_factory=dict)
    properties: dict[str, dict[str, Any]] = field(default_factory=dict)
    step_id: int = 0

    @property
    def system_label(self) -> str | None:
        return self.systems[0].label if self.systems else None

    @property
    def label(self) -> str:
        return self.name or self.type_name or f"{self.ifc_class} {self.global_id}"

    def nominal_size_label(self) -> str | None:
        """``DN25``, ``D33.7``, ``400x200`` or ``None`` from the sizes found in property sets."""
        s = {k.lower(): v for k, v in self.sizes_mm.items()}
        if "nominaldiameter" in s:
            return f"DN{_fmt(s['nominaldiameter'])}"
        for key in ("outerdiameter", "diameter"):
            if key in s:
                return f"D{_fmt(s[key])}"
        w = s.get("nominalwidth", s.get("nominaldiameterorwidth", s.get("width")))
        h = s.get("nominalheight", s.get("height"))
        if w is not None and h is not None:
            return f"{_fmt(w)}x{_fmt(h)}"
        if "nominaldiameterorwidth" in s:
            return f"D{_fmt(s['nominaldiameterorwidth'])}"
        return None

    def to_dict(self) -> dict:
        return {
            "global_id": self.global_id,
            "ifc_class": self.ifc_class,
            "name": self.name,
            "kind": self.kind,
            "role": self.role,
            "predefined_type": self.predefined_type,
            "type_class": self.type_class,
            "type_name": self.type_name,
            "systems": [s.to_dict() for s in self.systems],
            "material": self.material,
            "storey": self.storey,
            "sizes_mm": dict(self.sizes_mm),
            "nominal_size": self.nominal_size_label(),
        }


def _fmt(v: float) -> str:
    return f"{v:.0f}" if abs(v - round(v)) < 0.05 else f"{v:.1f}"


@dataclass
class ElementMesh:
    """An element's triangles in world metres: ``vertices_m`` ``(V, 3)`` float64, ``faces`` ``(F, 3)`` int32."""

    info: ElementInfo
    vertices_m: np.ndarray
    faces: np.ndarray

    def __post_init__(self):
        v = np.asarray(self.vertices_m, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3:
            raise GeometryError(f"vertices_m must have shape (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise GeometryError(f"faces must have shape (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise GeometryError("faces index vertices that do not exist")
        if not np.all(np.isfinite(v)):
            raise GeometryError("vertices_m contains NaN or infinite values")
        self.vertices_m = v
        self.faces = f

    @property
    def triangle_count(self) -> int:
        return int(self.faces.shape[0])


@dataclass(frozen=True)
class SkippedElement:
    """An element of the selection that has no usable geometry, and why."""

    global_id: str
    ifc_class: str
    name: str | None
    reason: str

    def to_dict(self) -> dict:
        return {
            "global_id": self.global_id,
            "ifc_class": self.ifc_class,
            "name": self.name,
            "reason": self.reason,
        }


@dataclass
class IfcModel:
    """A loaded model: the meshes of the selected elements, what was skipped, counts and timings.

    ``counts[cls]`` for each selected class: ``by_type`` (ifcopenshell's own count, subtypes
    included), ``loaded``, ``skipped``, ``filtered`` (not in a requested system) and ``never``
    (openings / virtual elements); ``loaded + skipped + filtered + never == by_type``.
    """

    path: Path
    schema: str
    length_unit: str
    unit_scale_m: float
    classes: tuple[str, ...]
    systems_filter: tuple[str, ...] | None
    elements: list[ElementMesh]
    skipped: list[SkippedElement]
    counts: dict[str, dict[str, int]]
    timings_s: dict[str, float]
    kernel: str
    processes: int
    notes: list[str] = field(default_factory=list)
    file: Any = field(default=None, repr=False)

    def by_global_id(self, global_id: str) -> ElementMesh:
        for e in self.elements:
            if e.info.global_id == global_id:
                return e
        raise IfcError(f"element {global_id!r} is not among the loaded elements of {self.path.name}")

    @property
    def triangle_count(self) -> int:
        return sum(e.triangle_count for e in self.elements)

    def bounds_m(self) -> np.ndarray | None:
        """``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` world metres of all meshes, or ``None``."""
        vs = [e.vertices_m for e in self.elements if len(e.vertices_m)]
        if not vs:
            return None
        allv = np.vstack(vs)
        return np.array([allv.min(axis=0), allv.max(axis=0)])

    def summary(self) -> dict:
        return {
            "path": str(self.path),
            "schema": self.schema,
            "length_unit": self.length_unit,
            "unit_scale_m": self.unit_scale_m,
            "classes": list(self.classes),
            "systems_filter": list(self.systems_filter) if self.systems_filter else None,
            "kernel": self.kernel,
            "processes": self.processes,
            "elements": len(self.elements),
            "triangles": self.triangle_count,
            "counts": self.counts,
            "skipped": [s.to_dict() for s in self.skipped],
            "timings_s": self.timings_s,
            "notes": list(self.notes),
        }


# ---------------------------------------------------------------------------------------------
# Opening and selecting


def _import_ifcopenshell():
    try:
        import ifcopenshell  # noqa: F401
        import ifcopenshell.geom  # noqa: F401
        import ifcopenshell.util.element  # noqa: F401
        import ifcopenshell.util.placement  # noqa: F401
        import ifcopenshell.util.system  # noqa: F401
        import ifcopenshell.util.unit  # noqa: F401
    except ImportError as e:  # pragma: no cover - the pinned stack has it
        raise IfcError(f"ifcopenshell is not installed ({e}); see requirements.txt") from None
    return ifcopenshell


def _check_step_complete(path: Path) -> None:
    """Refuse STEP files that do not end with ``END-ISO-10303-21;`` (ifcopenshell reads them silently)."""
    with open(path, "rb") as fh:
        head = fh.read(64)
        if not head.lstrip().upper().startswith(b"ISO-10303-21"):
            return  # not STEP (ifcXML, ifcZIP): let ifcopenshell judge it
        size = fh.seek(0, os.SEEK_END)
        fh.seek(max(0, size - _TRUNCATION_TAIL))
        tail = fh.read().rstrip(b"\x00 \t\r\n\x1a")
    if not tail.upper().endswith(b"END-ISO-10303-21;"):
        raise IfcError(f"{path}: file is truncated (no END-ISO-10303-21; at its end)")


def open_ifc(path: str | Path):
    """Open an IFC file with ifcopenshell; raise ``IfcError`` for anything unreadable.

    Catches: a missing or empty file, a file that is not IFC, a truncated STEP file and an
    unknown schema.  Returns the ``ifcopenshell.file``.
    """
    ifcopenshell = _import_ifcopenshell()
    path = Path(path)
    if not path.is_file():
        raise IfcError(f"IFC file not found: {path}")
    if path.stat().st_size == 0:
        raise IfcError(f"{path}: file is empty")
    _check_step_complete(path)
    try:
        f = ifcopenshell.open(str(path))
    except ifcopenshell.SchemaError as e:
        raise IfcError(f"{path}: unknown IFC schema ({e})") from None
    except (ifcopenshell.Error, OSError, RuntimeError, ValueError) as e:
        raise IfcError(f"{path}: not a readable IFC file ({e})") from None
    if not hasattr(f, "by_type") or not len(f.by_type("IfcRoot")):
        raise IfcError(f"{path}: no IFC entities in the file")
    return f


def _schema_declaration(schema: str, ifc_class: str):
    import ifcopenshell.ifcopenshell_wrapper as w

    try:
        return w.schema_by_name(schema).declaration_by_name(ifc_class)
    except (RuntimeError, IndexError, KeyError):
        return None


def check_classes(schema: str, classes: Iterable[str]) -> tuple[str, ...]:
    """Return the classes with the schema's own spelling; raise ``IfcError`` for unknown ones.

    Each class must exist in ``schema`` and be a subtype of ``IfcProduct`` (something with a
    placement and a shape).
    """
    out = []
    for cls in classes:
        decl = _schema_declaration(schema, str(cls))
        if decl is None:
            hint = (
                " (IFC2X3 has only the generic IfcFlowSegment/IfcFlowFitting...)"
                if schema == "IFC2X3"
                else ""
            )
            raise IfcError(f"class {cls!r} does not exist in schema {schema}{hint}")
        name = decl.name()
        d = decl
        is_product = False
        while d is not None:
            if d.name() == "IfcProduct":
                is_product = True
                break
            d = d.supertype() if hasattr(d, "supertype") else None
        if not is_product:
            raise IfcError(f"class {name!r} is not an IfcProduct subtype in {schema}; it has no geometry")
        if name not in out:
            out.append(name)
    if not out:
        raise IfcError("no element classes selected")
    return tuple(out)


def _system_matches(system: SystemRef, wanted: Sequence[str]) -> bool:
    keys = {system.global_id, (system.name or "").lower(), (system.predefined_type or "").lower()}
    return any(w == system.global_id or w.lower() in keys for w in wanted)


def _systems_of(element) -> tuple[SystemRef, ...]:
    import ifcopenshell.util.system as usys

    out = []
    for s in usys.get_element_systems(element):
        out.append(
            SystemRef(
                global_id=s.GlobalId,
                name=s.Name or "",
                ifc_class=s.is_a(),
                predefined_type=getattr(s, "PredefinedType", None),
            )
        )
    return tuple(out)


def select_elements(f, classes: Sequence[str] | None = None, systems: Sequence[str] | None = None):
    """The selected products of file ``f`` and the per-class counts.

    ``classes`` default to :data:`DEFAULT_CLASSES`.  ``systems``: names, GlobalIds or predefined
    types of systems (case-insensitive); an element is kept if it belongs to any of them.
    Returns ``(elements, counts, classes, membership)``: the products (each once),
    ``counts`` as in :class:`IfcModel` (``loaded``/``skipped`` still 0, the geometry pass fills
    them in), the checked classes, and ``membership[step_id]`` = the selected classes an element
    counts under.
    """
    classes = check_classes(f.schema, DEFAULT_CLASSES if classes is None else classes)
    wanted = [str(s) for s in systems] if systems else None
    if wanted is not None:
        all_systems = [
            SystemRef(s.GlobalId, s.Name or "", s.is_a(), getattr(s, "PredefinedType", None))
            for s in f.by_type("IfcSystem")
        ]
        for w in wanted:
            if not any(_system_matches(s, [w]) for s in all_systems):
                names = ", ".join(sorted({s.label for s in all_systems})) or "none"
                raise IfcError(f"system {w!r} is not in the file (systems: {names})")
    seen: dict[int, Any] = {}
    counts: dict[str, dict[str, int]] = {}
    membership: dict[int, list[str]] = {}
    for cls in classes:
        instances = f.by_type(cls)
        c = {"by_type": len(instances), "loaded": 0, "skipped": 0, "filtered": 0, "never": 0}
        for e in instances:
            if any(e.is_a(n) for n in NEVER_LOADED):
                c["never"] += 1
                continue
            if wanted is not None and not any(_system_matches(s, wanted) for s in _systems_of(e)):
                c["filtered"] += 1
                continue
            seen.setdefault(e.id(), e)
            membership.setdefault(e.id(), []).append(cls)
        counts[cls] = c
    return list(seen.values()), counts, classes, membership


# ---------------------------------------------------------------------------------------------
# Metadata

_KIND_BY_CLASS = (
    ("IfcPipe", "pipe"),
    ("IfcDuct", "duct"),
    ("IfcCableCarrier", "cable carrier"),
    ("IfcCable", "cable"),
)


def _kind(element, type_obj, predefined: str | None) -> tuple[str, str]:
    """(kind, role) of an element: kind from the class (IFC4) or the type object (IFC2X3)."""
    role = "element"
    for base, r in (
        ("IfcFlowSegment", "segment"),
        ("IfcFlowFitting", "fitting"),
        ("IfcFlowTerminal", "terminal"),
    ):
        if element.is_a(base):
            role = r
    names = [element.is_a()] + ([type_obj.is_a()] if type_obj is not None else [])
    kind = "other"
    for n in names:
        for prefix, k in _KIND_BY_CLASS:
            if n.startswith(prefix):
                kind = k
                break
        if kind != "other":
            break
    if kind == "cable carrier" and predefined and "CONDUIT" in predefined.upper():
        kind = "conduit"
    if kind == "other":
        if role == "terminal":
            kind = "terminal"
        elif element.is_a("IfcBuildingElementProxy") or element.is_a("IfcProxy"):
            kind = "proxy"
    return kind, role


def _jsonable(v):
    if isinstance(v, (str, bool, int)) or v is None:
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (list, tuple)):
        items = [_jsonable(x) for x in v]
        return items if all(x is not None or y is None for x, y in zip(items, v, strict=True)) else None
    return None


def _material_name(element) -> str | None:
    import ifcopenshell.util.element as uel

    try:
        mats = uel.get_materials(element, should_inherit=False)
    except Exception:  # a malformed material set is not worth failing an element for
        return None
    names = [m.Name for m in mats if m is not None and getattr(m, "Name", None)]
    return " / ".join(dict.fromkeys(names)) or None


def _unit_scale_of(obj, default: float) -> float:
    unit = getattr(obj, "Unit", None)
    if unit is None:
        return default
    import ifcopenshell.util.unit as uu

    try:
        return float(uu.get_unit_scale(unit))
    except Exception:  # an odd unit definition: fall back to the project's
        return default


_QUANTITY_VALUE = {
    "IfcQuantityLength": "LengthValue",
    "IfcQuantityArea": "AreaValue",
    "IfcQuantityVolume": "VolumeValue",
    "IfcQuantityCount": "CountValue",
    "IfcQuantityWeight": "WeightValue",
    "IfcQuantityTime": "TimeValue",
}


def _read_definitions(definitions, unit_scale_m: float):
    """Property sets and quantity sets in one walk: ``(properties, sizes_mm)``.

    ``properties[set][name]`` holds the raw values (file units, JSON-able); ``sizes_mm``
    the length-measure properties and length quantities scaled to millimetres.  Reads each set
    with ifcopenshell's C++ ``get_info`` (one call per set instead of several Python attribute
    lookups per property: 6x faster on Revit exports with their dozens of properties).
    """
    properties: dict[str, dict] = {}
    sizes: dict[str, float] = {}
    for d in definitions:
        cls = d.is_a()
        if cls not in ("IfcPropertySet", "IfcElementQuantity"):
            continue
        info = d.get_info(recursive=True, include_identifier=False)
        target = properties.setdefault(str(d.Name), {})
        if cls == "IfcPropertySet":
            for i, p in enumerate(info.get("HasProperties") or ()):
                ptype = p.get("type")
                if ptype == "IfcPropertySingleValue":
                    nv = p.get("NominalValue")
                    if not nv:
                        continue
                    value = nv.get("wrappedValue")
                    if (
                        nv.get("type") in _LENGTH_MEASURES
                        and isinstance(value, (int, float))
                        and math.isfinite(value)
                    ):
                        scale = unit_scale_m
                        if p.get("Unit") is not None:
                            scale = _unit_scale_of(d.HasProperties[i], unit_scale_m)
                        sizes.setdefault(p["Name"], float(value) * scale * 1000.0)
                elif ptype == "IfcPropertyEnumeratedValue":
                    value = [_wrapped_info(x) for x in p.get("EnumerationValues") or ()]
                elif ptype == "IfcPropertyListValue":
                    value = [_wrapped_info(x) for x in p.get("ListValues") or ()]
                else:
                    continue
                value = _jsonable(value)
                if value is not None:
                    target.setdefault(p["Name"], value)
        else:
            for i, q in enumerate(info.get("Quantities") or ()):
                attr = _QUANTITY_VALUE.get(q.get("type"))
                value = q.get(attr) if attr else None
                if value is None:
                    continue
                target.setdefault(q["Name"], _jsonable(value))
                if attr == "LengthValue":
                    scale = unit_scale_m
                    if q.get("Unit") is not None:
                        scale = _unit_scale_of(d.Quantities[i], unit_scale_m)
                    sizes.setdefault(q["Name"], float(value) * scale * 1000.0)
    return properties, sizes


def _wrapped_info(v):
    return v.get("wrappedValue") if isinstance(v, dict) else v


def _property_definitions(obj) -> list:
    defs = []
    if obj.is_a("IfcTypeObject"):
        defs.extend(obj.HasPropertySets or ())
    else:
        for rel in getattr(obj, "IsDefinedBy", None) or ():
            if rel.is_a("IfcRelDefinesByProperties"):
                d = rel.RelatingPropertyDefinition
                defs.extend(d.wrappedValue if d.is_a("IfcPropertySetDefinitionSet") else (d,))
    return defs


def element_info(element, unit_scale_m: float, cache: dict | None = None) -> ElementInfo:
    """Metadata of one ``ifcopenshell`` product (see :class:`ElementInfo`).

    ``cache``: a dict shared over the elements of one file; what comes from a type object (its
    property sets, material) is then read once per type, not once per occurrence.
    """
    import ifcopenshell.util.element as uel

    cache = {} if cache is None else cache
    type_obj = uel.get_type(element)
    predefined = uel.get_predefined_type(element)
    if predefined in ("NOTDEFINED", "USERDEFINED"):
        predefined = None
    kind, role = _kind(element, type_obj, predefined)
    properties, sizes = _read_definitions(_property_definitions(element), unit_scale_m)
    if type_obj is not None:
        key = ("type", type_obj.id())
        if key not in cache:
            cache[key] = _read_definitions(_property_definitions(type_obj), unit_scale_m)
        t_props, t_sizes = cache[key]
        for name, props in t_props.items():
            merged = dict(props)
            merged.update(properties.get(name, {}))  # the occurrence overrides its type
            properties[name] = merged
        for k, v in t_sizes.items():
            sizes.setdefault(k, v)
    properties = {k: v for k, v in properties.items() if v}
    storey = None
    for rel in getattr(element, "ContainedInStructure", None) or ():
        storey = rel.RelatingStructure.Name
        break
    material = _material_name(element)
    if material is None and type_obj is not None:
        key = ("material", type_obj.id())
        if key not in cache:
            cache[key] = _material_name(type_obj)
        material = cache[key]
    return ElementInfo(
        global_id=element.GlobalId,
        ifc_class=element.is_a(),
        name=element.Name,
        kind=kind,
        role=role,
        predefined_type=predefined,
        type_class=type_obj.is_a() if type_obj is not None else None,
        type_name=type_obj.Name if type_obj is not None else None,
        systems=_systems_of(element),
        material=material,
        storey=storey,
        sizes_mm=sizes,
        properties=properties,
        step_id=element.id(),
    )


def _length_unit_name(f) -> str:
    import ifcopenshell.util.unit as uu

    try:
        unit = uu.get_project_unit(f, "LENGTHUNIT")
    except Exception:
        unit = None
    if unit is None:
        return "metre (default)"
    if unit.is_a("IfcSIUnit"):
        return ((unit.Prefix or "") + unit.Name).lower()
    return str(getattr(unit, "Name", unit.is_a())).lower()


# ---------------------------------------------------------------------------------------------
# Geometry extraction (worker processes)


def default_kernel() -> str:
    """``hybrid-cgal-simple-opencascade`` when this ifcopenshell build has it, else ``opencascade``."""
    import ifcopenshell.geom

    try:
        # The hybrid is not a library of its own: it needs both of its parts.
        if all(ifcopenshell.geom.has_geometry_library(k) for k in ("cgal-simple", "opencascade")):
            return "hybrid-cgal-simple-opencascade"
    except Exception:  # pragma: no cover - old builds
        pass
    return "opencascade"


def _geom_settings(openings: bool = True):
    import ifcopenshell.geom

    s = ifcopenshell.geom.settings()
    s.set("use-world-coords", True)
    # Colours and materials are not used: we colour by system or class ourselves.
    s.set("apply-default-materials", False)
    if not openings:
        s.set("disable-opening-subtractions", True)
    return s


def _first_pass_kernel(kernel: str) -> str:
    """The kernel of the first pass (openings not subtracted) for ``kernel``.

    For the hybrid its CGAL half: the hybrid gives exactly CGAL's mesh for every element that
    CGAL can do, but sends every element that has openings (or shares a representation with one
    that has) to OpenCASCADE, even when the openings are not subtracted.
    """
    return "cgal-simple" if kernel == "hybrid-cgal-simple-opencascade" else kernel


#: Openings whose box misses the element's box by at least this (m) cannot change it.
_OPENING_MARGIN_M = 1e-3


def _boolean_kernel(kernel: str) -> str | None:
    """The kernel that subtracts openings from straight-edged extrusions, or ``None``.

    With the default hybrid: ifcopenshell's mesh-boolean ``manifold`` library, which on
    Duplex_A's walls and slabs gives OpenCASCADE's solids (bounding box to 0.01 mm, area and
    volume to 0.01 %) 30x faster.  Only used where :func:`_straight_extrusions` holds for the
    element and its openings (it cuts half-spaces wrongly and crashes on open surface models)
    and where its result passes :func:`_subtraction_plausible`.  An explicitly chosen kernel
    is used as it is.
    """
    if kernel != "hybrid-cgal-simple-opencascade":
        return None
    import ifcopenshell.geom

    try:
        return "manifold" if ifcopenshell.geom.has_geometry_library("manifold") else None
    except Exception:  # pragma: no cover - old builds
        return None


def _straight_profile(profile) -> bool:
    if profile.is_a("IfcRectangleProfileDef") and not profile.is_a("IfcRoundedRectangleProfileDef"):
        return not profile.is_a("IfcRectangleHollowProfileDef")
    if not profile.is_a("IfcArbitraryClosedProfileDef") or profile.is_a("IfcArbitraryProfileDefWithVoids"):
        return False
    curve = profile.OuterCurve
    if curve.is_a("IfcPolyline"):
        return True
    if curve.is_a("IfcCompositeCurve"):
        return all(seg.ParentCurve.is_a("IfcPolyline") for seg in curve.Segments or ())
    if curve.is_a("IfcIndexedPolyCurve"):
        return all(seg.is_a("IfcLineIndex") for seg in curve.Segments or ())
    return False


def _straight_extrusions(product) -> bool:
    """Is the body of ``product`` only extrusions of straight-edged profiles (closed polyhedra)?"""
    try:
        return _straight_extrusions_unchecked(product)
    except (AttributeError, TypeError, RuntimeError):  # a malformed item: not for the fast path
        return False


def _straight_extrusions_unchecked(product) -> bool:
    rep = product.Representation
    if rep is None:
        return False
    bodies = [r for r in rep.Representations or () if r.RepresentationIdentifier == "Body"]
    if len(bodies) != 1:
        return False
    items = list(bodies[0].Items or ())
    if not items:
        return False
    for _ in range(10_000):  # items, and the items of mapped representations (bounded walk)
        if not items:
            return True
        item = items.pop()
        if item.is_a("IfcMappedItem"):
            items.extend(item.MappingSource.MappedRepresentation.Items or ())
        elif not (item.is_a("IfcExtrudedAreaSolid") and not item.is_a("IfcExtrudedAreaSolidTapered")):
            return False
        elif not (item.Depth > 0 and _straight_profile(item.SweptArea)):
            return False
    return False


def _volume_m3(verts: bytes, faces: bytes) -> float:
    v = np.frombuffer(verts, dtype=np.float64).reshape(-1, 3)
    t = v[np.frombuffer(faces, dtype=np.int32).reshape(-1, 3)] - v.mean(axis=0)
    return abs(float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum()) / 6.0)


def _subtraction_plausible(whole: tuple[bytes, bytes], cut: tuple[bytes, bytes]) -> bool:
    """Can ``cut`` be ``whole`` minus something: inside its box, not larger, not empty?"""
    if not cut[1] or not cut[0]:
        return False
    lo, hi = _box(whole[0])
    clo, chi = _box(cut[0])
    if np.any(clo < lo - _OPENING_MARGIN_M) or np.any(chi > hi + _OPENING_MARGIN_M):
        return False
    v_whole, v_cut = _volume_m3(*whole), _volume_m3(*cut)
    return 0.0 < v_cut <= v_whole * (1.0 + 1e-6) + 1e-12


def _openings_of(element) -> list:
    """The openings ifcopenshell subtracts from ``element``: its own, and those of the elements
    it is a part of (an ``IfcBuildingElementPart`` of a wall has the wall's openings cut)."""
    out = []
    if element.is_a("IfcElement") and not element.is_a("IfcFeatureElementSubtraction"):
        out.extend(r.RelatedOpeningElement for r in element.HasOpenings or ())
    obj = element
    for _ in range(64):  # a decomposition chain; the bound only guards against a cyclic file
        rels = getattr(obj, "Decomposes", None) or ()
        if len(rels) != 1:
            break
        obj = rels[0].RelatingObject
        if obj.is_a("IfcElement") and not obj.is_a("IfcFeatureElementSubtraction"):
            out.extend(r.RelatedOpeningElement for r in obj.HasOpenings or ())
    return out


def _iterate(f, elements: Sequence, settings, kernel: str):
    """``(step id, vertex bytes, face bytes)`` of every shape one iterator pass gives."""
    import ifcopenshell.geom

    if not elements:
        return
    it = ifcopenshell.geom.iterator(settings, f, 1, include=list(elements), geometry_library=kernel)
    if not it.initialize():
        return
    while True:
        shape = it.get()
        geom = shape.geometry
        yield int(shape.id), bytes(geom.verts_buffer), bytes(geom.faces_buffer)
        if not it.next():
            break


def _box(verts: bytes) -> np.ndarray:
    v = np.frombuffer(verts, dtype=np.float64).reshape(-1, 3)
    return np.array([v.min(axis=0), v.max(axis=0)])


class _Batcher:
    """Collects shapes and emits them in batches (``("shapes", [(id, verts, faces), ...])``)."""

    def __init__(self, emit: Callable[[tuple], None]):
        self.emit = emit
        self.batch: list = []
        self.last = time.perf_counter()
        self.done: set[int] = set()

    def add(self, sid: int, verts: bytes, faces: bytes) -> None:
        self.batch.append((sid, verts, faces))
        self.done.add(sid)
        now = time.perf_counter()
        if len(self.batch) >= 16 or now - self.last > 0.1:
            self.flush()
            self.last = now

    def flush(self) -> None:
        if self.batch:
            self.emit(("shapes", self.batch))
            self.batch = []


def _extract_in_process(
    path: str,
    ids: Sequence[int],
    kernel: str,
    emit: Callable[[tuple], None],
    cull_openings: bool = True,
    f=None,
) -> dict[str, float]:
    """Mesh elements ``ids`` of ``path`` (or of the open file ``f``); ``emit`` batches of results.

    Messages: ``("shapes", [(id, verts bytes, faces bytes), ...])``, ``("skip", id, reason)``.

    With ``cull_openings`` (the default) up to four passes: (1) every element without
    subtracting openings, on :func:`_first_pass_kernel`; (2) the openings themselves: an element
    none of whose openings' bounding boxes comes within :data:`_OPENING_MARGIN_M` of its own is
    done (subtracting a solid disjoint from it leaves the same solid, so the same outline);
    (3) elements whose body and openings are all :func:`_straight_extrusions` get the openings
    subtracted by :func:`_boolean_kernel`, kept where :func:`_subtraction_plausible`; (4) the
    rest, and anything the first pass could not mesh, the ordinary way with ``kernel``.
    Without ``cull_openings`` only pass 4.  Returns the seconds per pass.
    """
    import ifcopenshell

    t0 = time.perf_counter()
    if f is None:
        f = ifcopenshell.open(path)
    elements = [f.by_id(i) for i in ids]
    t_open = time.perf_counter()
    settings = _geom_settings()
    out = _Batcher(emit)
    ordinary = elements
    times = {"open": t_open - t0}
    if cull_openings and elements:
        fast = _first_pass_kernel(kernel)
        plain = _geom_settings(openings=False)
        openings = {e.id(): ops for e in elements if (ops := _openings_of(e))}
        held: dict[int, tuple[bytes, bytes]] = {}
        for sid, vb, fb in _iterate(f, elements, plain, fast):
            if not fb:
                continue  # nothing from the first pass: the ordinary pass decides
            if sid in openings:
                held[sid] = (vb, fb)
            else:
                out.add(sid, vb, fb)
        t1 = time.perf_counter()
        wanted = {o.id(): o for sid in held for o in openings[sid]}
        boxes = {oid: _box(vb) for oid, vb, fb in _iterate(f, list(wanted.values()), plain, fast) if fb}
        again = []
        for sid, (vb, fb) in held.items():
            lo, hi = _box(vb) + np.array([[-_OPENING_MARGIN_M], [_OPENING_MARGIN_M]])
            reach = False
            for o in openings[sid]:
                b = boxes.get(o.id())
                if b is None or (np.all(b[1] >= lo) and np.all(b[0] <= hi)):
                    reach = True  # an opening we could not box counts as reaching
                    break
            if reach:
                again.append(sid)
            else:
                out.add(sid, vb, fb)
        out.flush()
        t2 = time.perf_counter()
        boolean = _boolean_kernel(kernel)
        simple = []
        if boolean is not None:
            simple = [
                f.by_id(sid)
                for sid in again
                if _straight_extrusions(f.by_id(sid)) and all(_straight_extrusions(o) for o in openings[sid])
            ]
        for sid, vb, fb in _iterate(f, simple, settings, boolean):
            if _subtraction_plausible(held[sid], (vb, fb)):
                out.add(sid, vb, fb)
        out.flush()
        ordinary = [e for e in elements if e.id() not in out.done]
        times.update(first=t1 - t_open, openings=t2 - t1, booleans=time.perf_counter() - t2)
    t3 = time.perf_counter()
    for sid, vb, fb in _iterate(f, ordinary, settings, kernel):
        out.add(sid, vb, fb)
    out.flush()
    times["ordinary"] = time.perf_counter() - t3
    for e in ordinary:
        if e.id() in out.done:
            continue
        shape, reason = _retry_or_reason(e, settings, kernel)
        if shape is not None:
            out.add(e.id(), bytes(shape.geometry.verts_buffer), bytes(shape.geometry.faces_buffer))
            out.flush()
        else:
            emit(("skip", e.id(), reason))
    return times


def _retry_or_reason(element, settings, kernel: str):
    """An element the iterator gave no shape for: ``(shape, None)`` if plain OpenCASCADE can
    make one after all, else ``(None, reason)`` with the kernel's own error message."""
    import ifcopenshell.geom

    reason = _failure_reason(element, settings, kernel)
    if kernel != "opencascade" and reason.startswith("geometry failed"):
        try:
            shape = ifcopenshell.geom.create_shape(settings, element, geometry_library="opencascade")
            if shape is not None and len(shape.geometry.faces):
                return shape, None
        except Exception:
            pass
    return None, reason


def _failure_reason(element, settings, kernel: str) -> str:
    """Why the iterator gave no shape: ask ``create_shape`` for its error message."""
    import ifcopenshell.geom

    rep = element.Representation
    if rep is None:
        return "no representation"
    reps = [r for r in rep.Representations or () if r.ContextOfItems is not None]
    if not any(
        getattr(r.ContextOfItems, "ContextType", None) in ("Model", None)
        and getattr(r, "RepresentationIdentifier", None)
        not in ("Axis", "FootPrint", "Box", "Annotation", "Profile")
        for r in reps
    ):
        return "no 3D body representation"
    try:
        shape = ifcopenshell.geom.create_shape(settings, element, geometry_library=kernel)
    except Exception as e:  # the kernel's message is the reason
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        msg = msg.split(" Product: ")[0].rstrip(".")  # the product is named by the caller anyway
        return f"geometry failed: {msg}"
    if shape is None or not len(shape.geometry.faces):
        return "geometry is empty"
    return "the iterator produced no shape"


#: Tests only: a worker running this kernel kills itself (SIGSEGV) after its first batch, as a
#: crashing geometry kernel would.  Passed to the worker explicitly, never read from the environment.
_TEST_CRASH_KERNEL: str | None = None


def _worker_main(
    path: str, kernel: str, tasks, q, worker: int, crash: bool = False, cull_openings: bool = True
) -> None:  # pragma: no cover - child
    """A geometry worker: opens the file once, then meshes chunks from ``tasks`` until ``None``."""
    t0 = time.perf_counter()
    emit = q.put
    if crash:

        def emit(msg, _put=q.put):
            _put(msg)
            if msg[0] == "shapes":
                time.sleep(0.2)  # let the queue's feeder thread flush the batch first
                import signal

                os.kill(os.getpid(), signal.SIGSEGV)

    passes: dict[str, float] = {}
    try:
        import ifcopenshell

        f = ifcopenshell.open(path)
        passes["open"] = time.perf_counter() - t0
        while True:
            task = tasks.get()
            if task is None:
                break
            k, ids = task
            for name, s in _extract_in_process(path, ids, kernel, emit, cull_openings, f).items():
                passes[name] = passes.get(name, 0.0) + s
            q.put(("chunk", worker, k))
    except BaseException as e:  # report, the parent decides
        q.put(("error", worker, f"{type(e).__name__}: {e}"))
    q.put(("done", worker, time.perf_counter() - t0, time.process_time(), passes))


def _mp_context():
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" in methods and sys.platform != "win32":
        ctx = multiprocessing.get_context("forkserver")
        try:
            # The server imports these once and every worker is forked from it: "__main__" (the
            # calling script, guarded) spares each worker re-importing it, with all it imports.
            ctx.set_forkserver_preload(["__main__", "ifcopenshell", "ifcopenshell.geom", "numpy", __name__])
        except Exception:  # pragma: no cover
            pass
        return ctx
    return multiprocessing.get_context("spawn")


def _chunks(ids: Sequence[int], weights: Sequence[float], n: int, per_worker: int = 4) -> list[list[int]]:
    """``ids`` in chunks of about ``1 / (n * per_worker)`` of the total weight, heaviest first.

    The workers take the next chunk whenever they finish one, so a cost estimate that is off (an
    opening that turns out not to reach its element, a machine busy with other work) costs at
    most the tail of one chunk; an element heavier than the target is a chunk of its own.
    """
    order = sorted(range(len(ids)), key=lambda k: -weights[k])
    target = sum(weights) / max(1, n * per_worker)
    chunks: list[list[int]] = []
    cur: list[int] = []
    w = 0.0
    for k in order:
        cur.append(ids[k])
        w += weights[k]
        if w >= target:
            chunks.append(cur)
            cur, w = [], 0.0
    if cur:
        chunks.append(cur)
    return chunks


def _cost_estimate(element) -> float:
    """Rough relative cost: representation items plus openings (booleans are the slow part)."""
    cost = 1.0
    rep = element.Representation
    if rep is not None:
        for r in rep.Representations or ():
            cost += len(r.Items or ())
    cost += 4.0 * len(getattr(element, "HasOpenings", None) or ())
    return cost


def _decode(verts: bytes, faces: bytes) -> tuple[np.ndarray, np.ndarray]:
    v = np.frombuffer(verts, dtype=np.float64).reshape(-1, 3).copy()
    fa = np.frombuffer(faces, dtype=np.int32).reshape(-1, 3).copy()
    return v, fa


def extract_meshes(
    path: str | Path,
    elements: Sequence,
    processes: int = 2,
    progress: ProgressCallback | None = None,
    kernel: str | None = None,
    on_started: Callable[[], None] | None = None,
    worker_times: list | None = None,
    notes: list | None = None,
    min_parallel: int = MIN_PARALLEL,
    cull_openings: bool = True,
    file=None,
    pass_times: dict | None = None,
) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], dict[int, str]]:
    """Triangle meshes of ``elements`` (ifcopenshell products of the file at ``path``).

    Args:
        path: the IFC file; each worker opens it itself.
        elements: products to mesh (from :func:`select_elements`).
        processes: worker processes; ``1`` (or a single element) runs in this process.
        progress: called as ``progress(done, total)`` as shapes arrive.
        kernel: ifcopenshell geometry library; ``None`` = :func:`default_kernel`.
        on_started: called once the workers run (the caller may do its own work meanwhile).
        worker_times: if given, each worker's ``(wall s, CPU s)`` is appended to it.
        notes: if given, what went wrong along the way (a crashed worker) is appended to it.
        min_parallel: fewer elements than this are meshed in this process: starting a worker
            (~0.2 s) costs more than a handful of elements take.
        cull_openings: subtract only the openings whose bounding box reaches the element's
            (see :func:`_extract_in_process`); ``False``: the iterator's ordinary pass for all.
        file: the open ``ifcopenshell.file`` of ``path``; meshing in this process uses it
            instead of parsing the file again.
        pass_times: if given, seconds per pass summed over the workers are added to it.

    Returns:
        ``(meshes, failures)``: ``meshes[step_id] = (vertices_m (V, 3) float64, faces (F, 3)
        int32)`` in world metres; ``failures[step_id] = reason``.
    """
    kernel = check_kernel(kernel)
    path = str(Path(path))
    meshes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    failures: dict[int, str] = {}
    todo = []
    for e in elements:
        if e.Representation is None:
            failures[e.id()] = "no representation"
        else:
            todo.append(e)
    total = len(elements)
    done_count = len(failures)

    def note(n: int) -> None:
        nonlocal done_count
        done_count += n
        if progress is not None:
            progress(min(done_count, total), total)

    if progress is not None:
        progress(done_count, total)

    def handle(msg: tuple) -> None:
        if msg[0] == "shapes":
            for sid, vb, fb in msg[1]:
                meshes[sid] = _decode(vb, fb)
            note(len(msg[1]))
        elif msg[0] == "skip":
            failures[msg[1]] = msg[2]
            note(1)

    def add_times(t: dict) -> None:
        if pass_times is not None:
            for name, s in t.items():
                pass_times[name] = pass_times.get(name, 0.0) + s

    processes = max(1, int(processes))
    if processes == 1 or len(todo) < max(2, int(min_parallel)):
        if on_started is not None:
            on_started()
        add_times(_extract_in_process(path, [e.id() for e in todo], kernel, handle, cull_openings, file))
        return meshes, failures

    ids = [e.id() for e in todo]
    chunks = _chunks(ids, [_cost_estimate(e) for e in todo], processes)
    crashed: list[str] = []
    pending = _run_workers(
        path,
        chunks,
        kernel,
        handle,
        on_started,
        worker_times,
        crashed,
        processes,
        cull_openings,
        add_times,
        file,
    )
    if pending:
        # A worker died (a kernel crash): retry what it left once, with plain OpenCASCADE.
        retry = sorted(pending - meshes.keys() - failures.keys())
        if notes is not None and crashed:
            notes.append(f"{'; '.join(crashed)}: {len(retry)} element(s) retried with opencascade")
        if retry:
            left = _run_workers(path, [retry], "opencascade", handle, None, None, crashed, 1, cull_openings)
            for sid in sorted(left - meshes.keys() - failures.keys()):
                failures[sid] = "geometry kernel crashed on this element or one processed with it"
                note(1)
    return meshes, failures


def check_kernel(kernel: str | None) -> str:
    """``kernel`` (``None``: :func:`default_kernel`) if this ifcopenshell has it, else ``IfcError``."""
    import ifcopenshell.geom

    if kernel is None:
        return default_kernel()
    parts = ("cgal-simple", "opencascade") if kernel == "hybrid-cgal-simple-opencascade" else (kernel,)
    try:
        ok = all(ifcopenshell.geom.has_geometry_library(k) for k in parts)
    except Exception:
        ok = False
    if not ok:
        known = ("opencascade", "cgal", "cgal-simple", "hybrid-cgal-simple-opencascade")
        have = [
            k
            for k in known
            if k == "hybrid-cgal-simple-opencascade" or ifcopenshell.geom.has_geometry_library(k)
        ]
        raise IfcError(f"geometry kernel {kernel!r} is not available (available: {', '.join(have)})")
    return kernel


def _run_workers(
    path: str,
    chunks: list[list[int]],
    kernel: str,
    handle,
    on_started,
    worker_times: list | None = None,
    crashed: list | None = None,
    processes: int = 2,
    cull_openings: bool = True,
    on_pass_times: Callable[[dict], None] | None = None,
    file=None,
) -> set[int]:
    """Mesh ``chunks`` of step ids in ``processes`` processes; return the ids of unfinished chunks.

    Each process takes the next chunk when it is free.  With ``file`` (the open file of
    ``path``) this process is one of them: it starts ``processes - 1`` workers, runs
    ``on_started`` while they start up, then meshes chunks itself until none are left (one file
    parse and one process start fewer than all-worker, which on a busy machine decides whether
    the second process gains anything).  Without ``file`` all ``processes`` are workers (the
    retry after a crash runs so: isolated).  A chunk a worker did not finish (it crashed) is
    returned for the caller to retry.
    """
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise IfcError(
            "load_model was called while a worker process was starting (an unguarded script re-run "
            "by multiprocessing): put the script's entry point under if __name__ == '__main__':"
        )
    local = file is not None
    n = max(1, min(int(processes) - int(local), len(chunks) - int(local)))
    ctx = _mp_context()
    q = ctx.Queue()
    tasks = ctx.Queue()
    for k, chunk in enumerate(chunks):
        tasks.put((k, chunk))
    for _ in range(n + int(local)):
        tasks.put(None)  # one stop signal for every process that takes chunks
    procs = []
    try:
        for i in range(n):
            crash = _TEST_CRASH_KERNEL is not None and kernel == _TEST_CRASH_KERNEL
            p = ctx.Process(
                target=_worker_main, args=(path, kernel, tasks, q, i, crash, cull_openings), daemon=True
            )
            p.start()
            procs.append(p)
    except Exception as e:  # no processes here (a sandbox, an embedded interpreter): do it inline
        for p in procs:
            p.terminate()
        if on_started is not None:
            on_started()
        ids = [i for c in chunks for i in c]
        try:
            _extract_in_process(path, ids, kernel, handle, cull_openings, file)
        except Exception as inner:  # pragma: no cover
            raise IfcError(f"geometry extraction failed: {inner} (after {e})") from None
        return set()
    if on_started is not None:
        on_started()
    finished: set[int] = set()
    chunks_done: set[int] = set()
    errors: dict[int, str] = {}

    def receive(msg) -> None:
        if msg[0] == "done":
            finished.add(msg[1])
            if worker_times is not None:
                worker_times.append((float(msg[2]), float(msg[3])))
            if on_pass_times is not None:
                on_pass_times(msg[4])
        elif msg[0] == "chunk":
            chunks_done.add(msg[2])
        elif msg[0] == "error":
            errors[msg[1]] = msg[2]
        else:
            handle(msg)

    while local:
        while True:  # what the workers sent meanwhile (progress keeps moving)
            try:
                receive(q.get_nowait())
            except queue_mod.Empty:
                break
        task = tasks.get()  # our own stop signal is in the queue, so this always returns
        if task is None:
            break
        k, ids = task
        t = _extract_in_process(path, ids, kernel, handle, cull_openings, file)
        if on_pass_times is not None:
            on_pass_times(t)
        chunks_done.add(k)
    while len(finished) < len(procs):
        try:
            msg = q.get(timeout=0.2)
        except queue_mod.Empty:
            dead = [i for i, p in enumerate(procs) if i not in finished and p.exitcode is not None]
            if dead:
                # give the queue a moment: a finished worker's last messages may still be in flight
                try:
                    msg = q.get(timeout=0.5)
                except queue_mod.Empty:
                    for i in dead:
                        finished.add(i)
                        errors[i] = f"worker exited with code {procs[i].exitcode}"
                    continue
            else:
                continue
        receive(msg)
    for p in procs:
        p.join(timeout=5)
        if p.is_alive():  # pragma: no cover
            p.terminate()
    q.close()
    tasks.close()
    tasks.cancel_join_thread()  # chunks left by dead workers: nobody will read them
    for i, msg in errors.items():
        code = procs[i].exitcode
        if code is not None and code > 0 and not msg.startswith("worker exited"):
            pass  # a Python error inside the worker: retried like a crash, reported if it recurs
        elif code is not None and code > 0:
            # Exited normally with an error before reporting anything: not a kernel crash but a
            # worker that could not start (most often a script without a __main__ guard).
            raise IfcError(
                f"geometry worker {i} exited with code {code} before finishing; if this runs from a "
                "script, guard its entry point with if __name__ == '__main__': (or use processes=1)"
            )
        if crashed is not None:
            crashed.append(f"geometry worker {i} ({kernel}) failed: {msg}")
    return {sid for k, chunk in enumerate(chunks) if k not in chunks_done for sid in chunk}


# ---------------------------------------------------------------------------------------------
# Loading


def load_model(
    path: str | Path,
    classes: Sequence[str] | None = None,
    systems: Sequence[str] | None = None,
    processes: int = 2,
    progress: ProgressCallback | None = None,
    kernel: str | None = None,
    keep_file: bool = True,
    min_parallel: int = MIN_PARALLEL,
    cull_openings: bool = True,
) -> IfcModel:
    """Load the selected elements of an IFC file as world-metre meshes with their metadata.

    Args:
        path: ``.ifc`` file (IFC2X3, IFC4, IFC4X3; any length unit).
        classes: IFC classes to load (subtypes included); default :data:`DEFAULT_CLASSES`.
            A class that does not exist in the file's schema raises ``IfcError``.
        systems: keep only elements in one of these systems (name, GlobalId or predefined type).
        processes: geometry worker processes (2 = both cores of the target machine).
        progress: ``progress(done, total)`` during geometry extraction.
        kernel: ifcopenshell geometry library (default :func:`default_kernel`).
        keep_file: keep the opened ``ifcopenshell.file`` on the model (for :func:`wall_face`).
        min_parallel: models with fewer elements are meshed in this process.
        cull_openings: subtract only openings whose bounding box reaches the element's (the
            same solids, measured faster); ``False``: every opening the ordinary way.

    Returns:
        :class:`IfcModel`.  Elements in file order; failures in ``skipped`` with reasons.
    """
    import ifcopenshell.util.unit as uu

    t0 = time.perf_counter()
    path = Path(path)
    f = open_ifc(path)
    t_open = time.perf_counter()
    unit_scale = float(uu.calculate_unit_scale(f))
    elements, counts, classes, membership = select_elements(f, classes, systems)
    t_select = time.perf_counter()
    infos: dict[int, ElementInfo] = {}
    info_cache: dict = {}

    def metadata() -> None:
        # Runs while the workers mesh: the parent is otherwise idle.
        for e in elements:
            if e.id() not in infos:
                infos[e.id()] = element_info(e, unit_scale, info_cache)

    meta_time = [0.0, 0.0]

    def on_started() -> None:
        tm, cm = time.perf_counter(), time.process_time()
        metadata()
        meta_time[0] = time.perf_counter() - tm
        meta_time[1] = time.process_time() - cm

    kernel = check_kernel(kernel)
    worker_times: list[tuple[float, float]] = []
    notes: list[str] = []
    pass_times: dict[str, float] = {}
    meshes, failures = extract_meshes(
        path,
        elements,
        processes,
        progress,
        kernel,
        on_started,
        worker_times,
        notes,
        min_parallel,
        cull_openings=cull_openings,
        file=f,
        pass_times=pass_times,
    )
    metadata()
    t_geom = time.perf_counter()

    loaded: list[ElementMesh] = []
    skipped: list[SkippedElement] = []
    for e in sorted(elements, key=lambda x: x.id()):
        info = infos[e.id()]
        if e.id() in meshes:
            v, fa = meshes[e.id()]
            if len(fa) == 0:
                skipped.append(SkippedElement(info.global_id, info.ifc_class, info.name, "geometry is empty"))
            elif not np.all(np.isfinite(v)):
                skipped.append(SkippedElement(info.global_id, info.ifc_class, info.name, "geometry has NaN"))
            else:
                loaded.append(ElementMesh(info, v, fa))
                for cls in membership[e.id()]:
                    counts[cls]["loaded"] += 1
                continue
        else:
            reason = failures.get(e.id(), "no geometry produced")
            skipped.append(SkippedElement(info.global_id, info.ifc_class, info.name, reason))
        for cls in membership[e.id()]:
            counts[cls]["skipped"] += 1
    t_end = time.perf_counter()
    return IfcModel(
        path=path,
        schema=f.schema,
        length_unit=_length_unit_name(f),
        unit_scale_m=unit_scale,
        classes=classes,
        systems_filter=tuple(systems) if systems else None,
        elements=loaded,
        skipped=skipped,
        counts=counts,
        timings_s={
            "open": t_open - t0,
            "select": t_select - t_open,
            "geometry": t_geom - t_select,
            "metadata_overlapped": meta_time[0],
            "metadata_cpu": meta_time[1],
            "workers": max((w for w, _ in worker_times), default=0.0),
            "workers_cpu": max((c for _, c in worker_times), default=0.0),
            "workers_cpu_total": sum(c for _, c in worker_times),
            "assemble": t_end - t_geom,
            "total": t_end - t0,
            **{f"pass_{k}": v for k, v in pass_times.items()},
        },
        kernel=kernel,
        processes=1 if int(processes) <= 1 or len(elements) < max(2, int(min_parallel)) else int(processes),
        notes=notes,
        file=f if keep_file else None,
    )


# ---------------------------------------------------------------------------------------------
# The wall to project on


@dataclass(frozen=True)
class WallFace:
    """The room-side face of an ``IfcWall`` as a :class:`WallFrame`, with the wall's sizes.

    The frame's origin is the face's bottom-left corner seen from the room, x runs along the
    wall (``length_mm``), y up (``height_mm``), the normal points into the room; ``side`` says
    which side of the wall's local y axis the room is on (``"-y"`` or ``"+y"``).
    """

    global_id: str
    name: str | None
    frame: WallFrame
    thickness_mm: float
    length_mm: float
    height_mm: float
    side: str

    @property
    def rect_mm(self) -> tuple[float, float, float, float]:
        """The face in wall mm: ``(0, 0, length_mm, height_mm)``."""
        return (0.0, 0.0, self.length_mm, self.height_mm)

    def to_dict(self) -> dict:
        return {
            "global_id": self.global_id,
            "name": self.name,
            "frame": self.frame.to_dict(),
            "thickness_mm": self.thickness_mm,
            "length_mm": self.length_mm,
            "height_mm": self.height_mm,
            "side": self.side,
        }


def wall_face_from_file(
    f,
    global_id: str,
    side: str = "auto",
    behind_points_m: np.ndarray | None = None,
    kernel: str | None = None,
) -> WallFace:
    """The face of the ``IfcWall`` ``global_id`` of ``f`` that looks into the room.

    The wall's placement gives its axes (local x along the wall, local y across, local z up);
    its body mesh gives the thickness (extent along local y), length and height.  ``side``:
    ``"-y"`` (room on the wall's local -y side), ``"+y"``, or ``"auto"``: the side that has fewer
    of ``behind_points_m`` ``(N, 3)`` (the model's elements lie behind the wall), ``"-y"`` on a tie.
    """
    import ifcopenshell.geom
    import ifcopenshell.util.placement as up
    import ifcopenshell.util.unit as uu

    if side not in ("auto", "-y", "+y"):
        raise IfcError(f"wall side must be 'auto', '-y' or '+y', got {side!r}")
    try:
        wall = f.by_guid(global_id)
    except RuntimeError:
        named = [w for w in f.by_type("IfcWall") if w.Name == global_id]
        if len(named) != 1:
            why = "several walls have that name" if named else "no wall has that GlobalId or name"
            raise IfcError(f"wall {global_id!r} not found in the file: {why}") from None
        wall = named[0]
    if not wall.is_a("IfcWall"):
        raise IfcError(f"{global_id} is an {wall.is_a()}, not an IfcWall")
    if wall.ObjectPlacement is None:
        raise IfcError(f"wall {global_id} has no placement")
    scale = float(uu.calculate_unit_scale(f))
    m = np.asarray(up.get_local_placement(wall.ObjectPlacement), dtype=np.float64)
    axes = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
    origin_m = m[:3, 3] * scale
    try:
        shape = ifcopenshell.geom.create_shape(
            _geom_settings(), wall, geometry_library=kernel or default_kernel()
        )
        verts = np.frombuffer(shape.geometry.verts_buffer, dtype=np.float64).reshape(-1, 3)
    except Exception as e:
        raise IfcError(
            f"wall {global_id}: its geometry failed ({str(e).strip() or type(e).__name__})"
        ) from None
    if len(verts) < 4:
        raise IfcError(f"wall {global_id}: its geometry is empty")
    local = (verts - origin_m) @ axes  # columns: along, across, up
    lo, hi = local.min(axis=0), local.max(axis=0)
    thickness_m = float(hi[1] - lo[1])
    if thickness_m <= 0:
        raise IfcError(f"wall {global_id}: zero thickness")
    if side == "auto":
        side = "-y"
        if behind_points_m is not None and len(behind_points_m):
            y = (np.asarray(behind_points_m, dtype=np.float64) - origin_m) @ axes[:, 1]
            behind_if_room_minus = int(np.sum(y > hi[1]))
            behind_if_room_plus = int(np.sum(y < lo[1]))
            if behind_if_room_plus > behind_if_room_minus:
                side = "+y"
    ax, ay = axes[:, 0], axes[:, 1]
    if side == "-y":
        normal, x_axis = -ay, ax
        corner_local = np.array([lo[0], lo[1], lo[2]])
    else:
        normal, x_axis = ay, -ax
        corner_local = np.array([hi[0], hi[1], lo[2]])
    corner_m = origin_m + axes @ corner_local
    try:
        frame = WallFrame(corner_m, x_axis, normal)
    except GeometryError as e:
        raise IfcError(f"wall {global_id}: {e}") from None
    return WallFace(
        global_id=wall.GlobalId,
        name=wall.Name,
        frame=frame,
        thickness_mm=thickness_m * 1000.0,
        length_mm=float(hi[0] - lo[0]) * 1000.0,
        height_mm=float(hi[2] - lo[2]) * 1000.0,
        side=side,
    )


def wall_face(model: IfcModel, global_id: str, side: str = "auto") -> WallFace:
    """:func:`wall_face_from_file` for a loaded model; ``auto`` puts the model's elements behind."""
    f = model.file if model.file is not None else open_ifc(model.path)
    centroids = np.array([e.vertices_m.mean(axis=0) for e in model.elements]) if model.elements else None
    return wall_face_from_file(f, global_id, side, centroids, model.kernel)


def auto_wall_frame(model: IfcModel, normal_xy: tuple[float, float] = (0.0, -1.0)):
    """A vertical wall just in front of the whole model, for files without a wall to pick.

    The plane touches the model's bounding box on the side ``normal_xy`` points to (default: the
    world -Y side, looking at the model from the front), x runs along world +X (for the default
    normal).  Returns ``(WallFrame, window_mm)`` with the window covering the model.
    """
    b = model.bounds_m()
    if b is None:
        raise IfcError(
            f"{model.path.name}: no elements loaded, so there is nothing to put a wall in front of"
        )
    n = np.array([float(normal_xy[0]), float(normal_xy[1]), 0.0])
    if not np.linalg.norm(n) > 0:
        raise IfcError("normal_xy must not be zero")
    n /= np.linalg.norm(n)
    frame0 = WallFrame.vertical(np.zeros(3), n[:2])
    corners = np.array([[x, y, z] for x in b[:, 0] for y in b[:, 1] for z in b[:, 2]])
    local = frame0.to_wall_mm(corners)
    lo, hi = local.min(axis=0), local.max(axis=0)
    origin = frame0.to_world_m(np.array([[lo[0], lo[1], hi[2]]]))[0]
    frame = WallFrame(origin, frame0.x_axis, frame0.normal)
    return frame, (0.0, 0.0, float(hi[0] - lo[0]), float(hi[1] - lo[1]))
