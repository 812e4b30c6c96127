"""The RF wall scanner's geometry: its image, its tag, and equation 5 of the paper.

The paper (§4.2) projects the 21 x 21 px image of a handheld RF scanner (a Walabot) onto the wall
through

    projector_from_image = projector_from_camera @ camera_from_sensor @ sensor_from_image   (eq. 5)

Frames (conventions of :mod:`mpar_addon.geometry`, units mm unless a name says otherwise):

* ``image``: the sensed RF image, OpenCV pixels of an ``(H, W)`` array; column ``i`` is sensor
  ``x = x_min + i * dx``, row ``j`` is sensor ``y = y_max - j * dy`` (row 0 at the top, as the
  arena is seen from the room).  Pixel centres sit on the arena's sample positions, as in the
  Walabot SDK (``M[i][j]`` at ``xMin + i * dx``), so the covered area reaches half a pixel past
  ``arena_x_mm`` on each side.
* ``sensor``: 2D mm on the sensing plane, which lies on the wall face when the scanner is pressed
  against it.  ``sensor3d`` adds z along the plane's normal pointing out of the wall (towards the
  scanner's back and the room), like the wall's own z.
* ``tag3d``: the tag glued on the scanner's back, parallel to the sensing plane ``thickness_mm``
  above it: origin at the tag centre, x right and y up the tag image, z out of the printed face
  (OpenCV's ``SOLVEPNP_IPPE_SQUARE`` object frame).
* ``camera`` / ``camera3d``: the rig camera's pixels and its OpenCV frame (x right, y down, z ahead).

Two ways to get ``camera_from_sensor`` from one view of the tag (``ScanGeometry.method``):

* ``"free"`` -- the paper's: the tag's full 6-DoF pose by IPPE on its four corners, shifted by the
  thickness to the sensing plane, recomposed with the camera intrinsics.  A small tag's normal is
  uncertain by degrees, and that error times the thickness moves the sensing plane on the wall.
* ``"on_wall"`` (default) -- uses the fact that the scanner is flat on the wall: the tag lies in the
  plane ``z = thickness_mm`` of the wall's 3D frame (known from the wall registration), so its
  corners back-projected onto that plane give a 2D rigid placement (3 DoF from 8 measurements).  The
  free pose is still computed to refuse views where the scanner is tilted or lifted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ConfigError, GeometryError, ScanError
from ..geometry import apply_homography, as_points2, estimate_homography, normalize_homography
from ..rig import Intrinsics, invert_rigid, plane_homography, pose_from_homography, rigid
from ..tags import MAX_ID, PROJECTOR_ID_RANGE

__all__ = [
    "ScannerSpec",
    "SensorFrame",
    "ScanGeometry",
    "ScannerTagDetector",
    "sensor_from_image",
    "image_from_sensor",
    "sensor3d_from_tag3d",
    "tag_object_points",
    "camera3d_from_tag3d",
    "scan_geometry",
    "camera_from_tag_plane",
    "tag_corners_on_wall",
    "scanner_polygon_mm",
    "rigid2d_fit",
    "validate_sensor_image",
    "depth_band_edges",
    "given_pose_geometry",
    "pose_sigma_mm",
    "validate_bands",
    "reduce_raw_cube",
]


@dataclass(frozen=True)
class ScannerSpec:
    """A handheld RF scanner: its image grid, arena, depth range, thickness and back tag.

    Attributes:
        name: sensor name written into logs and the BIM model.
        image_size: ``(width, height)`` of the sensed image in px (21 x 21 for the paper's setup).
        arena_x_mm, arena_y_mm: ``(min, max)`` sensor coordinates of the first and last pixel
            centres along x and y.
        depth_range_mm: ``(min, max)`` depth behind the sensing plane that the scanner images.
        thickness_mm: distance from the sensing plane (on the wall) to the tag plane (its back).
        tag_id: tag36h11 id of the back tag; must not clash with the wall layout or the
            projector's reserved ids 540..586.
        tag_size_mm: edge of the tag's black square.
        tag_center_mm: tag centre in sensor coordinates (x, y); the paper centres it (0, 0).
        tag_rotation_deg: tag image rotation about the normal, relative to the sensor axes.
        body_mm: ``(width, height)`` of the scanner's back face around the tag (for rendering).
        beam_sigma0_mm, beam_sigma_per_mm: lateral response width of a thin target,
            ``sigma = beam_sigma0_mm + beam_sigma_per_mm * depth_mm`` (used by the simulator and by
            the width-based depth estimate when a sensor gives no depth channel).
    """

    name: str = "walabot"
    image_size: tuple[int, int] = (21, 21)
    arena_x_mm: tuple[float, float] = (-60.0, 60.0)
    arena_y_mm: tuple[float, float] = (-60.0, 60.0)
    depth_range_mm: tuple[float, float] = (5.0, 120.0)
    thickness_mm: float = 32.0
    tag_id: int = 530
    tag_size_mm: float = 88.0
    tag_center_mm: tuple[float, float] = (0.0, 0.0)
    tag_rotation_deg: float = 0.0
    body_mm: tuple[float, float] = (120.0, 170.0)
    beam_sigma0_mm: float = 5.0
    beam_sigma_per_mm: float = 0.12

    def __post_init__(self):
        w, h = self.image_size
        if int(w) != w or int(h) != h or w < 3 or h < 3:
            raise ConfigError(f"scanner image_size must be two integers >= 3, got {self.image_size}")
        object.__setattr__(self, "image_size", (int(w), int(h)))
        for name in ("arena_x_mm", "arena_y_mm", "depth_range_mm"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ConfigError(f"scanner {name} must be (min, max) with max > min, got {(lo, hi)}")
            object.__setattr__(self, name, (float(lo), float(hi)))
        if not (math.isfinite(self.thickness_mm) and self.thickness_mm >= 0):
            raise ConfigError(f"scanner thickness_mm must be >= 0, got {self.thickness_mm}")
        if not (math.isfinite(self.tag_size_mm) and self.tag_size_mm > 0):
            raise ConfigError(f"scanner tag_size_mm must be > 0, got {self.tag_size_mm}")
        if not (0 <= int(self.tag_id) <= MAX_ID):
            raise ConfigError(f"scanner tag_id {self.tag_id} is outside tag36h11's 0..{MAX_ID}")
        if int(self.tag_id) in PROJECTOR_ID_RANGE:
            raise ConfigError(
                f"scanner tag_id {self.tag_id} is reserved for projected markers "
                f"({PROJECTOR_ID_RANGE.start}..{PROJECTOR_ID_RANGE.stop - 1}); use e.g. 530..539"
            )
        if not (
            math.isfinite(self.beam_sigma0_mm)
            and math.isfinite(self.beam_sigma_per_mm)
            and self.beam_sigma0_mm > 0
            and self.beam_sigma_per_mm >= 0
        ):
            raise ConfigError(
                "scanner beam model is not physical: beam_sigma0_mm must be > 0 and beam_sigma_per_mm >= 0, "
                f"got {self.beam_sigma0_mm} and {self.beam_sigma_per_mm}"
            )

    def beam_sigma_mm(self, depth_mm):
        """Lateral response width (Gaussian sigma, mm) of a thin target at ``depth_mm`` (scalar or array)."""
        return self.beam_sigma0_mm + self.beam_sigma_per_mm * np.asarray(depth_mm, dtype=np.float64)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the sensed image array."""
        return (self.image_size[1], self.image_size[0])

    @property
    def pixel_mm(self) -> tuple[float, float]:
        """``(dx, dy)``: sample spacing in mm."""
        w, h = self.image_size
        return (
            (self.arena_x_mm[1] - self.arena_x_mm[0]) / (w - 1),
            (self.arena_y_mm[1] - self.arena_y_mm[0]) / (h - 1),
        )

    def footprint_mm(self) -> np.ndarray:
        """``(4, 2)`` sensor mm: the area the image covers (pixel edges), TL, TR, BR, BL."""
        dx, dy = self.pixel_mm
        x0, x1 = self.arena_x_mm[0] - dx / 2, self.arena_x_mm[1] + dx / 2
        y0, y1 = self.arena_y_mm[0] - dy / 2, self.arena_y_mm[1] + dy / 2
        return np.array([[x0, y1], [x1, y1], [x1, y0], [x0, y0]])

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "image_size": list(self.image_size),
            "arena_x_mm": list(self.arena_x_mm),
            "arena_y_mm": list(self.arena_y_mm),
            "depth_range_mm": list(self.depth_range_mm),
            "thickness_mm": self.thickness_mm,
            "tag_id": int(self.tag_id),
            "tag_size_mm": self.tag_size_mm,
            "tag_center_mm": list(self.tag_center_mm),
            "tag_rotation_deg": self.tag_rotation_deg,
            "body_mm": list(self.body_mm),
            "beam_sigma0_mm": self.beam_sigma0_mm,
            "beam_sigma_per_mm": self.beam_sigma_per_mm,
        }

    @classmethod
    def from_dict(cls, d) -> ScannerSpec:
        if not isinstance(d, dict):
            raise ConfigError("scanner spec must be an object")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"scanner spec has unknown fields {unknown}")
        kw = {}
        try:
            for k, v in d.items():
                if k == "name":
                    kw[k] = str(v)
                elif k == "tag_id":
                    kw[k] = int(v)
                elif isinstance(v, (list, tuple)):
                    if len(v) != 2:
                        raise ConfigError(f"scanner spec {k} must have two values, got {v!r}")
                    kw[k] = (int(v[0]), int(v[1])) if k == "image_size" else (float(v[0]), float(v[1]))
                else:
                    kw[k] = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"scanner spec field {k!r} has a non-numeric value {d[k]!r}") from None
        return cls(**kw)


