"""The rig simulated in Cycles: the projector as a spot light projecting an image, the camera as a
Blender camera, both children of the rig object, rendered headless on the CPU.

The optics (which light ray lands on which projector pixel, the camera's lens and shift) are
plain numbers from :mod:`mpar_addon.sim.blender_optics`; this module only wires them into nodes
and objects.  The spot light's node tree computes, for the ray direction ``d`` in light-local
axes (Texture Coordinate > Normal), the slopes ``a = d.x / -d.z``, ``b = d.y / -d.z`` and
samples the projector image at ``(su a + ou, sv b + ov)`` with closest-pixel lookup and clipping
(black outside the picture).

:class:`BlenderRigSource` is a frame source for :class:`mpar_addon.session.ProjectionSession`:
it yields Cycles-rendered camera frames and takes the projector frame the session produced
(``observe_output``) as the image the light projects for the next render.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import time
from pathlib import Path

import bpy
import cv2
import numpy as np

from . import _core as core
from . import adapters
from . import blender_tools as tools
from . import conventions as cv
from ._core import blender_optics as optics

LIGHT_NAME = "MPAR Projector Light"
CAMERA_NAME = "MPAR Rig Camera"
IMAGE_NAME = "MPAR Projector Frame"
WORLD_NAME = "MPAR Sim World"
#: spot power (W) for a projector whose full white gives the wall about as much light as the ambient
DEFAULT_ENERGY_W = 120.0
DEFAULT_AMBIENT = 0.35


def _child(rig_obj, role: str, name: str, make):
    for c in rig_obj.children:
        if c.get(cv.ROLE) == role:
            return c
    obj = make(name)
    obj[cv.ROLE] = role
    tools.link(obj, tools.ensure_collection(bpy.context.scene, cv.COLLECTION_RIG))
    obj.parent = rig_obj
    obj.matrix_parent_inverse.identity()
    return obj


def projector_image(size: tuple[int, int]) -> bpy.types.Image:
    w, h = size
    img = bpy.data.images.get(IMAGE_NAME)
    if img is not None and tuple(img.size) != (w, h):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(IMAGE_NAME, w, h, alpha=False)
        img.colorspace_settings.name = "sRGB"  # a projector is an sRGB-ish display: 8-bit -> linear light
    return img


def set_projector_frame(img: bpy.types.Image, frame_bgr: np.ndarray) -> None:
    """Load an OpenCV BGR uint8 frame (row 0 at the top) into the image the light projects."""
    w, h = img.size
    if frame_bgr.shape != (h, w, 3) or frame_bgr.dtype != np.uint8:
        raise core.ConfigError(
            f"projector frame must be ({h}, {w}, 3) uint8, got {frame_bgr.shape} {frame_bgr.dtype}"
        )
    rgba = np.empty((h, w, 4), np.float32)
    rgba[..., :3] = frame_bgr[::-1, :, ::-1] * np.float32(1.0 / 255.0)
    rgba[..., 3] = 1.0
    img.pixels.foreach_set(rgba.ravel())
    img.update()


def _light_node_tree(light: bpy.types.SpotLight, mapping: optics.SpotTextureMapping, img) -> None:
    light.use_nodes = True
    nt = light.node_tree
    nt.nodes.clear()
    n = nt.nodes.new
    coord = n("ShaderNodeTexCoord")
    sep = n("ShaderNodeSeparateXYZ")
    nt.links.new(coord.outputs["Normal"], sep.inputs[0])
    negz = n("ShaderNodeMath")
    negz.operation = "MULTIPLY"
    negz.inputs[1].default_value = -1.0
    nt.links.new(sep.outputs["Z"], negz.inputs[0])

    def affine(src_socket, scale, offset):
        div = n("ShaderNodeMath")
        div.operation = "DIVIDE"
        nt.links.new(src_socket, div.inputs[0])
        nt.links.new(negz.outputs[0], div.inputs[1])
        mad = n("ShaderNodeMath")
        mad.operation = "MULTIPLY_ADD"
        nt.links.new(div.outputs[0], mad.inputs[0])
        mad.inputs[1].default_value = scale
        mad.inputs[2].default_value = offset
        return mad.outputs[0]

    comb = n("ShaderNodeCombineXYZ")
    nt.links.new(affine(sep.outputs["X"], mapping.su, mapping.ou), comb.inputs["X"])
    nt.links.new(affine(sep.outputs["Y"], mapping.sv, mapping.ov), comb.inputs["Y"])
    tex = n("ShaderNodeTexImage")
    tex.name = "projector_frame"
    tex.image = img
    tex.interpolation = "Closest"  # one projector pixel is one sharp square of light
    tex.extension = "CLIP"
    nt.links.new(comb.outputs[0], tex.inputs["Vector"])
    emit = n("ShaderNodeEmission")
    nt.links.new(tex.outputs["Color"], emit.inputs["Color"])
    out = n("ShaderNodeOutputLight")
    nt.links.new(emit.outputs[0], out.inputs["Surface"])


def ensure_sim_rig(rig_obj, energy_w: float = DEFAULT_ENERGY_W):
    """Create or update the rig's spot light and camera children.  Returns ``(light, camera, image)``."""
    model = adapters.rig_model(rig_obj)
    mapping = optics.spot_texture_mapping(model.projector)
    img = projector_image(model.projector.size)

    light = _child(
        rig_obj, "rig_light", LIGHT_NAME, lambda nm: bpy.data.objects.new(nm, bpy.data.lights.new(nm, "SPOT"))
    )
    ld = light.data
    ld.spot_size = min(math.pi, 2.0 * mapping.half_angle_rad + math.radians(4.0))
    ld.spot_blend = 0.0
    ld.shadow_soft_size = 0.0  # a point source: sharp projected pixels
    ld.energy = energy_w
    ld.color = (1.0, 1.0, 1.0)
    if hasattr(ld, "use_soft_falloff"):
        ld.use_soft_falloff = False
    ld.show_cone = True
    _light_node_tree(ld, mapping, img)
    light.matrix_local = tools.to_blender_matrix(np.eye(4))
    rig_obj[cv.RIG_FRAME_IMAGE] = img.name

    cam = _child(
        rig_obj,
        cv.ROLE_RIG_CAMERA,
        CAMERA_NAME,
        lambda nm: bpy.data.objects.new(nm, bpy.data.cameras.new(nm)),
    )
    bc = optics.blender_camera(model.camera)
    cd = cam.data
    cd.sensor_fit = "HORIZONTAL"
    cd.sensor_width = bc.sensor_width_mm
    cd.lens = bc.lens_mm
    cd.shift_x, cd.shift_y = bc.shift_x, bc.shift_y
    cd.clip_start = 0.05
    # camera local (Blender axes, m) in the projector's local frame (Blender axes, m)
    p_from_c = np.array(model.projector_from_camera3d, dtype=np.float64)
    local = np.eye(4)
    local[:3, :3] = optics.CV_FROM_BLENDER @ p_from_c[:3, :3] @ optics.CV_FROM_BLENDER
    local[:3, 3] = optics.CV_FROM_BLENDER @ p_from_c[:3, 3] * 1e-3
    cam.matrix_local = tools.to_blender_matrix(local)
    return light, cam, img


