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
    :func:`load_model` meshes the selection with :func:`mpar_addon.bim.extract.extract_meshes`
    (worker processes, kernels, opening culling) while this process reads the metadata.  An
    element whose geometry fails is listed in :attr:`IfcModel.skipped` with the reason; the model
    never fails as a whole because one element did.  The wall to project on is
    :mod:`mpar_addon.bim.wall_face`.

Errors: anything wrong with the file or the request raises :class:`mpar_addon.errors.IfcError`
with a one-line message.
"""

from __future__ import annotations

import math
import os
import time
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import GeometryError, IfcError
from .extract import MIN_PARALLEL, ProgressCallback, check_kernel, extract_meshes

__all__ = [
    "DEFAULT_CLASSES",
    "NEVER_LOADED",
    "SystemRef",
    "ElementInfo",
    "ElementMesh",
    "SkippedElement",
    "IfcModel",
    "open_ifc",
    "check_classes",
    "select_elements",
    "FileContents",
    "file_contents",
    "element_info",
    "load_model",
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

    Catches: a missing or empty file, a file that is not IFC, a truncated STEP file, an
    unknown schema, an ``.ifczip`` that is not a zip archive or holds no ``.ifc``.  Returns the ``ifcopenshell.file``.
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
    except zipfile.BadZipFile:  # ifcopenshell opens an .ifczip as a zip archive
        raise IfcError(f"{path}: not a readable .ifczip (not a zip archive)") from None
    except LookupError:  # an archive without an .ifc (or .ifcXML) inside
        raise IfcError(f"{path}: the archive holds no .ifc file") from None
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


@dataclass(frozen=True)
class FileContents:
    """What an IFC file holds to choose from before loading it.

    ``classes``: ``(ifc_class, count, default)`` per concrete class of its elements
    (``IfcElement`` subtypes, openings and virtual elements left out, each counted once under its
    own class), ``default`` when :data:`DEFAULT_CLASSES` includes it; by count, then name.
    ``systems``: ``(global_id, label, count)`` per system (``IfcSystem`` and subtypes, zones
    left out) with the elements grouped in it, by label.
    """

    classes: tuple[tuple[str, int, bool], ...]
    systems: tuple[tuple[str, str, int], ...]


def file_contents(f) -> FileContents:
    """:class:`FileContents` of the open ``ifcopenshell.file`` ``f`` (metadata only, no geometry)."""
    counts: dict[str, int] = {}
    default: dict[str, bool] = {}
    for e in f.by_type("IfcElement"):
        if any(e.is_a(n) for n in NEVER_LOADED):
            continue
        cls = e.is_a()
        counts[cls] = counts.get(cls, 0) + 1
        if cls not in default:
            default[cls] = any(e.is_a(d) for d in DEFAULT_CLASSES)
    classes = tuple(sorted(((c, n, default[c]) for c, n in counts.items()), key=lambda x: (-x[1], x[0])))
    systems = []
    for s in f.by_type("IfcSystem"):
        if s.is_a("IfcZone"):
            continue
        members = {
            o.id()
            for rel in getattr(s, "IsGroupedBy", None) or ()
            for o in rel.RelatedObjects or ()
            if o.is_a("IfcElement")
        }
        ref = SystemRef(s.GlobalId, s.Name or "", s.is_a(), getattr(s, "PredefinedType", None))
        systems.append((s.GlobalId, ref.label, len(members)))
    return FileContents(classes, tuple(sorted(systems, key=lambda x: (x[1].lower(), x[0]))))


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
    file=None,
) -> IfcModel:
    """Load the selected elements of an IFC file as world-metre meshes with their metadata.

    Args:
        path: ``.ifc`` file (IFC2X3, IFC4, IFC4X3; any length unit).
        classes: IFC classes to load (subtypes included); default :data:`DEFAULT_CLASSES`.
            A class that does not exist in the file's schema raises ``IfcError``.
        systems: keep only elements in one of these systems (name, GlobalId or predefined type).
        processes: geometry worker processes (2 = both cores of the target machine).
        progress: ``progress(done, total)`` during geometry extraction.
        kernel: ifcopenshell geometry library (default :func:`~mpar_addon.bim.extract.default_kernel`).
        keep_file: keep the opened ``ifcopenshell.file`` on the model (for :func:`~mpar_addon.bim.wall_face.wall_face`).
        min_parallel: models with fewer elements are meshed in this process.
        cull_openings: subtract only openings whose bounding box reaches the element's (the
            same solids, measured faster); ``False``: every opening the ordinary way.
        file: an ``ifcopenshell.file`` already open (an authoring tool's in-memory model, with
            edits not saved yet): it is used instead of reading ``path``, which then only names
            the model, and the geometry runs in this process (workers would read the disk).

    Returns:
        :class:`IfcModel`.  Elements in file order; failures in ``skipped`` with reasons.
    """
    import ifcopenshell.util.unit as uu

    t0 = time.perf_counter()
    path = Path(path)
    if file is not None:
        if not hasattr(file, "by_type") or not hasattr(file, "schema"):
            raise IfcError(f"file must be an open ifcopenshell.file, got {type(file).__name__}")
        f = file
        processes = 1
    else:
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
