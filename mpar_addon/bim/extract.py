"""Geometry extraction: ifcopenshell products as world-metre triangle meshes, in worker processes.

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
box and 0.0001 % in area, in half the time.  No pass keeps a result that is not a mesh (empty,
NaN, face indices beyond the vertices: :func:`_mesh_ok`); what the ordinary pass's kernel leaves
that way gets a last pass with ifcopenshell's default kernel, :data:`DEFAULT_KERNEL` (cgal-simple
gives walls with openings empty), so an element the default iterator shapes is never lost.  An
element whose geometry still fails comes back with the default kernel's reason.  A worker that crashes (a segfault in a geometry kernel) has its unfinished chunk
retried once with plain OpenCASCADE in a new worker, then reported as failed; a crash in the
calling process's own share is not caught (as with ``processes=1``).

Meshes travel between processes as raw bytes: vertices ``(V, 3)`` float64 world metres, faces
``(F, 3)`` int32.  Errors: an unavailable kernel or an unusable process set-up raises
:class:`mpar_addon.errors.IfcError` with a one-line message.
"""

from __future__ import annotations

import multiprocessing
import os
import queue as queue_mod
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..errors import IfcError

__all__ = [
    "DEFAULT_KERNEL",
    "MIN_PARALLEL",
    "ProgressCallback",
    "default_kernel",
    "check_kernel",
    "extract_meshes",
]

ProgressCallback = Callable[[int, int], None]
#: Below this many elements, geometry runs in the calling process (see :func:`extract_meshes`).
MIN_PARALLEL = 24
#: ifcopenshell's own default geometry library: what its iterator shapes, the loader never loses.
DEFAULT_KERNEL = "opencascade"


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


def _mesh_ok(verts: bytes, faces: bytes) -> bool:
    """Is this a mesh at all: triangles, finite vertices, every face index a vertex?

    A kernel that fails quietly gives an empty buffer (cgal-simple on a wall with openings),
    one that goes wrong can give NaN; neither is kept, the next pass decides.
    """
    if not faces or not verts or len(verts) % 24 or len(faces) % 12:
        return False
    v = np.frombuffer(verts, dtype=np.float64)
    fa = np.frombuffer(faces, dtype=np.int32)
    return bool(np.all(np.isfinite(v)) and fa.min() >= 0 and fa.max() < len(v) // 3)


def _subtraction_plausible(whole: tuple[bytes, bytes], cut: tuple[bytes, bytes]) -> bool:
    """Can ``cut`` be ``whole`` minus something: a mesh, inside its box, not larger, not empty?"""
    if not _mesh_ok(*cut):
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
            if not _mesh_ok(vb, fb):
                continue  # nothing usable from the first pass: the ordinary pass decides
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
        if _mesh_ok(vb, fb):
            out.add(sid, vb, fb)
    out.flush()
    t4 = time.perf_counter()
    times["ordinary"] = t4 - t3
    rest = [e for e in ordinary if e.id() not in out.done]
    if rest and kernel != DEFAULT_KERNEL:
        # What another kernel left empty or failed on, ifcopenshell's default kernel may shape:
        # the loader never loses an element the default iterator shapes.
        for sid, vb, fb in _iterate(f, rest, settings, DEFAULT_KERNEL):
            if _mesh_ok(vb, fb):
                out.add(sid, vb, fb)
        out.flush()
        times["default_kernel"] = time.perf_counter() - t4
    for e in rest:
        if e.id() in out.done:
            continue
        shape, reason = _shape_or_reason(e, settings)
        if shape is not None:
            out.add(e.id(), *shape)
            out.flush()
        else:
            emit(("skip", e.id(), reason))
    return times


def _shape_or_reason(element, settings) -> tuple[tuple[bytes, bytes] | None, str | None]:
    """An element no iterator pass gave a mesh for: ``((verts, faces), None)`` if the default
    kernel's ``create_shape`` makes one after all, else ``(None, reason)`` with its own error."""
    import ifcopenshell.geom

    rep = element.Representation
    if rep is None:
        return None, "no representation"
    reps = [r for r in rep.Representations or () if r.ContextOfItems is not None]
    if not any(
        getattr(r.ContextOfItems, "ContextType", None) in ("Model", None)
        and getattr(r, "RepresentationIdentifier", None)
        not in ("Axis", "FootPrint", "Box", "Annotation", "Profile")
        for r in reps
    ):
        return None, "no 3D body representation"
    try:
        shape = ifcopenshell.geom.create_shape(settings, element, geometry_library=DEFAULT_KERNEL)
    except Exception as e:  # the kernel's message is the reason
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        msg = msg.split(" Product: ")[0].rstrip(".")  # the product is named by the caller anyway
        return None, f"geometry failed: {msg}"
    if shape is None or not len(shape.geometry.faces):
        return None, "geometry is empty"
    mesh = bytes(shape.geometry.verts_buffer), bytes(shape.geometry.faces_buffer)
    if not _mesh_ok(*mesh):
        return None, "geometry has NaN or bad face indices"
    return mesh, None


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
        elements: products to mesh (from :func:`mpar_addon.bim.model.select_elements`).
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