def sim_world(ambient: float) -> bpy.types.World:
    world = bpy.data.worlds.get(WORLD_NAME) or bpy.data.worlds.new(WORLD_NAME)
    world.use_nodes = True
    bg = next(nd for nd in world.node_tree.nodes if nd.bl_idname == "ShaderNodeBackground")
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = ambient
    return world


@contextlib.contextmanager
def render_settings(scene, camera_obj, size: tuple[int, int], samples: int, ambient: float, hide=()):
    """Cycles on the CPU, ``samples`` per pixel, no denoising, Standard view; restored afterwards."""
    r, c = scene.render, scene.cycles
    saved = dict(
        engine=r.engine, rx=r.resolution_x, ry=r.resolution_y, pct=r.resolution_percentage, fp=r.filepath,
        fmt=r.image_settings.file_format, cm=r.image_settings.color_mode, cam=scene.camera, world=scene.world,
        vt=scene.view_settings.view_transform, look=scene.view_settings.look, exp=scene.view_settings.exposure,
        samples=c.samples, denoise=c.use_denoising, adaptive=c.use_adaptive_sampling, device=c.device,
        bounces=c.max_bounces, persist=r.use_persistent_data,
    )  # fmt: skip
    hidden = [(o, o.hide_render) for o in hide]
    try:
        r.engine = "CYCLES"
        c.device = "CPU"
        c.samples = max(1, int(samples))
        c.use_denoising = False
        c.use_adaptive_sampling = False
        c.max_bounces = 2  # the wall is flat: one diffuse bounce is all there is to see
        # no persistent data: with it Cycles keeps the first projector image and never sees new frames
        r.use_persistent_data = False
        r.resolution_x, r.resolution_y = size
        r.resolution_percentage = 100
        r.image_settings.file_format = "PNG"
        r.image_settings.color_mode = "RGB"
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        scene.view_settings.exposure = 0.0
        scene.camera = camera_obj
        scene.world = sim_world(ambient)
        for o, _ in hidden:
            o.hide_render = True
        yield
    finally:
        for o, h in hidden:
            o.hide_render = h
        r.engine, r.resolution_x, r.resolution_y = saved["engine"], saved["rx"], saved["ry"]
        r.resolution_percentage, r.filepath = saved["pct"], saved["fp"]
        r.image_settings.file_format, r.image_settings.color_mode = saved["fmt"], saved["cm"]
        scene.camera, scene.world = saved["cam"], saved["world"]
        scene.view_settings.view_transform, scene.view_settings.look = saved["vt"], saved["look"]
        scene.view_settings.exposure = saved["exp"]
        c.samples, c.use_denoising, c.use_adaptive_sampling = (
            saved["samples"],
            saved["denoise"],
            saved["adaptive"],
        )
        c.device, c.max_bounces, r.use_persistent_data = saved["device"], saved["bounces"], saved["persist"]