@dataclass
class SensorFrame:
    """One sensed RF image.

    Attributes:
        image: ``(H, W)`` float32 reflected amplitude (>= 0, any scale; the Walabot gives 0..1
            after our adapter divides its 0..255 raster).
        timestamp_s: sensor clock, seconds.
        depth_mm: optional ``(H, W)`` float32 depth of the strongest reflection behind each pixel.
        confidence: 0..1 weight of the whole frame in the fusion (e.g. lower while calibrating).
        bands: optional ``(K, H, W)`` float32 amplitude per depth band (the raw 3D image reduced
            over each band of :func:`depth_band_edges`, e.g. by :func:`reduce_raw_cube`), so that
            a deep weak target is seen in its own band and not under a stronger echo at another
            depth (which the max over depth keeps).
        band_depth_mm: optional ``(K, H, W)`` float32 depth of the maximum within each band.
    """

    image: np.ndarray
    timestamp_s: float
    depth_mm: np.ndarray | None = None
    confidence: float = 1.0
    bands: np.ndarray | None = None
    band_depth_mm: np.ndarray | None = None


def validate_sensor_image(image, spec: ScannerSpec, name: str = "sensor frame") -> np.ndarray:
    """Return ``image`` as a finite ``(H, W)`` float32 array of the spec's shape or raise ``ScanError``."""
    try:
        arr = np.asarray(image, dtype=np.float32)
    except (TypeError, ValueError):
        raise ScanError(f"{name} is not a numeric array") from None
    if arr.shape != spec.shape:
        raise ScanError(
            f"{name} has shape {arr.shape}, expected {spec.shape} (H, W) for scanner {spec.name!r}"
        )
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ScanError(f"{name} contains {bad} NaN or infinite values")
    return arr


