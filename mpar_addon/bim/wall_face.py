"""The wall to project on, from an IFC model: the room-side face of an ``IfcWall`` as a wall frame.

:func:`wall_face` takes a wall of the file (by GlobalId or name); :func:`auto_wall_frame` puts a
vertical wall in front of a model that has none to pick.  World coordinates are metres (the
model's meshes, :mod:`mpar_addon.bim.model`), wall sizes millimetres (:mod:`mpar_addon.wall`).
Errors raise :class:`mpar_addon.errors.IfcError` with a one-line message.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError, IfcError
from ..wall import WallFrame
from .extract import _geom_settings, default_kernel
from .model import IfcModel, open_ifc

__all__ = ["WallFace", "wall_face", "wall_face_from_file", "auto_wall_frame"]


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