def render_to_array(scene, path: str | Path | None = None) -> np.ndarray:
    """Render the scene's camera (settings already applied) to ``path`` (a temp file if None)."""
    tmp = None
    if path is None:
        fd, tmp = tempfile.mkstemp(suffix=".png", prefix="mpar_render_")
        os.close(fd)
        path = tmp
    try:
        scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True, scene=scene.name)
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise core.MparError(f"Cycles render produced no readable image at {path}")
        return img
    finally:
        if tmp:
            os.unlink(tmp)


def ifc_objects(scene) -> list:
    return tools.objects_with_role(scene, cv.ROLE_IFC)


class BlenderRigSource:
    """Frames of the rig camera rendered by Cycles, the light projecting the last projector frame.

    ``poses``: optional ``wall3d_from_projector3d`` (4x4 mm) per frame; the rig object is moved
    there before each render (its own pose is used when None).  ``truth()`` gives the ground
    truth of the frame last rendered.  ``save_dir`` keeps every camera frame as PNG
    (``camera_NNNN.png``); ``projector_dir`` the projector frame that lit it
    (``projector_NNNN.png``, same number) — in another folder, since a worker replaying
    ``save_dir`` reads every image in it as a camera frame.
    """

    def __init__(self, scene, n_frames: int, poses=None, samples: int = 8, ambient: float = DEFAULT_AMBIENT,
                 energy_w: float = DEFAULT_ENERGY_W, save_dir: str | Path | None = None, fps: float = 10.0,
                 projector_dir: str | Path | None = None):  # fmt: skip
        self.scene = scene
        self.wall_obj = adapters.the_wall(scene)
        self.wall = adapters.wall_frame(self.wall_obj)
        self.rig_obj = adapters.the_rig(scene)
        self.model = adapters.rig_model(self.rig_obj)
        self.layout = adapters.tag_layout(scene, self.wall)
        self.light, self.camera, self.image = ensure_sim_rig(self.rig_obj, energy_w)
        self.n_frames, self.poses = int(n_frames), poses
        self.samples, self.ambient, self.fps = samples, ambient, fps
        self.save_dir = Path(save_dir) if save_dir else None
        self.projector_dir = Path(projector_dir) if projector_dir else None
        if self.save_dir is not None and self.projector_dir is not None:
            if self.save_dir.resolve() == self.projector_dir.resolve():
                raise core.ConfigError(
                    "camera and projector frames need two folders (a worker reads every image)"
                )
        w, h = self.model.projector.size
        self.projector_frame = np.zeros((h, w, 3), np.uint8)
        self.render_s: list[float] = []
        self._pose = None

    def observe_output(self, projector_frame: np.ndarray) -> None:
        self.projector_frame = np.ascontiguousarray(projector_frame)

    def place(self, wall3d_from_projector3d: np.ndarray) -> None:
        self.rig_obj.matrix_world = tools.to_blender_matrix(
            optics.local_from_device(wall3d_from_projector3d, self.wall)
        )
        bpy.context.view_layer.update()

    def pose(self) -> np.ndarray:
        return adapters.rig_pose(self.rig_obj, self.wall)

    def truth(self):
        """``SimTruth``-like ground truth (homographies) of the rig object's current pose."""
        sim = core.sim_rig()
        return sim.SimRig(self.layout, self.model).truth(
            self._pose if self._pose is not None else self.pose()
        )

    def render_one(self, i: int) -> np.ndarray:
        if self.poses is not None:
            self.place(self.poses[i])
        self._pose = self.pose()
        set_projector_frame(self.image, self.projector_frame)
        if self.projector_dir is not None:
            self.projector_dir.mkdir(parents=True, exist_ok=True)
            core.fileio.atomic_write_image(
                self.projector_dir / f"projector_{i:04d}.png", self.projector_frame
            )
        path = self.save_dir / f"camera_{i:04d}.png" if self.save_dir else None
        if path:
            path.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        frame = render_to_array(self.scene, path)
        self.render_s.append(time.perf_counter() - t0)
        return frame

    def __iter__(self):
        with render_settings(
            self.scene,
            self.camera,
            self.model.camera.size,
            self.samples,
            self.ambient,
            hide=ifc_objects(self.scene),
        ):
            for i in range(self.n_frames):
                yield self.render_one(i), i / self.fps


