"""The simulated rig: a camera on a projector in front of a wall with printed tags.

Part of the product (a dry run before going to site) and the ground truth of the tests and
benchmarks.  Everything physical is in the wall's 3D frame, millimetres (:mod:`mpar_addon.wall`:
z out of the wall), devices in OpenCV's frame (:mod:`mpar_addon.rig`).  A pose is
``wall3d_from_projector3d`` (4x4, mm); the camera's follows from the rig's
``projector_from_camera3d``.

Rendering model, per camera pixel, in linear light::

    radiance = albedo(wall point) * (ambient + gain * projector_linear(projector pixel))

The printed tags' cells and the projector's pixels are sampled with nearest-neighbour lookups at
``supersample`` x the camera resolution, so their edges sit exactly where the geometry puts them,
then area-averaged down to the camera's pixels (OpenCV's pixel-centre convention is kept by the
``camhi_from_camera`` scaling), blurred (Gaussian, ``blur_px`` sigma), gamma-encoded and given
sensor noise (``noise_sigma`` grey levels) before quantisation to 8 bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import apply_homography, normalize_homography
from ..rig import RigModel, invert_rigid, lens_distortion, plane_homography, rigid, rotation_xyz, undistort_px
from ..tags import TagLayout, tag_cells


@dataclass(frozen=True)
class SimTruth:
    """Ground truth at one pose (homographies from wall mm / projector px to pixels)."""

    camera_from_wall: np.ndarray
    projector_from_wall: np.ndarray
    camera_from_projector: np.ndarray
    wall3d_from_projector3d: np.ndarray
    wall3d_from_camera3d: np.ndarray


def default_layout() -> TagLayout:
    """The built-in wall: 10 x 6 tags of 120 mm on a 400 mm grid (a 3.8 m x 2.1 m tagged area)."""
    return TagLayout.grid(cols=10, rows=6, pitch_mm=400.0, size_mm=120.0, origin_mm=(0.0, 0.0))


class SimRig:
    """Renders the camera's view of the wall lit by ambient light plus the projector's frame."""

    def __init__(
        self,
        layout: TagLayout,
        rig: RigModel | None = None,
        noise_sigma: float = 2.0,
        blur_px: float = 0.7,
        gamma: float = 2.2,
        ambient: float = 0.32,
        projector_gain: float = 0.6,
        paper_albedo: float = 0.85,
        ink_albedo: float = 0.05,
        supersample: int = 3,
        seed: int = 0,
        camera_distortion=None,
    ):
        self.layout = layout
        self.rig = rig or RigModel.default()
        self.noise_sigma = float(noise_sigma)
        self.blur_px = float(blur_px)
        self.gamma = float(gamma)
        self.ambient = float(ambient)
        self.projector_gain = float(projector_gain)
        self.paper_albedo = float(paper_albedo)
        self.ink_albedo = float(ink_albedo)
        self.supersample = int(supersample)
        self.rng = np.random.default_rng(seed)
        self._tag_albedo = {
            t.id: np.where(tag_cells(t.id) > 127, self.paper_albedo, self.ink_albedo).astype(np.float32)
            for t in layout.tags
        }
        # projector 8-bit value -> linear light (projectors are ~gamma 2.2 displays)
        self._proj_lut = (
            ((np.arange(256, dtype=np.float64) / 255.0) ** 2.2).astype(np.float32).reshape(1, 256)
        )
        s = self.supersample
        self._camhi_from_camera = np.array([[s, 0, (s - 1) / 2.0], [0, s, (s - 1) / 2.0], [0, 0, 1.0]])
        # lens distortion (OpenCV's k1, k2, p1, p2, k3): the ideal pinhole image is rendered, then
        # each camera pixel takes the ideal image where its ray really lands (truth stays ideal)
        self.camera_distortion = lens_distortion(camera_distortion)
        self._dist_maps = None
        if self.camera_distortion is not None:
            cam = self.rig.camera
            u, v = np.meshgrid(
                np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64)
            )
            ideal = undistort_px(
                np.stack([u, v], axis=-1),
                cam.K,
                self.camera_distortion,
                (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6),
            )
            self._dist_maps = (ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32))

    # -- geometry -----------------------------------------------------------------------------

    def truth(self, wall3d_from_projector3d: np.ndarray) -> SimTruth:
        wall3d_from_camera3d = wall3d_from_projector3d @ self.rig.projector_from_camera3d
        camera_from_wall = plane_homography(self.rig.camera, invert_rigid(wall3d_from_camera3d))
        projector_from_wall = plane_homography(self.rig.projector, invert_rigid(wall3d_from_projector3d))
        camera_from_projector = normalize_homography(camera_from_wall @ np.linalg.inv(projector_from_wall))
        return SimTruth(
            camera_from_wall,
            projector_from_wall,
            camera_from_projector,
            wall3d_from_projector3d,
            wall3d_from_camera3d,
        )

    # -- rendering ----------------------------------------------------------------------------

    def render(
        self, wall3d_from_projector3d: np.ndarray, projector_frame: np.ndarray | None = None
    ) -> np.ndarray:
        """The camera's 8-bit BGR frame at this pose while the projector shows ``projector_frame``."""
        truth = self.truth(wall3d_from_projector3d)
        cam = self.rig.camera
        s = self.supersample
        wh, hh = cam.width * s, cam.height * s
        camhi_from_wall = self._camhi_from_camera @ truth.camera_from_wall

        albedo = np.full((hh, wh), self.paper_albedo, np.float32)
        to_cell_centres = np.array(
            [[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]]
        )  # cell pixel i -> cell coord i + 0.5
        for tag in self.layout.tags:
            camhi_from_cellpix = camhi_from_wall @ tag.wall_from_cells() @ to_cell_centres
            corners = apply_homography(camhi_from_wall, tag.corners_mm())
            if not np.all(np.isfinite(corners)):
                continue
            x0, y0 = np.floor(corners.min(axis=0)).astype(int) - 1
            x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + 2
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, wh), min(y1, hh)
            if x1 <= x0 or y1 <= y0:
                continue
            roi = albedo[y0:y1, x0:x1]
            shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
            cv2.warpPerspective(
                self._tag_albedo[tag.id], shift @ camhi_from_cellpix, (x1 - x0, y1 - y0), dst=roi,
                flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_TRANSPARENT,
            )  # fmt: skip

        proj_lin = self._projector_linear(projector_frame)
        camhi_from_projector = camhi_from_wall @ np.linalg.inv(truth.projector_from_wall)
        light = cv2.warpPerspective(
            proj_lin,
            camhi_from_projector,
            (wh, hh),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        light *= np.float32(self.projector_gain)
        light += np.float32(self.ambient)
        light *= albedo[..., None]
        return self._expose(light)

    def _projector_linear(self, projector_frame: np.ndarray | None) -> np.ndarray:
        """The projector frame (``(H, W, 3)`` uint8, ``None``: black) in linear light, float32."""
        pw, ph = self.rig.projector.size
        if projector_frame is None:
            projector_frame = np.zeros((ph, pw, 3), np.uint8)
        if projector_frame.shape != (ph, pw, 3) or projector_frame.dtype != np.uint8:
            raise ValueError(
                f"projector_frame must be ({ph}, {pw}, 3) uint8, got {projector_frame.shape} {projector_frame.dtype}"
            )
        return cv2.LUT(projector_frame, np.repeat(self._proj_lut[..., None], 3, axis=2))

    def _expose(self, light: np.ndarray) -> np.ndarray:
        """Supersampled linear radiance ``(H*s, W*s, 3)`` float32 -> the camera's 8-bit frame
        (area-averaged, lens distortion, blur, gamma, noise)."""
        cam = self.rig.camera
        radiance = cv2.resize(light, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        if self._dist_maps is not None:
            radiance = cv2.remap(
                radiance, *self._dist_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
        if self.blur_px > 0:
            radiance = cv2.GaussianBlur(radiance, (0, 0), self.blur_px)
        encoded = np.power(np.clip(radiance, 0.0, 1.0), 1.0 / self.gamma) * 255.0
        if self.noise_sigma > 0:
            encoded += self.rng.standard_normal(encoded.shape, dtype=np.float32) * np.float32(
                self.noise_sigma
            )
        return np.clip(np.rint(encoded), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# Poses


def pose_facing_wall(
    position_mm, yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0
) -> np.ndarray:
    """``wall3d_from_projector3d`` for a projector at ``position_mm`` (z > 0 is in the room).

    With zero angles it looks straight at the wall (its z axis along -wall z) with its image
    upright (device y down = wall -y).  ``yaw`` turns it left/right, ``pitch`` up/down.
    """
    base = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # columns: device axes in wall frame
    turn = rotation_xyz(-pitch_deg, yaw_deg, roll_deg)
    return rigid(base @ turn, position_mm)


def footprint_mm(rig: RigModel, wall3d_from_projector3d: np.ndarray) -> np.ndarray:
    """The projector picture's four corners on the wall, ``(4, 2)`` mm (NaN where it misses)."""
    projector_from_wall = plane_homography(rig.projector, invert_rigid(wall3d_from_projector3d))
    w, h = rig.projector.size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    return apply_homography(np.linalg.inv(projector_from_wall), corners)


def centre_picture(rig: RigModel, wall3d_from_projector3d: np.ndarray, target_mm) -> bool:
    """Slide the projector along the wall (in place) so its picture's centre lands on ``target_mm``.

    Returns ``False`` (pose unchanged) when the picture does not land on the wall.
    """
    fp = footprint_mm(rig, wall3d_from_projector3d)
    if not np.all(np.isfinite(fp)):
        return False
    wall3d_from_projector3d[:2, 3] += np.asarray(target_mm, dtype=np.float64) - fp.mean(axis=0)
    return True


def random_pose(
    rng: np.random.Generator,
    layout: TagLayout,
    rig: RigModel | None = None,
    distance_mm: tuple[float, float] = (1500.0, 2500.0),
    max_angle_deg: float = 20.0,
    min_covered_tags: int = 2,
    max_tries: int = 500,
) -> np.ndarray:
    """A random ``wall3d_from_projector3d``: distance and yaw/pitch uniform in range, the picture
    inside the tagged area with at least ``min_covered_tags`` tags wholly inside it."""
    rig = rig or RigModel.default()
    corners = layout.all_corners_mm()
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    for _ in range(max_tries):
        d = rng.uniform(*distance_mm)
        yaw, pitch = rng.uniform(-max_angle_deg, max_angle_deg, 2)
        roll = rng.uniform(-3.0, 3.0)
        x, y = rng.uniform(lo, hi)
        pose = pose_facing_wall([x, y, d], yaw, pitch, roll)
        if not centre_picture(rig, pose, (x, y)):  # aim it where we drew the point
            continue
        if len(covered_tags(rig, layout, pose)) >= min_covered_tags:
            return pose
    raise RuntimeError("random_pose: no pose covers enough tags; is the layout too sparse?")


def covered_tags(
    rig: RigModel, layout: TagLayout, wall3d_from_projector3d: np.ndarray, margin_px: float = 0.0
) -> list[int]:
    """Ids of tags whose four corners all land inside the projector picture."""
    projector_from_wall = plane_homography(rig.projector, invert_rigid(wall3d_from_projector3d))
    w, h = rig.projector.size
    out = []
    for t in layout.tags:
        p = apply_homography(projector_from_wall, t.corners_mm())
        if (
            np.all(np.isfinite(p))
            and np.all(p >= margin_px - 0.5)
            and np.all(p[:, 0] <= w - 0.5 - margin_px)
            and np.all(p[:, 1] <= h - 0.5 - margin_px)
        ):
            out.append(t.id)
    return out


def trajectory(
    n: int, layout: TagLayout, seed: int = 0, period_frames: int = 600, rig: RigModel | None = None
) -> list[np.ndarray]:
    """A smooth hand-held sweep of ``n`` poses: the picture drifts across the tagged area while the
    projector turns by up to ~15 degrees and moves between ~1.6 and ~2.4 m, with a little jitter.

    With the default period (600 frames, 10 s at 60 fps) the picture moves at up to ~0.5 m/s."""
    rng = np.random.default_rng(seed)
    corners = layout.all_corners_mm()
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    centre, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    phase = rng.uniform(0, 2 * math.pi, 5)
    poses = []
    rig = rig or RigModel.default()
    for i in range(n):
        a = 2 * math.pi * i / period_frames
        target = centre + half * np.array(
            [0.45 * math.sin(a + phase[0]), 0.35 * math.sin(1.3 * a + phase[1])]
        )
        d = 2000.0 + 400.0 * math.sin(0.7 * a + phase[2])
        yaw = 15.0 * math.sin(0.9 * a + phase[3])
        pitch = 10.0 * math.sin(1.1 * a + phase[4])
        jitter = rng.normal(0, 0.05, 3)
        pose = pose_facing_wall([target[0], target[1], d], yaw + jitter[0], pitch + jitter[1], jitter[2])
        centre_picture(rig, pose, target)
        poses.append(pose)
    return poses


# ---------------------------------------------------------------------------------------------
# The simulated rig as a frame source


class SimSource:
    """A frame source (see :mod:`mpar_addon.io.sources`) that renders the simulated rig.

    The rig follows :func:`trajectory`; each frame shows what the projector showed last
    (:meth:`observe_output`), as a real camera on a real projector would.  Timestamps are on a
    virtual clock (``frame / fps``), so runs are reproducible however slow the rendering is.
    ``truth()`` is the ground truth of the frame last returned.

    Args:
        layout: the wall's tags (default: :func:`default_layout`).
        rig: the rig (default: :meth:`RigModel.default`).
        frames: how many frames before the source ends.
        poses: explicit ``wall3d_from_projector3d`` poses instead of the trajectory.
        sim_options: keyword arguments of :class:`SimRig` (noise_sigma, blur_px, ...).
    """

    virtual_clock = True

    def __init__(
        self,
        spec: str = "",
        layout: TagLayout | None = None,
        rig: RigModel | None = None,
        frames: int = 300,
        seed: int = 0,
        fps: float = 60.0,
        poses: list[np.ndarray] | None = None,
        sim_options: dict | None = None,
    ):
        from ..frames import Frame  # local: keeps sim importable on its own

        self._Frame = Frame
        self.layout = layout or default_layout()
        self.sim = SimRig(self.layout, rig, seed=seed, **(sim_options or {}))
        self.poses = (
            poses if poses is not None else trajectory(int(frames), self.layout, seed=seed, rig=self.sim.rig)
        )
        self.fps = float(fps)
        self._k = 0
        self._output: np.ndarray | None = None
        self._truth: SimTruth | None = None
        self._ended = False

    @property
    def ended(self) -> bool:
        return self._ended

    def observe_output(self, projector_frame: np.ndarray) -> None:
        self._output = projector_frame

    def truth(self) -> SimTruth | None:
        return self._truth

    def read(self, timeout_s: float | None = None):
        if self._ended or self._k >= len(self.poses):
            self._ended = True
            return None
        k = self._k
        pose = self.poses[k]
        truth = self.sim.truth(pose)
        image = self._render(k, pose, truth)
        self._truth = truth
        self._k += 1
        return self._Frame(image, k / self.fps)

    def _render(self, k: int, pose: np.ndarray, truth: SimTruth) -> np.ndarray:
        """Camera frame ``k`` at ``pose`` (subclasses add to the scene, e.g. a scanner)."""
        return self.sim.render(pose, self._output)

    def __iter__(self):
        while True:
            f = self.read()
            if f is None:
                return
            yield f

    def __len__(self) -> int:
        return len(self.poses)

    def close(self) -> None:
        self._ended = True

    def stats(self) -> dict:
        return {"ended": self._ended, "frames": self._k}

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
