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
:func:`record_detection` does it safely (:class:`WriteBack`): under an advisory lock on the
model, so concurrent write-backs run one after another and none is lost; refusing a model the
parser read only in part, a result the validator finds worse, and a file another program
changed meanwhile; cleaning up the temporary files of killed runs.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import glob
import hashlib
import math
import os
import re
import secrets
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import IfcError
from .model import open_ifc

__all__ = [
    "Detection",
    "WriteBack",
    "add_detected_pipe",
    "check_nothing_dropped",
    "lock_path",
    "record_detection",
    "remove_stale_temporaries",
    "save_ifc_atomic",
    "DETECTION_PSET",
]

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
    """Write ``f`` to ``path`` through a temporary file and a rename (never half-written).

    The temporary file is named ``.<name>.mpar-writeback-<pid>-<random>.tmp.ifc`` beside
    ``path``: a run killed mid-save leaves only that, which a later write-back removes
    (:func:`remove_stale_temporaries`).
    """
    path = Path(path)
    if path.suffix.lower() != ".ifc":
        raise IfcError(f"write-back saves STEP .ifc files, got {path.name}")
    tmp = path.parent / f"{_TMP_PREFIX.format(name=path.name)}{os.getpid()}-{secrets.token_hex(4)}.tmp.ifc"
    try:
        f.write(str(tmp))
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        try:
            os.chmod(tmp, path.stat().st_mode & 0o777)
        except FileNotFoundError:
            pass
        os.replace(tmp, path)
    except OSError as e:
        raise IfcError(f"cannot write {path}: {e.strerror or e}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path


# ---------------------------------------------------------------------------------------------
# Safe write-back: a lock, a conflict check, the model checked before and after


_TMP_PREFIX = ".{name}.mpar-writeback-"
STALE_TMP_S = 600.0  # a temporary file this old is a dead run's (a save takes seconds)
_STEP_STRING = re.compile(rb"'(?:[^']|'')*'")
_REFERENCE = re.compile(rb"(?<![A-Za-z0-9_])#(\d+)(?!\d)(?!\s*=)")
_ENTITY_START = re.compile(rb"(?:^|;)\s*#(\d+)\s*=\s*([A-Za-z0-9_]+)", re.MULTILINE)


def lock_path(model_path: str | Path) -> Path:
    """The advisory lock file of a model: ``.<name>.mpar-lock`` beside it."""
    p = Path(model_path)
    return p.parent / f".{p.name}.mpar-lock"


def remove_stale_temporaries(model_path: str | Path, older_than_s: float = STALE_TMP_S) -> list[Path]:
    """Remove the temporary files a killed write-back left beside ``model_path``.

    Call it holding the model's lock: a live write-back holds it while its temporary file
    exists, so a temporary file then belongs to a dead run when its process is gone or it is
    older than ``older_than_s``.  Also removes the ``.<name>.*.tmp.ifc`` files of plain atomic
    saves older than ``older_than_s``.  Returns what was removed.
    """
    p = Path(model_path)
    now = time.time()
    removed = []
    for tmp in p.parent.glob(f".{glob.escape(p.name)}.*.tmp.ifc"):
        try:
            age = now - tmp.stat().st_mtime
        except FileNotFoundError:
            continue
        dead = False
        m = re.match(re.escape(_TMP_PREFIX.format(name=p.name)) + r"(\d+)-", tmp.name)
        if m:
            dead = not _process_alive(int(m.group(1)))
        if dead or age > older_than_s:
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _fingerprint(path: Path) -> tuple:
    st = path.stat()
    return (st.st_ino, st.st_size, st.st_mtime_ns, hashlib.sha256(path.read_bytes()).hexdigest())


def entities_in_text(path: str | Path) -> tuple[dict[int, bytes], list[int], set[int]]:
    """What a STEP file's text holds: ``({id: entity name}, ids defined twice, ids referred to)``."""
    data = Path(path).read_bytes()
    start = data.find(b"DATA;")
    body = data[start:] if start >= 0 else data
    body = _STEP_STRING.sub(b"''", body)  # a string may hold '#12' or ';' as text
    defined: dict[int, bytes] = {}
    twice = []
    for m in _ENTITY_START.finditer(body):
        i = int(m.group(1))
        if i in defined:
            twice.append(i)
        defined[i] = m.group(2)
    refs = {int(x) for x in _REFERENCE.findall(body)}
    return defined, twice, refs


def check_nothing_dropped(f, path: str | Path) -> None:
    """Raise :class:`IfcError` if the text and what the parser made of it differ: an entity not
    read (a misspelt or unknown entity name is skipped by the parser: saving would lose it and
    leave the attributes that pointed at it empty), an id defined twice (one would be lost), a
    reference to an entity that is not in the file (saving would empty it)."""
    in_text, twice, refs = entities_in_text(path)
    if twice:
        raise IfcError(f"{path}: entity #{twice[0]} is defined twice; nothing written: saving would drop one")
    parsed = {e.id() for e in f}
    missing = sorted(set(in_text) - parsed)
    if missing:
        shown = ", ".join(f"#{i}={in_text[i].decode('ascii', 'replace')[:40]}" for i in missing[:3])
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise IfcError(
            f"{path}: {len(missing)} of {len(in_text)} entities were not read ({shown}{more}: "
            f"misspelt, or not in {f.schema}); nothing written: saving would drop them"
        )
    dangling = sorted(refs - set(in_text))
    if dangling:
        raise IfcError(
            f"{path}: #{dangling[0]} is referred to but not in the file"
            + (f" (and {len(dangling) - 1} more)" if len(dangling) > 1 else "")
            + "; nothing written: saving would leave those attributes empty"
        )


def _validation_issues(f, max_entities: int) -> set[str] | None:
    """ifcopenshell's validator's findings (``None``: the model is too large to check here)."""
    import ifcopenshell.validate

    if sum(1 for _ in f) > max_entities:
        return None
    logger = ifcopenshell.validate.json_logger()
    ifcopenshell.validate.validate(f, logger)
    return {str(s.get("message", s))[:300] for s in logger.statements}


class WriteBack:
    """A model opened for write-back: the lock held, read once, saved only if safe.

    ``with WriteBack(path) as wb: add_detected_pipe(wb.model, det); wb.save()``

    * An advisory lock (``fcntl.flock`` on :func:`lock_path`) is taken first and held until the
      end: concurrent MPAR write-backs to one model run one after the other, each on the
      previous one's result, so none is lost.  Waiting longer than ``lock_timeout_s`` is an
      :class:`IfcError`.
    * Stale temporary files of killed runs are removed (:func:`remove_stale_temporaries`).
    * The model is read and checked: nothing dropped by the parser (:func:`check_nothing_dropped`),
      and ifcopenshell's validator run (models up to ``validate_max_entities`` entities).
    * :meth:`save` refuses when the validator finds a problem the model did not have before,
      or when the file changed since it was read (a writer that does not take the lock):
      nothing is written then, and the message says so.
    """

    def __init__(
        self,
        path: str | Path,
        out_path: str | Path | None = None,
        *,
        lock_timeout_s: float = 120.0,
        validate_max_entities: int = 200_000,
    ) -> None:
        self.path = Path(path)
        self.out_path = Path(out_path) if out_path is not None else self.path
        self.lock_timeout_s = float(lock_timeout_s)
        self.validate_max_entities = int(validate_max_entities)
        self.model = None
        self._locks: list[int] = []
        self._fingerprint: tuple | None = None
        self._issues_before: set[str] | None = None

    def __enter__(self) -> WriteBack:
        if not self.path.is_file():
            raise IfcError(f"IFC file not found: {self.path}")
        try:
            self.out_path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise IfcError(f"cannot create {self.out_path.parent}: {e.strerror or e}") from None
        try:
            for target in sorted({self.path.resolve(), self.out_path.resolve()}):
                self._lock(target)
                remove_stale_temporaries(target)
            self.model = open_ifc(self.path)
            self._fingerprint = _fingerprint(self.path)
            check_nothing_dropped(self.model, self.path)
            self._issues_before = _validation_issues(self.model, self.validate_max_entities)
        except BaseException:
            self._unlock()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._unlock()

    def save(self) -> Path:
        """Validate, check for a conflicting writer, save atomically; see the class docstring."""
        if self.model is None:
            raise IfcError("WriteBack.save outside its with-block")
        if self._issues_before is not None:
            new = _validation_issues(self.model, self.validate_max_entities) or set()
            added = sorted(new - self._issues_before)
            if added:
                raise IfcError(
                    f"{self.path}: the model would not be valid after the write-back "
                    f"({len(added)} new problem(s), first: {added[0][:200]}); nothing written"
                )
        try:
            now = _fingerprint(self.path)
        except FileNotFoundError:
            now = None
        if now != self._fingerprint:
            raise IfcError(
                f"{self.path} changed since it was read (another program wrote it without "
                "MPAR's lock); nothing written: record again to add to the new version"
            )
        return save_ifc_atomic(self.model, self.out_path)

    def _lock(self, target: Path) -> None:
        lp = lock_path(target)
        try:
            fd = os.open(lp, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        except OSError as e:
            raise IfcError(f"cannot create the lock file {lp}: {e.strerror or e}") from None
        self._locks.append(fd)
        deadline = time.monotonic() + self.lock_timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise IfcError(
                        f"{target} is being written by another MPAR process (waited "
                        f"{self.lock_timeout_s:g} s for {lp.name}); nothing written"
                    ) from None
                time.sleep(0.05)

    def _unlock(self) -> None:
        while self._locks:
            fd = self._locks.pop()
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)


def record_detection(
    path: str | Path,
    detection: Detection,
    out_path: str | Path | None = None,
    *,
    lock_timeout_s: float = 120.0,
) -> str:
    """Open ``path``, add ``detection``, save atomically to ``out_path`` (default: in place),
    under the model's lock and with its checks (:class:`WriteBack`).

    Returns the new element's GlobalId.
    """
    with WriteBack(path, out_path, lock_timeout_s=lock_timeout_s) as wb:
        element = add_detected_pipe(wb.model, detection)
        gid = element.GlobalId
        wb.save()
    return gid