@contextlib.contextmanager
def eye_camera(scene, world_from_local: np.ndarray, intrinsics):
    """A temporary camera (removed afterwards) with ``intrinsics``, placed at ``world_from_local``."""
    bc = optics.blender_camera(intrinsics)
    data = bpy.data.cameras.new("MPAR Eye")
    data.sensor_fit, data.sensor_width, data.lens = "HORIZONTAL", bc.sensor_width_mm, bc.lens_mm
    data.shift_x, data.shift_y, data.clip_start = bc.shift_x, bc.shift_y, 0.05
    obj = bpy.data.objects.new("MPAR Eye", data)
    scene.collection.objects.link(obj)
    obj.matrix_world = tools.to_blender_matrix(world_from_local)
    try:
        yield obj
    finally:
        bpy.data.objects.remove(obj, do_unlink=True)
        bpy.data.cameras.remove(data)


def _xray_material(base: bpy.types.Material) -> bpy.types.Material:
    mat = bpy.data.materials.new("MPAR Wall X-ray")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    mix = nt.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 0.35  # 35 % of the light passes: the wall stays readable
    diffuse = nt.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = tuple(base.diffuse_color) if base else (0.8, 0.8, 0.8, 1.0)
    nt.links.new(diffuse.outputs[0], mix.inputs[1])
    nt.links.new(nt.nodes.new("ShaderNodeBsdfTransparent").outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], out.inputs["Surface"])
    return mat


