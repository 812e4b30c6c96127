"""Synthetic calibration views for the self-calibration tests: exact geometry, Gaussian corner noise."""

from __future__ import annotations

import numpy as np

from mpar_addon.geometry import apply_homography
from mpar_addon.registration import PoseConstrainedModel
from mpar_addon.rig import Intrinsics, RigModel, invert_rigid, plane_homography, rigid, rotation_xyz
from mpar_addon.selfcal import CalibrationView, view_from_observations
from mpar_addon.sim.rig import default_layout, random_pose

SIZE = (1920, 1080)


def offset_rig() -> RigModel:
    """Lens shift both ways, the camera 60 mm aside and turned on all three axes."""
    cam = Intrinsics.from_hfov(1280, 720, 75.0)
    proj = Intrinsics(2304.0, 2304.0, 959.5 - 0.08 * 1920, 539.5 + 0.35 * 1080, 1920, 1080)
    return RigModel(cam, proj, rigid(rotation_xyz(6.0, -4.0, 1.0), [60.0, -90.0, 15.0]))


def marker_corners_px() -> np.ndarray:
    """``(36, 2)``: 9 marker squares of 112 px near the picture's corners, edges and centre."""
    w, h = SIZE
    out = []
    for x in (60, w // 2, w - 172):
        for y in (60, h // 2, h - 172):
            out.append(
                [[x - 0.5, y - 0.5], [x + 111.5, y - 0.5], [x + 111.5, y + 111.5], [x - 0.5, y + 111.5]]
            )
    return np.vstack(out)


def views(
    rig: RigModel,
    n: int,
    seed: int = 0,
    noise_px: float = 0.08,
    max_angle_deg: float = 20.0,
    distance_mm=(1500.0, 2500.0),
) -> list[CalibrationView]:
    """``n`` views at random poses: marker corners seen with ``noise_px`` of noise, the camera
    pose fitted to the visible tags' corners (0.06 px of noise)."""
    rng = np.random.default_rng(seed)
    layout = default_layout()
    model = PoseConstrainedModel(rig.camera)
    p = marker_corners_px()
    out = []
    for i in range(n):
        pose = random_pose(rng, layout, rig, distance_mm=distance_mm, max_angle_deg=max_angle_deg)
        camera_from_wall = plane_homography(rig.camera, invert_rigid(pose @ rig.projector_from_camera3d))
        projector_from_wall = plane_homography(rig.projector, invert_rigid(pose))
        seen = apply_homography(camera_from_wall @ np.linalg.inv(projector_from_wall), p)
        seen = seen + rng.normal(0.0, noise_px, seen.shape)
        tags = layout.all_corners_mm()
        tags_px = apply_homography(camera_from_wall, tags)
        inside = np.all((tags_px > 0) & (tags_px < rig.camera.size), axis=1).reshape(-1, 4).all(axis=1)
        src = tags.reshape(-1, 4, 2)[inside].reshape(-1, 2)
        dst = tags_px.reshape(-1, 4, 2)[inside].reshape(-1, 2) + rng.normal(0.0, 0.06, (len(src), 2))
        ok = np.all((seen > 0) & (seen < rig.camera.size), axis=1)
        out.append(view_from_observations(rig.camera, model(src, dst), p[ok], seen[ok], i / 30))
    return out