def validate_bands(bands, spec: ScannerSpec, n_bands: int, name: str = "sensor depth bands") -> np.ndarray:
    """Return ``bands`` as a finite ``(n_bands, H, W)`` float32 array or raise ``ScanError``."""
    try:
        arr = np.asarray(bands, dtype=np.float32)
    except (TypeError, ValueError):
        raise ScanError(f"{name} is not a numeric array") from None
    if arr.shape != (n_bands, *spec.shape):
        raise ScanError(f"{name} have shape {arr.shape}, expected {(n_bands, *spec.shape)} (K, H, W)")
    if not np.all(np.isfinite(arr)):
        raise ScanError(f"{name} contain {int(np.count_nonzero(~np.isfinite(arr)))} NaN or infinite values")
    return arr


def depth_band_edges(spec: ScannerSpec, n_bands: int) -> np.ndarray:
    """``(n_bands + 1,)`` mm: equal depth bands over the spec's ``depth_range_mm``."""
    if int(n_bands) < 1:
        raise ConfigError(f"depth bands must be >= 1, got {n_bands}")
    return np.linspace(spec.depth_range_mm[0], spec.depth_range_mm[1], int(n_bands) + 1)


def reduce_raw_cube(cube, spec: ScannerSpec, n_bands: int = 5, timestamp_s: float = 0.0) -> SensorFrame:
    """A raw 3D image ``[x][y][z]`` (the Walabot SDK's ``GetRawImage``, 0..255) as a :class:`SensorFrame`.

    The reduction the Walabot adapter documents: amplitude = max over depth / 255, depth = depth
    of that maximum (the ``z`` samples spread evenly over ``depth_range_mm``), and per depth band
    of :func:`depth_band_edges` the max within the band / 255 and the depth of it.  Image
    convention of this module (columns x, row 0 at y max).

    Args:
        cube: ``(W, H, D)`` array (x, y, z), D >= 2, finite.
        spec: the scanner (``image_size`` is ``(W, H)``).
        n_bands: depth bands (0: none).
        timestamp_s: the frame's time.

    Raises:
        ScanError: wrong shape (the message names it), NaN or infinite voxels.
    """
    try:
        c = np.asarray(cube, dtype=np.float32)
    except (TypeError, ValueError):
        raise ScanError("raw cube is not a numeric array") from None
    w, h = spec.image_size
    if c.ndim != 3 or c.shape[:2] != (w, h) or c.shape[2] < 2:
        raise ScanError(
            f"raw cube has shape {c.shape}, expected ({w}, {h}, D >= 2) [x][y][z] for scanner {spec.name!r}"
        )
    if not np.all(np.isfinite(c)):
        raise ScanError(f"raw cube contains {int(np.count_nonzero(~np.isfinite(c)))} NaN or infinite voxels")
    d = c.shape[2]
    z0, z1 = spec.depth_range_mm
    zs = z0 + np.arange(d) * ((z1 - z0) / (d - 1))
    img = np.ascontiguousarray(np.transpose(c, (1, 0, 2))[::-1])  # (H, W, D): rows from y max down

    def reduce(block, zz):
        k = np.argmax(block, axis=2)
        return np.take_along_axis(block, k[..., None], axis=2)[..., 0] / 255.0, zz[k]

    amp, depth = reduce(img, zs)
    bands = band_depth = None
    if n_bands:
        edges = depth_band_edges(spec, n_bands)
        bands = np.zeros((n_bands, h, w), np.float32)
        band_depth = np.zeros((n_bands, h, w), np.float32)
        for b in range(n_bands):
            sel = (zs >= edges[b] - 1e-9) & ((zs < edges[b + 1] - 1e-9) | (b == n_bands - 1))
            if not sel.any():  # a band finer than the samples: its nearest slice
                sel = (
                    np.abs(zs - 0.5 * (edges[b] + edges[b + 1]))
                    == np.abs(zs - 0.5 * (edges[b] + edges[b + 1])).min()
                )
            bands[b], band_depth[b] = reduce(img[..., sel], zs[sel])
    return SensorFrame(
        amp.astype(np.float32), float(timestamp_s), depth.astype(np.float32), 1.0, bands, band_depth
    )


