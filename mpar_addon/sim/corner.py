"""The simulated rig in front of several surfaces: a corner of two walls, tags and light on both.

:class:`SurfaceSimRig` is :class:`~mpar_addon.sim.rig.SimRig` (the same optics, noise and 8-bit
pipeline) with the room's :class:`~mpar_addon.surfaces.Surface` list instead of one wall plane.
Poses are ``room3d_from_projector3d`` (the room frame is the main wall's 3D frame,
:mod:`mpar_addon.surfaces`).  Per supersampled camera pixel, in linear light::

    radiance = albedo(first surface point on the ray) * (ambient + gain * light)

where ``light`` is the projector pixel that lights that point, counted only if the point is the
first surface the projector's own ray meets (a surface in front casts its shadow) and lies in
front of the projector.  :func:`corner_scene` is the built-in corner and :func:`corner_pose` a
random hand-held pose looking into it.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..rig import Intrinsics, RigModel, invert_rigid, look_at, rigid, rotation_xyz
from ..surfaces import Surface, device_px_from_surface, main_wall, surface_id_map, tag_corners_room_mm
from ..tags import Tag, TagLayout
from .rig import SimRig, SimSource

__all__ = [
    "SurfaceSimRig",
    "CornerSimSource",
    "corner_scene",
    "corner_pose",
    "corner_trajectory",
    "CORNER_X_MM",
]

#: The built-in corner: the main wall runs from x = 0 to the corner at x = CORNER_X_MM, where the
#: side wall turns into the room (its face looks along room -x).
CORNER_X_MM = 2400.0
WALL_HEIGHT_MM = 2400.0
SIDE_DEPTH_MM = 2400.0


def corner_scene(tag_size_mm: float = 120.0, pitch_mm: float = 400.0) -> tuple[TagLayout, list[Surface]]:
    """The built-in corner: two walls at 90 degrees, tags on both.

    The main wall (``"wall"``, the room frame's ``z = 0``) is 2.4 m x 2.4 m; the side wall
    (``"side"``) stands at ``x = 2400`` mm, 2.4 m deep into the room, its content frame's x
    running from the corner into the room (so a line at one height continues across the
    corner), y up.  Tags: a ``pitch_mm`` grid on each wall (5 x 4 on the main wall, 5 x 4 on the
    side wall, ids 0..19 and 20..39), from 200 mm off the corner.
    """
    wall = main_wall(
        "wall", [[0.0, 0.0], [CORNER_X_MM, 0.0], [CORNER_X_MM, WALL_HEIGHT_MM], [0.0, WALL_HEIGHT_MM]]
    )
    side = Surface.from_frame(
        "side",
        [CORNER_X_MM, 0.0, 0.0],
        [0.0, 0.0, 1.0],
        [-1.0, 0.0, 0.0],
        [[0.0, 0.0], [SIDE_DEPTH_MM, 0.0], [SIDE_DEPTH_MM, WALL_HEIGHT_MM], [0.0, WALL_HEIGHT_MM]],
    )
    tags = []
    rows = [600.0 + r * pitch_mm for r in range(4)]
    for r, y in enumerate(rows):
        for c in range(5):
            tags.append(Tag(r * 5 + c, tag_size_mm, (CORNER_X_MM - 200.0 - c * pitch_mm, y)))
            tags.append(Tag(20 + r * 5 + c, tag_size_mm, (200.0 + c * pitch_mm, y), 0.0, "side"))
    return TagLayout(sorted(tags, key=lambda t: t.id)), [wall, side]


def corner_pose(
    rng: np.random.Generator,
    distance_mm: tuple[float, float] = (1500.0, 2500.0),
    max_angle_deg: float = 20.0,
    corner_x_mm: float = CORNER_X_MM,
) -> np.ndarray:
    """A random ``room3d_from_projector3d`` looking into the corner.

    The projector stands ``distance_mm`` from a point near the corner (up to 300 mm along either
    wall, 0.9-1.5 m high), on the corner's bisector turned by up to ``max_angle_deg`` either way,
    looking at that point, then turned by up to ``max_angle_deg`` in yaw and pitch (both walls
    stay in the picture: the picture is +-22 degrees wide) and rolled by up to 3 degrees.
    """
    d = rng.uniform(*distance_mm)
    azimuth = math.radians(45.0 + rng.uniform(-max_angle_deg, max_angle_deg))
    elevation = math.radians(rng.uniform(-10.0, 10.0))
    target = np.array(
        [corner_x_mm - rng.uniform(0.0, 300.0), rng.uniform(900.0, 1500.0), rng.uniform(0.0, 300.0)]
    )
    direction = np.array(
        [
            -math.sin(azimuth) * math.cos(elevation),
            math.sin(elevation),
            math.cos(azimuth) * math.cos(elevation),
        ]
    )
    eye = target + d * direction
    pose = look_at(eye, target)
    turn = rotation_xyz(
        rng.uniform(-0.4, 0.4) * max_angle_deg, rng.uniform(-0.4, 0.4) * max_angle_deg, rng.uniform(-3.0, 3.0)
    )
    return pose @ rigid(turn, [0.0, 0.0, 0.0])


class SurfaceSimRig(SimRig):
    """Renders the camera's view of several surfaces (their printed tags, the projector's light).

    Args:
        layout: the tags; each on the surface its ``surface`` names (``""``: the surface whose
            content frame is the room frame, the main wall).
        surfaces: the room's surfaces (:func:`corner_scene`).
        rig, seed and the optics keywords: as :class:`SimRig`.
    """

    def __init__(self, layout: TagLayout, surfaces: list[Surface], rig: RigModel | None = None, **options):
        super().__init__(layout, rig, **options)
        self.surfaces = list(surfaces)
        corners = tag_corners_room_mm(layout, self.surfaces)  # every tag's surface is listed
        self._tags_of: list[list[Tag]] = [[] for _ in self.surfaces]
        for t in layout.tags:
            # a tag belongs to the surface whose plane it lies on (the main wall's: room z = 0)
            for i, s in enumerate(self.surfaces):
                if (t.surface == s.name) or (
                    not t.surface and np.abs(s.to_surface_mm(corners[t.id])[:, 2]).max() < 1.0
                ):
                    self._tags_of[i].append(t)
                    break
        s = self.supersample
        cam = self.rig.camera
        self._camhi = Intrinsics(
            cam.fx * s,
            cam.fy * s,
            cam.cx * s + (s - 1) / 2.0,
            cam.cy * s + (s - 1) / 2.0,
            cam.width * s,
            cam.height * s,
        )

    def render(
        self, room3d_from_projector3d: np.ndarray, projector_frame: np.ndarray | None = None
    ) -> np.ndarray:
        """The camera's 8-bit BGR frame at this pose while the projector shows ``projector_frame``."""
        pose = np.asarray(room3d_from_projector3d, dtype=np.float64)
        projector3d_from_room3d = invert_rigid(pose)
        camera3d_from_room3d = invert_rigid(pose @ self.rig.projector_from_camera3d)
        khi = self._camhi
        wh, hh = khi.size
        cam_ids = surface_id_map(khi, camera3d_from_room3d, self.surfaces)
        proj_ids = surface_id_map(self.rig.projector, projector3d_from_room3d, self.surfaces)
        proj_lin = self._projector_linear(projector_frame)
        albedo = np.zeros((hh, wh), np.float32)  # no surface: nothing reflects
        light = np.zeros((hh, wh, 3), np.float32)
        cell_centres = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])  # cell pixel i -> cell coord i + 0.5
        for i, surf in enumerate(self.surfaces):
            sel = cam_ids == i
            rows, cols = np.flatnonzero(sel.any(axis=1)), np.flatnonzero(sel.any(axis=0))
            if not len(rows):
                continue
            x0, x1, y0, y1 = int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1
            roi_sel = sel[y0:y1, x0:x1]
            shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
            roi_from_surface = shift @ device_px_from_surface(khi, camera3d_from_room3d, surf)
            alb = np.full((y1 - y0, x1 - x0), self.paper_albedo, np.float32)
            for tag in self._tags_of[i]:
                corners = tag.corners_mm()
                w_row = roi_from_surface[2]
                if np.any(corners @ w_row[:2] + w_row[2] <= 0):
                    continue  # partly behind the camera
                q = corners @ roi_from_surface[:2, :2].T + roi_from_surface[:2, 2]
                q /= (corners @ w_row[:2] + w_row[2])[:, None]
                tx0, ty0 = np.floor(q.min(axis=0)).astype(int) - 1
                tx1, ty1 = np.ceil(q.max(axis=0)).astype(int) + 2
                tx0, ty0, tx1, ty1 = max(tx0, 0), max(ty0, 0), min(tx1, x1 - x0), min(ty1, y1 - y0)
                if tx1 <= tx0 or ty1 <= ty0:
                    continue
                tshift = np.array([[1, 0, -tx0], [0, 1, -ty0], [0, 0, 1.0]])
                cv2.warpPerspective(
                    self._tag_albedo[tag.id], tshift @ roi_from_surface @ tag.wall_from_cells() @ cell_centres,
                    (tx1 - tx0, ty1 - ty0), dst=alb[ty0:ty1, tx0:tx1],
                    flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_TRANSPARENT,
                )  # fmt: skip
            albedo[y0:y1, x0:x1][roi_sel] = alb[roi_sel]
            # the light: the projector pixels whose first surface is this one, through this plane
            lit = proj_lin * (proj_ids == i)[..., None].astype(np.float32)
            projector_px_from_surface = device_px_from_surface(
                self.rig.projector, projector3d_from_room3d, surf
            )
            roi_from_projector = roi_from_surface @ np.linalg.inv(projector_px_from_surface)
            warped = cv2.warpPerspective(
                lit, roi_from_projector, (x1 - x0, y1 - y0), flags=cv2.INTER_NEAREST,
                borderMode=cv2.BORDER_CONSTANT, borderValue=0,
            )  # fmt: skip
            # a camera pixel whose surface point lies behind the projector gets no light (the
            # homography would fold it onto the point's mirror image in front)
            proj_from_roi = np.linalg.inv(roi_from_projector)
            u = np.arange(x1 - x0, dtype=np.float64)
            v = np.arange(y1 - y0, dtype=np.float64)
            w_proj = proj_from_roi[2, 0] * u[None, :] + proj_from_roi[2, 1] * v[:, None] + proj_from_roi[2, 2]
            ok = roi_sel & (w_proj > 0)
            light[y0:y1, x0:x1][ok] = warped[ok]
        light *= np.float32(self.projector_gain)
        light += np.float32(self.ambient)
        light *= albedo[..., None]
        return self._expose(light)