@contextlib.contextmanager
def xray_wall(wall_obj, enabled: bool = True):
    """Temporarily make the wall see-through (the hidden IFC elements show), then restore it."""
    if not enabled or not wall_obj.material_slots:
        yield
        return
    slot = wall_obj.material_slots[0]
    base = slot.material
    mat = _xray_material(base)
    slot.material = mat
    try:
        yield
    finally:
        slot.material = base
        bpy.data.materials.remove(mat)


def iter_session(
    scene,
    n_frames: int,
    poses=None,
    samples: int = 4,
    overlay=None,
    eye_mm=None,
    save_dir=None,
    config=None,
    projector_dir=None,
    source_out: list | None = None,
):
    """The worker's loop inside Blender, one frame per ``next()``: Cycles camera frame ->
    ``ProjectionSession`` -> the projector frame back onto the wall for the next render.

    Yields per frame a dict with the session's diagnostics (``state``, ``projector_from_wall``)
    and the ground truth ``true_projector_from_wall`` of the rendered pose.  ``source_out``, if
    given, receives the :class:`BlenderRigSource` first.  Closing the generator early (a modal
    operator's Esc) restores the render settings like running to the end does.
    """
    session_mod = core.session()
    source = BlenderRigSource(
        scene, n_frames, poses=poses, samples=samples, save_dir=save_dir, projector_dir=projector_dir
    )
    if source_out is not None:
        source_out.append(source)
    model = source.model
    session = session_mod.ProjectionSession(
        source.layout, model.projector.size, model.camera, overlay=overlay, config=config
    )
    if eye_mm is not None:
        session.set_eye(eye_mm)
    for frame, t in source:
        result = session.step(frame, t)
        truth = source.truth()
        source.observe_output(result.projector_frame)
        d = result.diag
        yield {
            "state": d.state,
            "reason": d.reason,
            "projector_from_wall": None
            if d.projector_from_wall is None
            else np.asarray(d.projector_from_wall),
            "true_projector_from_wall": truth.projector_from_wall,
            "tags_used": d.tags_used,
            "markers_used": d.markers_used,
            "render_s": source.render_s[-1],
        }


def run_session(
    scene,
    n_frames: int,
    poses=None,
    samples: int = 4,
    overlay=None,
    eye_mm=None,
    save_dir=None,
    config=None,
    projector_dir=None,
    progress=None,
):
    """:func:`iter_session` to the end; ``progress(done, n_frames)`` after each frame.

    Returns ``(frames, source)``: the per-frame dicts and the :class:`BlenderRigSource`
    (``source.projector_frame`` is the last projector frame).
    """
    holder: list = []
    out = []
    for f in iter_session(
        scene, n_frames, poses, samples, overlay, eye_mm, save_dir, config, projector_dir, holder
    ):
        out.append(f)
        if progress is not None:
            progress(len(out), n_frames)
    return out, holder[0]


def registration_errors_mm(frames, layout, projector_size) -> np.ndarray:
    """Wall-mm errors of every fresh frame of :func:`run_session` against its true pose: a 20 mm
    grid over the tags wholly inside the true picture (``mpar_addon.evaluate``)."""
    evaluate = core.evaluate()
    errors = []
    for f in frames:
        if f["state"] != "fresh" or f["projector_from_wall"] is None:
            continue
        poly = evaluate.covered_tag_region(layout, f["true_projector_from_wall"], projector_size)
        if poly is None:
            continue
        pts = evaluate.grid_in_polygon(poly, 20.0)
        errors.append(evaluate.wall_errors_mm(f["projector_from_wall"], f["true_projector_from_wall"], pts))
    return np.concatenate(errors) if errors else np.zeros(0)
