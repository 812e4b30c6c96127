"""The corner simulator: tags and projector light on two walls, shadows, the built-in scene."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from mpar_addon.registration import TagDetector
from mpar_addon.rig import invert_rigid, look_at
from mpar_addon.sim.corner import CORNER_X_MM, SurfaceSimRig, corner_pose, corner_scene
from mpar_addon.surfaces import Surface, device_px_from_surface, main_wall
from mpar_addon.tags import Tag, TagLayout


def bisector_pose() -> np.ndarray:
    target = np.array([CORNER_X_MM - 100.0, 1100.0, 100.0])
    return look_at(target + 2000.0 * np.array([-math.sqrt(0.5), 0.0, math.sqrt(0.5)]), target)


def test_the_built_in_corner():
    layout, surfaces = corner_scene()
    assert [s.name for s in surfaces] == ["wall", "side"]
    assert (
        sum(t.surface == "side" for t in layout.tags) == 20 and sum(not t.surface for t in layout.tags) == 20
    )
    # the two content frames meet along the corner: the same 3D line at x = CORNER_X_MM, z = 0
    a = surfaces[0].to_room_mm([[CORNER_X_MM, 0.0], [CORNER_X_MM, 2000.0]])
    b = surfaces[1].to_room_mm([[0.0, 0.0], [0.0, 2000.0]])
    assert np.allclose(a, b)


def test_tags_on_both_walls_are_seen_and_the_light_reaches_both():
    layout, surfaces = corner_scene()
    sim = SurfaceSimRig(layout, surfaces, seed=0, supersample=2, noise_sigma=0.0)
    pose = bisector_pose()
    dark = sim.render(pose, None)
    assert dark.shape == (720, 1280, 3) and dark.dtype == np.uint8
    ids = TagDetector().detect(cv2.cvtColor(dark, cv2.COLOR_BGR2GRAY)).ids
    assert (ids < 20).sum() >= 4 and (ids >= 20).sum() >= 4
    white = sim.render(pose, np.full((1080, 1920, 3), 255, np.uint8))
    camera3d_from_room3d = invert_rigid(pose @ sim.rig.projector_from_camera3d)
    for s, p in ((surfaces[0], [CORNER_X_MM - 300.0, 1200.0]), (surfaces[1], [300.0, 1200.0])):
        c = device_px_from_surface(sim.rig.camera, camera3d_from_room3d, s) @ [*p, 1]
        u, v = (c[:2] / c[2]).round().astype(int)
        assert int(white[v, u, 0]) > int(dark[v, u, 0]) + 40, s.name


def test_a_surface_in_front_casts_a_shadow():
    wall = main_wall("wall", [[0, 0], [4000, 0], [4000, 3000], [0, 3000]])
    panel = Surface.from_frame(
        "panel", [1700, 1300, 800], [1, 0, 0], [0, 0, 1], [[0, 0], [600, 0], [600, 400], [0, 400]]
    )
    layout = TagLayout([Tag(0, 120.0, (500.0, 500.0))])
    sim = SurfaceSimRig(layout, [wall, panel], seed=0, supersample=1, noise_sigma=0.0, blur_px=0.0)
    pose = look_at([2000, 1500, 2500], [2000, 1500, 0])
    img = sim.render(pose, np.full((1080, 1920, 3), 255, np.uint8))
    # the wall right behind the panel, seen from the camera 90 mm above the projector and tilted:
    # the panel hides the projector's light there, the wall well away from it is lit
    cam = invert_rigid(pose @ sim.rig.projector_from_camera3d)
    lit = device_px_from_surface(sim.rig.camera, cam, wall) @ [1000, 1500, 1]
    u, v = (lit[:2] / lit[2]).round().astype(int)
    assert img[v, u, 0] > 180
    # a wall point straight behind the panel as the projector sees it is in the panel's shadow,
    # and visible to the camera just below the panel's lower edge
    proj = invert_rigid(pose)
    pp = device_px_from_surface(sim.rig.projector, proj, panel) @ [300, 5, 1]
    ray_px = pp[:2] / pp[2]
    k_inv = np.linalg.inv(sim.rig.projector.K)
    d = pose[:3, :3] @ (k_inv @ [*ray_px, 1.0])
    hit = pose[:3, 3] + d * (-pose[2, 3] / d[2])  # on the wall, z = 0
    c = device_px_from_surface(sim.rig.camera, cam, wall) @ [hit[0], hit[1], 1]
    u, v = (c[:2] / c[2]).round().astype(int)
    assert img[v, u, 0] < 150


def test_a_layout_naming_an_unknown_surface_is_refused():
    layout, surfaces = corner_scene()
    with pytest.raises(Exception, match="lies on surface 'side', which the scene does not list"):
        SurfaceSimRig(layout, surfaces[:1])


def test_corner_poses_look_into_the_corner():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = corner_pose(rng)
        eye, look = pose[:3, 3], pose[:3, 2]
        assert 1400 < np.linalg.norm(eye - [CORNER_X_MM, eye[1], 0]) < 2900
        assert eye[0] < CORNER_X_MM and eye[2] > 0  # in the room
        assert look[0] > 0 and look[2] < 0  # towards both walls