def sensor_from_image(spec: ScannerSpec) -> np.ndarray:
    """3x3: sensed image pixels (OpenCV, row 0 at sensor y max) -> sensor mm (x right, y up)."""
    dx, dy = spec.pixel_mm
    return np.array([[dx, 0.0, spec.arena_x_mm[0]], [0.0, -dy, spec.arena_y_mm[1]], [0.0, 0.0, 1.0]])


def image_from_sensor(spec: ScannerSpec) -> np.ndarray:
    """3x3 inverse of :func:`sensor_from_image`."""
    return np.linalg.inv(sensor_from_image(spec))


def _rot2(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def sensor3d_from_tag3d(spec: ScannerSpec) -> np.ndarray:
    """4x4 mm: the back tag's frame in the sensor frame (``thickness_mm`` above the sensing plane)."""
    r = np.eye(3)
    r[:2, :2] = _rot2(spec.tag_rotation_deg)
    return rigid(r, [spec.tag_center_mm[0], spec.tag_center_mm[1], spec.thickness_mm])


def _sensor2d_from_tag2d(spec: ScannerSpec) -> np.ndarray:
    m = np.eye(3)
    m[:2, :2] = _rot2(spec.tag_rotation_deg)
    m[:2, 2] = spec.tag_center_mm
    return m


def tag_object_points(size_mm: float) -> np.ndarray:
    """``(4, 3)`` tag corners in ``tag3d`` (OpenCV aruco order TL, TR, BR, BL; IPPE_SQUARE layout)."""
    h = size_mm / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _rvec_t_to_rigid(rvec, tvec) -> np.ndarray:
    r, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))
    return rigid(r, np.asarray(tvec, dtype=np.float64).reshape(3))


def camera3d_from_tag3d(
    intrinsics: Intrinsics,
    corners_px: np.ndarray,
    tag_size_mm: float,
    prefer_normal_camera3d: np.ndarray | None = None,
    method: str = "ippe",
) -> tuple[np.ndarray, float]:
    """The tag's pose from its four image corners.

    Args:
        intrinsics: the camera's pinhole intrinsics (pixels undistorted).
        corners_px: ``(4, 2)`` float64 camera px, aruco order (TL, TR, BR, BL of the tag image).
        tag_size_mm: edge of the black square.
        prefer_normal_camera3d: optional unit 3-vector; IPPE's two solutions are disambiguated by
            the tag normal closest to it (the wall normal in camera coordinates), else by the
            smaller reprojection error.
        method: ``"ippe"`` (``cv2.SOLVEPNP_IPPE_SQUARE``) or ``"homography"`` (DLT on the corners,
            then :func:`mpar_addon.rig.pose_from_homography`).

    Returns:
        ``(camera3d_from_tag3d 4x4 mm, reprojection rms px)``.
    """
    corners = as_points2(corners_px, "scanner tag corners_px", 4)
    if corners.shape != (4, 2):
        raise GeometryError(f"scanner tag corners_px must have shape (4, 2), got {corners.shape}")
    obj = tag_object_points(tag_size_mm)
    if method == "homography":
        camera_from_tag = estimate_homography(obj[:, :2], corners)
        pose = pose_from_homography(intrinsics, camera_from_tag)
        proj = apply_homography(plane_homography(intrinsics, pose), obj[:, :2])
        return pose, float(np.sqrt(np.mean(np.sum((proj - corners) ** 2, axis=1))))
    if method != "ippe":
        raise ConfigError(f"tag pose method {method!r} is not 'ippe' or 'homography'")
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        obj, corners.reshape(-1, 1, 2), intrinsics.K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if not n:
        raise GeometryError("IPPE found no pose for the scanner tag")
    poses = [_rvec_t_to_rigid(r, t) for r, t in zip(rvecs, tvecs, strict=True)]
    errs = np.asarray(errs, dtype=np.float64).reshape(-1)
    if prefer_normal_camera3d is not None and len(poses) > 1:
        pref = np.asarray(prefer_normal_camera3d, dtype=np.float64)
        best = int(np.argmax([p[:3, 2] @ pref for p in poses]))
    else:
        best = int(np.argmin(errs))
    return poses[best], float(errs[best])


