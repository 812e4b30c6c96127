"""Meshes for the BIM tests: a closed box, element meshes, the test wall (world plane y = 0, room at
y < 0, x along +X, y up) wall scenes on it, and a projector looking at a part of it."""

from __future__ import annotations

import numpy as np

from mpar_addon.bim.model import ElementInfo, ElementMesh
from mpar_addon.bim.projection import static_projector_from_wall
from mpar_addon.bim.wall_scene import WallScene
from mpar_addon.rig import Intrinsics, invert_rigid, look_at
from mpar_addon.wall import WallFrame


def box_mesh(lo, hi):
    """A closed, outward-oriented box (world metres)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array(
        [
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y1, z0],
            [x0, y1, z0],
            [x0, y0, z1],
            [x1, y0, z1],
            [x1, y1, z1],
            [x0, y1, z1],
        ],
        dtype=float,
    )
    f = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [2, 3, 7],
            [2, 7, 6],
            [1, 2, 6],
            [1, 6, 5],
            [3, 0, 4],
            [3, 4, 7],
        ]
    )
    return v, f


def mesh(name, v, f, cls="IfcPipeSegment"):
    return ElementMesh(ElementInfo(global_id=name, ifc_class=cls, name=name), v, f)


def merged(*parts):
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.vstack(vs), np.vstack(fs)


WALL = WallFrame(np.zeros(3), [1.0, 0.0, 0.0], [0.0, -1.0, 0.0])


def scene_of(*meshes, window=None):
    return WallScene.build(list(meshes), WALL, window)


def projector_view(window):
    x0, y0, x1, y1 = window
    proj = Intrinsics.from_throw_ratio(1280, 720, 1.2)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    wall3d_from_proj = look_at([cx, cy, (x1 - x0) * 1.3], [cx, cy, 0.0])
    return static_projector_from_wall(proj, invert_rigid(wall3d_from_proj))