def corner_trajectory(
    n: int, seed: int = 0, period_frames: int = 600, corner_x_mm: float = CORNER_X_MM
) -> list[np.ndarray]:
    """A smooth hand-held sweep of ``n`` ``room3d_from_projector3d`` poses looking into the corner:
    around the bisector by up to 15 degrees, 1.7-2.3 m away, the aim drifting along both walls."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * math.pi, 4)
    poses = []
    for i in range(n):
        a = 2 * math.pi * i / period_frames
        azimuth = math.radians(45.0 + 15.0 * math.sin(a + phase[0]))
        d = 2000.0 + 300.0 * math.sin(0.7 * a + phase[1])
        target = np.array(
            [
                corner_x_mm - 150.0 - 100.0 * math.sin(1.3 * a + phase[2]),
                1100.0 + 200.0 * math.sin(0.9 * a + phase[3]),
                150.0,
            ]
        )
        eye = target + d * np.array([-math.sin(azimuth), 0.0, math.cos(azimuth)])
        jitter = rng.normal(0, 0.05, 3)
        poses.append(look_at(eye, target) @ rigid(rotation_xyz(*jitter), [0.0, 0.0, 0.0]))
    return poses


class CornerSimSource(SimSource):
    """:class:`~mpar_addon.sim.rig.SimSource` in front of several surfaces (default: the built-in
    corner, :func:`corner_scene`, on :func:`corner_trajectory`).  ``truth()`` is the main wall's
    (the room frame's z = 0 plane), as the single-wall source's."""

    def __init__(
        self,
        spec: str = "",
        layout: TagLayout | None = None,
        surfaces: list[Surface] | None = None,
        rig: RigModel | None = None,
        frames: int = 300,
        seed: int = 0,
        fps: float = 60.0,
        poses: list[np.ndarray] | None = None,
        sim_options: dict | None = None,
    ):
        if (layout is None) != (surfaces is None):
            raise ValueError("give both layout and surfaces, or neither (the built-in corner)")
        if layout is None:
            layout, surfaces = corner_scene()
        super().__init__(spec, layout, rig, frames=0, seed=seed, fps=fps, poses=[], sim_options=sim_options)
        self.sim = SurfaceSimRig(layout, surfaces, rig, seed=seed, **(sim_options or {}))
        self.poses = poses if poses is not None else corner_trajectory(int(frames), seed)