def rigid2d_fit(src_points: np.ndarray, dst_points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares 2D similarity ``dst ~ s R src + t`` (Umeyama), returned with the scale forced to 1.

    Args:
        src_points, dst_points: ``(N, 2)`` float64, N >= 2.

    Returns:
        ``(dst_from_src 3x3 rigid, fitted scale s, rms residual of the rigid fit)``.
    """
    src = as_points2(src_points, "src_points", 2)
    dst = as_points2(dst_points, "dst_points", 2)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sv, vt = np.linalg.svd(cov)
    d = np.diag([1.0, 1.0 if np.linalg.det(u @ vt) > 0 else -1.0])
    r = u @ d @ vt
    var_s = float((a**2).sum() / len(src))
    if var_s <= 0:
        raise GeometryError("rigid2d_fit: source points coincide")
    scale = float(np.trace(np.diag(sv) @ d) / var_s)
    t = mu_d - r @ mu_s
    m = np.eye(3)
    m[:2, :2] = r
    m[:2, 2] = t
    res = dst - (src @ r.T + t)
    return m, scale, float(np.sqrt(np.mean(np.sum(res**2, axis=1))))


@dataclass
class ScanGeometry:
    """Where one sensed image lies, and its chain to the projector (equation 5).

    All 3x3 homographies are normalised; ``projector_from_image`` is ``None`` when the caller gave
    no ``projector_from_camera``, and ``camera_from_sensor`` too when a tracker's pose was given
    without the camera's registration (``method == "given"``, :func:`given_pose_geometry`).  ``tilt_deg``, ``gap_mm``, ``tag_rms_px`` and
    ``camera3d_from_tag3d`` come from the free 6-DoF tag pose and are NaN / ``None`` when it was not
    computed (``"on_wall"`` with a tag under ``gate_min_tag_px``).  ``scale_ratio``: the tag's
    apparent size over its true size at the tag plane (``"on_wall"``).
    """

    method: str
    wall_from_sensor: np.ndarray
    camera_from_sensor: np.ndarray
    wall_from_image: np.ndarray
    projector_from_image: np.ndarray | None
    tilt_deg: float
    gap_mm: float
    tag_rms_px: float
    scale_ratio: float = 1.0
    camera3d_from_tag3d: np.ndarray | None = None


def scan_geometry(
    intrinsics: Intrinsics,
    spec: ScannerSpec,
    corners_px: np.ndarray,
    camera_from_wall: np.ndarray,
    projector_from_camera: np.ndarray | None = None,
    method: str = "on_wall",
    max_tilt_deg: float = 20.0,
    max_gap_mm: float = 25.0,
    max_scale_error: float = 0.12,
    gate_min_tag_px: float = 60.0,
    *,
    inputs_checked: bool = False,
) -> ScanGeometry:
    """Place the sensed image on the wall and in the projector from one view of the scanner tag.

    Args:
        intrinsics: camera intrinsics (the same pixel model as ``camera_from_wall``).
        spec: the scanner.
        corners_px: ``(4, 2)`` camera px of the back tag's corners (aruco order).
        camera_from_wall: 3x3 homography wall mm -> camera px of this frame (the session's).
        projector_from_camera: optional 3x3 homography camera px -> projector px (via the wall).
        method: ``"on_wall"`` (default) or ``"free"`` (the paper's), see the module docstring.
        max_tilt_deg, max_gap_mm: refuse a view whose free tag pose puts the sensing plane more
            than this tilted against, or away from, the wall (scanner lifted, wrong tag, bad pose).
        max_scale_error: ``"on_wall"`` refuses a view where the tag appears more than this
            fraction larger or smaller than ``tag_size_mm`` at the tag plane, or is distorted
            (rigid-fit residual over this fraction of its size).
        gate_min_tag_px: with ``"on_wall"``, the free pose's tilt and gap are only used as gates
            when the tag spans at least this many pixels: on a smaller tag (a 88 mm tag at 2 m is
            ~35 px) the free pose's normal is uncertain by many degrees and its depth by
            centimetres, and the gates would refuse good views.
        inputs_checked: the caller has already validated and normalised the homographies.

    Raises:
        ScanError: the view is implausible (the frame must be skipped, not fused).
        GeometryError: degenerate input (NaN, singular homography).
    """
    if method not in ("on_wall", "free"):
        raise ConfigError(f"scan geometry method {method!r} is not 'on_wall' or 'free'")
    if not inputs_checked:  # validated once; products below stay regular
        camera_from_wall = normalize_homography(camera_from_wall)
        if projector_from_camera is not None:
            projector_from_camera = normalize_homography(projector_from_camera)
    corners = as_points2(corners_px, "scanner tag corners_px", 4)
    if corners.shape != (4, 2):
        raise GeometryError(f"scanner tag corners_px must have shape (4, 2), got {corners.shape}")
    camera3d_from_wall3d = pose_from_homography(intrinsics, camera_from_wall)
    tag_px = float(np.mean(np.hypot(*(corners - np.roll(corners, 1, axis=0)).T)))
    tilt_deg = gap_mm = rms = float("nan")
    tag_pose = None
    if method == "free" or tag_px >= gate_min_tag_px:
        # the paper's 6-DoF pose: the free method's placement, and the on-wall method's gates
        tag_pose, rms = camera3d_from_tag3d(
            intrinsics, corners, spec.tag_size_mm, prefer_normal_camera3d=camera3d_from_wall3d[:3, 2]
        )
        camera3d_from_sensor3d = tag_pose @ invert_rigid(sensor3d_from_tag3d(spec))
        wall3d_from_sensor3d = invert_rigid(camera3d_from_wall3d) @ camera3d_from_sensor3d
        tilt_deg = math.degrees(math.acos(float(np.clip(wall3d_from_sensor3d[2, 2], -1.0, 1.0))))
        gap_mm = float(wall3d_from_sensor3d[2, 3])
        if tilt_deg > max_tilt_deg:
            raise ScanError(f"scanner tilted {tilt_deg:.1f} deg against the wall (limit {max_tilt_deg:g})")
        if abs(gap_mm) > max_gap_mm:
            raise ScanError(f"scanner sensing plane {gap_mm:.1f} mm off the wall (limit {max_gap_mm:g})")
    scale = 1.0
    if method == "free":
        camera_from_sensor = plane_homography(intrinsics, camera3d_from_sensor3d)
        wall_from_sensor = _unit22(_inv3(camera_from_wall) @ camera_from_sensor)
    else:
        camera_from_tagplane = camera_from_tag_plane(intrinsics, camera3d_from_wall3d, spec.thickness_mm)
        corners_on_plane = apply_homography(_inv3(camera_from_tagplane), corners)
        if not np.all(np.isfinite(corners_on_plane)):
            raise ScanError("scanner tag corners do not back-project onto the wall")
        wall_from_tag2d, scale, resid_mm = rigid2d_fit(
            tag_object_points(spec.tag_size_mm)[:, :2], corners_on_plane
        )
        if abs(scale - 1.0) > max_scale_error:
            raise ScanError(
                f"scanner tag appears {scale:.2f}x its size at the tag plane (limit ±{max_scale_error:.0%}): "
                "scanner lifted off the wall, or wrong thickness_mm / tag_size_mm"
            )
        if resid_mm > max_scale_error * spec.tag_size_mm:
            raise ScanError(f"scanner tag is distorted by {resid_mm:.1f} mm: not parallel to the wall")
        wall_from_sensor = wall_from_tag2d @ _inv3(_sensor2d_from_tag2d(spec))
        camera_from_sensor = _unit22(camera_from_wall @ wall_from_sensor)
    s_from_i = sensor_from_image(spec)
    wall_from_image = _unit22(wall_from_sensor @ s_from_i)
    projector_from_image = None
    if projector_from_camera is not None:
        # equation 5
        projector_from_image = _unit22(projector_from_camera @ camera_from_sensor @ s_from_i)
    return ScanGeometry(
        method,
        wall_from_sensor,
        camera_from_sensor,
        wall_from_image,
        projector_from_image,
        tilt_deg,
        gap_mm,
        rms,
        scale,
        tag_pose,
    )


def pose_sigma_mm(
    spec: ScannerSpec,
    sigma_mm: float | None = None,
    sigma_deg: float | None = None,
    covariance: np.ndarray | None = None,
) -> float:
    """The rms placement error (mm) over the scanner's arena of a pose known to ``sigma_mm``
    (position, per axis) and ``sigma_deg`` (rotation about the wall's normal), or to a 3x3
    ``covariance`` of (x mm, y mm, angle rad): ``sqrt(var_x + var_y + var_angle * R^2)``, R the
    arena's rms radius.

    Raises:
        ConfigError: no uncertainty at all, a negative or non-finite one, a covariance that is
            not 3x3 symmetric positive semi-definite.
    """
    dx, dy = spec.pixel_mm
    w, h = spec.image_size
    r2 = ((w * dx) ** 2 + (h * dy) ** 2) / 12.0  # mean squared radius of the arena's area
    if covariance is not None:
        c = np.asarray(covariance, dtype=np.float64)
        if c.shape != (3, 3) or not np.all(np.isfinite(c)):
            raise ConfigError(f"pose covariance must be a finite 3x3 (x mm, y mm, angle rad), got {c.shape}")
        if (
            not np.allclose(c, c.T, atol=1e-9 * max(1.0, float(np.abs(c).max())))
            or np.linalg.eigvalsh(c).min() < -1e-12
        ):
            raise ConfigError("pose covariance must be symmetric positive semi-definite")
        return float(math.sqrt(max(c[0, 0] + c[1, 1] + c[2, 2] * r2, 0.0)))
    if sigma_mm is None or sigma_deg is None:
        raise ConfigError(
            "pose without uncertainty: a tracker's pose needs sigma_mm and sigma_deg (or covariance)"
        )
    s, a = float(sigma_mm), float(sigma_deg)
    if not (math.isfinite(s) and math.isfinite(a) and s >= 0 and a >= 0):
        raise ConfigError(
            f"pose uncertainty must be finite and >= 0, got sigma_mm={sigma_mm}, sigma_deg={sigma_deg}"
        )
    return float(math.sqrt(2 * s**2 + math.radians(a) ** 2 * r2))


def given_pose_geometry(
    spec: ScannerSpec,
    wall_from_sensor: np.ndarray | None = None,
    camera_from_sensor: np.ndarray | None = None,
    camera_from_wall: np.ndarray | None = None,
    projector_from_camera: np.ndarray | None = None,
    max_tilt_deg: float = 20.0,
    max_gap_mm: float = 25.0,
    max_scale_error: float = 0.05,
) -> ScanGeometry:
    """:class:`ScanGeometry` of a scanner placed by a tracker (method ``"given"``).

    ``wall_from_sensor``: 3x3 rigid (sensor mm -> wall mm), or a 4x4 ``wall3d_from_sensor3d``
    (its tilt and its gap off the wall are checked against ``max_tilt_deg`` / ``max_gap_mm``,
    then it is taken flat); or ``camera_from_sensor`` (3x3) with ``camera_from_wall``, whose
    product ``inv(camera_from_wall) @ camera_from_sensor`` must be rigid within
    ``max_scale_error``.  ``camera_from_sensor`` and equation 5's ``projector_from_image`` are
    computed when the registration is given, else ``None``.

    Raises:
        ScanError: the pose is not a rigid placement flat on the wall.
        GeometryError: NaN, singular or wrongly shaped matrices.
    """
    tilt = gap = float("nan")
    if wall_from_sensor is not None:
        m = np.asarray(wall_from_sensor, dtype=np.float64)
        if m.shape == (4, 4):
            if not np.all(np.isfinite(m)):
                raise GeometryError("wall3d_from_sensor3d has NaN or infinite entries")
            tilt = math.degrees(math.acos(float(np.clip(m[2, 2], -1.0, 1.0))))
            gap = float(m[2, 3])
            if tilt > max_tilt_deg:
                raise ScanError(f"scanner tilted {tilt:.1f} deg against the wall (limit {max_tilt_deg:g})")
            if abs(gap) > max_gap_mm:
                raise ScanError(f"scanner sensing plane {gap:.1f} mm off the wall (limit {max_gap_mm:g})")
            a = math.atan2(m[1, 0], m[0, 0])
            m = np.array(
                [[math.cos(a), -math.sin(a), m[0, 3]], [math.sin(a), math.cos(a), m[1, 3]], [0, 0, 1.0]]
            )
        elif m.shape != (3, 3):
            raise GeometryError(f"wall_from_sensor must be 3x3 or 4x4, got {m.shape}")
        if not np.all(np.isfinite(m)):
            raise GeometryError("wall_from_sensor has NaN or infinite entries")
        wall_from_sensor = m
    else:
        if camera_from_wall is None:
            raise GeometryError("camera_from_sensor needs camera_from_wall to place the scan on the wall")
        wall_from_sensor = _unit22(
            _inv3(normalize_homography(camera_from_wall)) @ normalize_homography(camera_from_sensor)
        )
    r = wall_from_sensor[:2, :2]
    sv = np.linalg.svd(r, compute_uv=False)
    if (
        abs(wall_from_sensor[2, 0]) + abs(wall_from_sensor[2, 1]) > 1e-6
        or abs(sv[0] - 1) > max_scale_error
        or abs(sv[1] - 1) > max_scale_error
        or np.linalg.det(r) <= 0
    ):
        raise ScanError(
            f"wall_from_sensor is not a rigid placement on the wall (singular values {sv[0]:.3f}, {sv[1]:.3f})"
        )
    cfs = pfi = None
    s_from_i = sensor_from_image(spec)
    if camera_from_wall is not None:
        cfw = normalize_homography(camera_from_wall)
        cfs = _unit22(cfw @ wall_from_sensor)
        if projector_from_camera is not None:
            pfi = _unit22(normalize_homography(projector_from_camera) @ cfs @ s_from_i)  # equation 5
    return ScanGeometry(
        "given", wall_from_sensor, cfs, _unit22(wall_from_sensor @ s_from_i), pfi, tilt, gap, float("nan")
    )


def camera_from_tag_plane(
    intrinsics: Intrinsics, camera3d_from_wall3d: np.ndarray, thickness_mm: float
) -> np.ndarray:
    """3x3: wall mm (x, y) on the plane ``thickness_mm`` in front of the wall -> camera px.

    The tag of a scanner pressed flat on the wall lies in that plane: same rotation as the wall,
    origin shifted along the wall's normal (not normalised; ``apply_homography`` does not care).
    """
    r, t = camera3d_from_wall3d[:3, :3], camera3d_from_wall3d[:3, 3]
    return intrinsics.K @ np.column_stack([r[:, 0], r[:, 1], t + r[:, 2] * float(thickness_mm)])


def tag_corners_on_wall(spec: ScannerSpec, wall_from_sensor: np.ndarray) -> np.ndarray:
    """``(4, 2)`` wall mm of the back tag's corners (aruco order) for a scanner placed by
    ``wall_from_sensor`` (3x3 rigid), as seen along the wall's normal."""
    tag = tag_object_points(spec.tag_size_mm)[:, :2] @ _rot2(spec.tag_rotation_deg).T + spec.tag_center_mm
    m = np.asarray(wall_from_sensor, dtype=np.float64)
    return tag @ m[:2, :2].T + m[:2, 2]


def scanner_polygon_mm(
    spec: ScannerSpec, wall_from_sensor: np.ndarray, margin_mm: float = 15.0
) -> np.ndarray:
    """``(4, 2)`` wall mm: the scanner's back face (``spec.body_mm`` centred on the sensor, grown
    by ``margin_mm``) for a scanner placed by ``wall_from_sensor`` (3x3 rigid)."""
    bw, bh = spec.body_mm[0] / 2 + margin_mm, spec.body_mm[1] / 2 + margin_mm
    body = np.array([[-bw, bh], [bw, bh], [bw, -bh], [-bw, -bh]])
    m = np.asarray(wall_from_sensor, dtype=np.float64)
    return body @ m[:2, :2].T + m[:2, 2]


def _inv3(m: np.ndarray) -> np.ndarray:
    """Inverse of a regular 3x3 by its adjugate (LAPACK's per-call overhead dominates at this size)."""
    a, b, c, d, e, f, g, h, i = m.ravel()
    cof = np.array(
        [
            [e * i - f * h, c * h - b * i, b * f - c * e],
            [f * g - d * i, a * i - c * g, c * d - a * f],
            [d * h - e * g, b * g - a * h, a * e - b * d],
        ]
    )
    det = a * cof[0, 0] + b * cof[1, 0] + c * cof[2, 0]
    if not abs(det) > 1e-300:
        raise GeometryError("singular 3x3 matrix")
    return cof / det


def _unit22(m: np.ndarray) -> np.ndarray:
    """Scale a product of validated homographies to ``[2, 2] == 1``."""
    if not (abs(m[2, 2]) > 1e-12 and np.all(np.isfinite(m))):
        raise GeometryError("homography chain maps the origin to infinity")
    return m / m[2, 2]


class ScannerTagDetector:
    """Finds the scanner's back tag in camera frames.

    aruco (tag36h11, ``CORNER_REFINE_SUBPIX``) finds it; with ``refine="edges"`` (default) the
    corners are then re-measured by :func:`mpar_addon.registration.refine_corners`, the session's
    own edge-fitting in linear light: aruco's corners of a small dark square sit a few tenths of a
    pixel inwards, the edge fit a few hundredths from the truth.  Keeps the last position and
    searches a window around it first (a full 1280 x 720 frame costs several ms, the window a
    fraction of that), falling back to the whole frame.

    Args:
        tag_id: the scanner tag's id.
        gamma: the camera's encoding gamma (for the linear-light refinement).
        refine: ``"edges"`` or ``"subpix"`` (aruco's corners as they are).
    """

    def __init__(
        self,
        tag_id: int,
        gamma: float = 2.2,
        refine: str = "edges",
        roi_margin: float = 1.0,
        min_roi_px: int = 96,
        upscale_below_px: float = 48.0,
        keep_lost_frames: int = 5,
    ):
        if refine not in ("edges", "subpix"):
            raise ConfigError(f"refine must be 'edges' or 'subpix', got {refine!r}")
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(
            cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params
        )
        self.tag_id = int(tag_id)
        self.refine = refine
        self._lut = (
            ((np.arange(256, dtype=np.float64) / 255.0) ** float(gamma)).astype(np.float32).reshape(1, 256)
        )
        self.roi_margin = float(roi_margin)
        self.min_roi_px = int(min_roi_px)
        self.upscale_below_px = float(upscale_below_px)
        self.keep_lost_frames = int(keep_lost_frames)
        self._last: np.ndarray | None = None
        self._lost = 0

    def reset(self) -> None:
        self._last = None
        self._lost = 0

    def _detect_in(self, gray: np.ndarray, x0: int, y0: int, upscale: int = 1) -> np.ndarray | None:
        img = (
            gray
            if upscale == 1
            else cv2.resize(gray, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_LINEAR)
        )
        corners, ids, _ = self._detector.detectMarkers(img)
        if ids is None:
            return None
        for c, i in zip(corners, ids.reshape(-1), strict=True):
            if int(i) == self.tag_id:
                c = np.asarray(c, dtype=np.float64).reshape(4, 2)
                if upscale != 1:  # pixel centres: x_src = (x_dst + 0.5) / k - 0.5
                    c = (c + 0.5) / upscale - 0.5
                if self.refine == "edges":
                    from ..registration import (
                        refine_corners,  # the session's; imported late, it imports us not
                    )

                    c = refine_corners(cv2.LUT(gray, self._lut), c[None])[0]
                return c + [x0, y0]
        return None

    def detect(self, frame: np.ndarray, near_px: np.ndarray | None = None) -> np.ndarray | None:
        """``(4, 2)`` float64 camera px of the tag's corners (aruco order), or ``None`` if not seen.

        ``frame``: ``(H, W)`` grey or ``(H, W, 3)`` BGR uint8.  A tag last seen smaller than
        ``upscale_below_px`` is searched for in its window enlarged 2x (aruco misses tags of under
        ~30 px; enlarging a small window is cheap).  ``near_px``: ``(4, 2)`` camera px where the
        caller expects the tag (e.g. predicted from its motion); the window is centred there.
        """
        if near_px is not None:
            near = np.asarray(near_px, dtype=np.float64)
            if near.shape != (4, 2):
                raise ScanError(f"near_px must have shape (4, 2), got {near.shape}")
            if np.all(np.isfinite(near)):
                self._last = near
        img = np.asarray(frame)
        if img.ndim == 3 and img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if img.ndim != 2 or img.dtype != np.uint8:
            raise ScanError(f"camera frame must be (H, W) or (H, W, 3) uint8, got {img.shape} {img.dtype}")
        h, w = img.shape
        if self._last is not None:
            lo, hi = self._last.min(axis=0), self._last.max(axis=0)
            size = float((hi - lo).max())
            pad = max(self.min_roi_px / 2, self.roi_margin * size)
            x0, y0 = (max(0, int(v)) for v in np.floor(lo - pad))
            x1, y1 = min(w, int(math.ceil(hi[0] + pad))), min(h, int(math.ceil(hi[1] + pad)))
            if x1 - x0 > 16 and y1 - y0 > 16:
                up = 2 if size < self.upscale_below_px else 1
                found = self._detect_in(img[y0:y1, x0:x1], x0, y0, up)
                if found is not None:
                    self._last, self._lost = found, 0
                    return found
        found = self._detect_in(img, 0, 0)
        if found is not None:
            self._last, self._lost = found, 0
            return found
        self._last = self._last_lost()
        return None

    def _last_lost(self) -> np.ndarray | None:
        # keep the old window for a few frames: the tag may reappear where it vanished
        self._lost += 1
        if self._lost > self.keep_lost_frames:
            self._lost = 0
            return None
        return self._last
