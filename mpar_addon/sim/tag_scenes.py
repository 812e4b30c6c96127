"""Synthetic camera frames for measuring a tag detector: tags at a size, angle and light, and
tag-free site walls.

:func:`tag_frame` renders tag36h11 tags printed on a plane seen by a pinhole camera from a
distance that makes them ``size_px`` pixels on a side face-on, the plane turned ``angle_deg``
about an axis in it (so one pair of sides is foreshortened by about ``cos(angle)``), under a
:class:`Look` (blur, sensor noise, exposure, uneven light).  It returns the frame and the true
corners (OpenCV pixels and corner order), for recall and corner-error figures.

:func:`site_frame` renders a wall without a single tag36h11 tag: brick, concrete, a rebar mesh,
a printed drawing, or markers of other families (aruco 4x4 / 5x5 / 6x6, AprilTag 16h5 / 25h9,
QR codes, a chessboard), seen in perspective under the same kinds of light: any tag a detector
reports in it is false.

Rendering model, like :mod:`mpar_addon.sim.rig`: albedo sampled nearest-neighbour at
``SUPERSAMPLE`` x and area-averaged to camera pixels (OpenCV's pixel-centre convention kept),
times the illumination, Gaussian blur, gamma 2.2 encoding, Gaussian noise, 8-bit quantisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import apply_homography
from ..tags import CELLS_BLACK, tag_cells

SUPERSAMPLE = 3
PAPER = 0.85
INK = 0.05
FOCAL_PX = 1000.0
TAG_MM = 100.0


@dataclass(frozen=True)
class Look:
    """How the frame is exposed and lit.

    ``exposure``: scale of the linear radiance (1 = paper at 0.85 of full scale; 3 overexposes,
    0.1 underexposes).  ``light``: ``"even"``, ``"hotspot"`` (a projector's bright spot: 4x in
    a Gaussian of a fifth of the frame's width) or ``"sun"`` (a gradient across the frame from
    0.15x to 2.5x, as sunlight through a window).  ``blur_px``: Gaussian sigma.  ``noise``:
    sensor noise sigma, grey levels.
    """

    blur_px: float = 0.7
    noise: float = 2.0
    exposure: float = 1.0
    light: str = "even"
    name: str = "nominal"


LOOKS = {
    "nominal": Look(),
    "blur 1.5 px": Look(blur_px=1.5, name="blur 1.5 px"),
    "noise 8": Look(noise=8.0, name="noise 8"),
    "overexposed": Look(exposure=2.5, name="overexposed"),
    "underexposed": Look(exposure=0.12, name="underexposed"),
    "hot spot": Look(light="hotspot", name="hot spot"),
    "sunlight": Look(light="sun", name="sunlight"),
}


def _illumination(shape: tuple[int, int], look: Look, rng: np.random.Generator) -> np.ndarray:
    h, w = shape
    if look.light == "even":
        return np.full(shape, look.exposure, np.float32)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    if look.light == "hotspot":
        cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
        s = 0.2 * w
        return (look.exposure * (1.0 + 3.0 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s)))).astype(
            np.float32
        )
    if look.light == "sun":
        a = rng.uniform(0, 2 * math.pi)
        t = ((x - w / 2) * math.cos(a) + (y - h / 2) * math.sin(a)) / (0.5 * math.hypot(w, h)) * 0.5 + 0.5
        return (look.exposure * (0.15 + 2.35 * np.clip(t, 0, 1))).astype(np.float32)
    raise ValueError(f"light must be 'even', 'hotspot' or 'sun', got {look.light!r}")


def _finish(albedo: np.ndarray, look: Look, rng: np.random.Generator) -> np.ndarray:
    """Linear albedo ``(H, W)`` float32 -> the camera's 8-bit grey frame."""
    radiance = albedo * _illumination(albedo.shape, look, rng)
    if look.blur_px > 0:
        radiance = cv2.GaussianBlur(radiance, (0, 0), look.blur_px)
    encoded = np.power(np.clip(radiance, 0.0, 1.0), 1.0 / 2.2) * 255.0
    if look.noise > 0:
        encoded += rng.standard_normal(encoded.shape, dtype=np.float32) * np.float32(look.noise)
    return np.clip(np.rint(encoded), 0, 255).astype(np.uint8)


def _paste(albedo: np.ndarray, pattern: np.ndarray, camera_from_pattern: np.ndarray) -> None:
    """Draw ``pattern`` (float32 albedo, one pixel per cell) into ``albedo`` through the homography
    ``camera_from_pattern`` (pattern pixel *centres* at integer + 0.5 of its cell coordinates),
    supersampled nearest-neighbour and area-averaged; in place."""
    h, w = albedo.shape
    ph, pw = pattern.shape
    s = SUPERSAMPLE
    outline = apply_homography(camera_from_pattern, np.array([[0, 0], [pw, 0], [pw, ph], [0, ph]], float))
    if not np.all(np.isfinite(outline)):
        return
    x0, y0 = np.floor(outline.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(outline.max(axis=0)).astype(int) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 <= x0 or y1 <= y0:
        return
    hi_from_cam = np.array([[s, 0, (s - 1) / 2.0 - s * x0], [0, s, (s - 1) / 2.0 - s * y0], [0, 0, 1.0]])
    cells_from_pix = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])  # pattern pixel i -> cell i + 0.5
    roi_hi = cv2.resize(albedo[y0:y1, x0:x1], None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)
    m = hi_from_cam @ camera_from_pattern @ cells_from_pix
    cv2.warpPerspective(
        pattern, m, roi_hi.shape[::-1], dst=roi_hi, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_TRANSPARENT
    )
    albedo[y0:y1, x0:x1] = cv2.resize(roi_hi, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)


def plane_camera_from_plane(
    shape: tuple[int, int], distance_mm: float, angle_deg: float, axis_deg: float, roll_deg: float,
    offset_px: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:  # fmt: skip
    """3x3 ``camera_from_plane``: plane mm (x right, y down) -> camera pixels.

    The plane passes through the point on the optical axis at ``distance_mm`` and is turned
    ``angle_deg`` about an axis in it at ``axis_deg`` from its x axis, then ``roll_deg`` about its
    normal; the camera (focal :data:`FOCAL_PX`) looks at it from the origin.
    """
    h, w = shape
    k = np.array(
        [
            [FOCAL_PX, 0, (w - 1) / 2.0 + offset_px[0]],
            [0, FOCAL_PX, (h - 1) / 2.0 + offset_px[1]],
            [0, 0, 1.0],
        ]
    )
    r_roll = _rot_z(math.radians(roll_deg))
    a = math.radians(axis_deg)
    axis = np.array([math.cos(a), math.sin(a), 0.0])
    r_tilt = cv2.Rodrigues(axis * math.radians(angle_deg))[0]
    r = r_tilt @ r_roll
    t = np.array([0.0, 0.0, distance_mm])
    return k @ np.column_stack([r[:, 0], r[:, 1], t])


def _rot_z(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


_TAG_PATTERNS: dict[int, np.ndarray] = {}


def tag_pattern(tag_id: int) -> np.ndarray:
    """10 x 10 float32 albedo: the tag's 8 x 8 cells in a one-cell white quiet zone."""
    p = _TAG_PATTERNS.get(tag_id)
    if p is None:
        cells = cv2.copyMakeBorder(tag_cells(tag_id), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=255)
        p = np.where(cells > 127, PAPER, INK).astype(np.float32)
        _TAG_PATTERNS[tag_id] = p
    return p


@dataclass
class TagFrame:
    """A rendered frame: ``gray`` ``(H, W)`` uint8, ``ids`` ``(N,)``, true ``corners`` ``(N, 4, 2)``
    (OpenCV pixels and order), and each tag's longest and shortest side in pixels."""

    gray: np.ndarray
    ids: np.ndarray
    corners: np.ndarray
    long_px: np.ndarray
    short_px: np.ndarray


def tag_frame(
    rng: np.random.Generator,
    size_px: float,
    angle_deg: float,
    look: Look = LOOKS["nominal"],
    shape: tuple[int, int] = (720, 1280),
    grid: int = 3,
    background: np.ndarray | None = None,
) -> TagFrame:
    """``grid`` x ``grid`` tags of :data:`TAG_MM` on a plane ``size_px`` px on a side face-on,
    turned ``angle_deg`` about a random in-plane axis, rolled at random, random ids (0..539),
    centres 2.2 tag sizes apart.  ``background``: the plane's albedo around the tags' paper
    (``(H, W)`` float32, camera pixels), plain paper by default."""
    h, w = shape
    distance = FOCAL_PX * TAG_MM / float(size_px)
    cam_from_plane = plane_camera_from_plane(
        shape, distance, angle_deg, rng.uniform(0, 180), rng.uniform(0, 360),
        offset_px=tuple(rng.uniform(-0.5, 0.5, 2) * np.array([0.1 * w, 0.1 * h])),
    )  # fmt: skip
    albedo = np.full(shape, PAPER, np.float32) if background is None else background.astype(np.float32).copy()
    ids = rng.choice(540, grid * grid, replace=False)
    pitch = 2.2 * TAG_MM
    cell = TAG_MM / CELLS_BLACK
    out_ids, out_corners = [], []
    for k, tag_id in enumerate(ids):
        cx = (k % grid - (grid - 1) / 2.0) * pitch
        cy = (k // grid - (grid - 1) / 2.0) * pitch
        # pattern cell (u, v) (0..10 with the quiet zone) -> plane mm
        plane_from_cells = np.array([[cell, 0, cx - 5 * cell], [0, cell, cy - 5 * cell], [0, 0, 1.0]])
        m = cam_from_plane @ plane_from_cells
        black = apply_homography(m, np.array([[1, 1], [9, 1], [9, 9], [1, 9]], float))
        if (
            not np.all(np.isfinite(black))
            or np.any(black < 2)
            or np.any(black[:, 0] > w - 3)
            or np.any(black[:, 1] > h - 3)
        ):
            continue  # fmt: skip
        # wholly in front of the camera
        if np.any(_depth(cam_from_plane, black) <= 0):
            continue
        _paste(albedo, tag_pattern(int(tag_id)), m)
        out_ids.append(int(tag_id))
        out_corners.append(black)
    gray = _finish(albedo, look, rng)
    corners = np.array(out_corners).reshape(-1, 4, 2)
    sides = np.linalg.norm(corners - corners[:, [1, 2, 3, 0]], axis=2) if len(corners) else np.zeros((0, 4))
    return TagFrame(gray, np.array(out_ids, int), corners, sides.max(axis=1), sides.min(axis=1))


def _depth(cam_from_plane: np.ndarray, px: np.ndarray) -> np.ndarray:
    plane = apply_homography(np.linalg.inv(cam_from_plane), px)
    return (cam_from_plane @ np.column_stack([plane, np.ones(len(plane))]).T)[2]


# ---------------------------------------------------------------------------------------------
# Tag-free site walls

SITE_KINDS = ("brick", "concrete", "rebar", "drawing", "markers", "qr", "chessboard")

_OTHER_DICTS = (
    cv2.aruco.DICT_4X4_250,
    cv2.aruco.DICT_5X5_250,
    cv2.aruco.DICT_6X6_250,
    cv2.aruco.DICT_7X7_250,
    cv2.aruco.DICT_APRILTAG_16h5,
    cv2.aruco.DICT_APRILTAG_25h9,
    cv2.aruco.DICT_ARUCO_ORIGINAL,
)


def _texture(kind: str, rng: np.random.Generator, n: int = 512) -> np.ndarray:
    """An ``(n, n)`` float32 albedo texture of a site surface (texture pixels)."""
    if kind == "brick":
        t = np.full((n, n), 0.55, np.float32)  # mortar
        bh = int(rng.integers(14, 40))
        bw = int(bh * rng.uniform(2.0, 3.0))
        gap = max(1, bh // 8)
        for r, y in enumerate(range(0, n, bh)):
            off = (r % 2) * bw // 2
            for x in range(-off, n, bw):
                t[y + gap : y + bh, max(x + gap, 0) : max(x + bw, 0)] = rng.uniform(0.15, 0.45)
        t += _noise(rng, n, 0.06, 3)
        return t
    if kind == "concrete":
        t = 0.45 + _noise(rng, n, 0.12, 40) + _noise(rng, n, 0.05, 6) + _noise(rng, n, 0.03, 1)
        for _ in range(int(rng.integers(20, 200))):  # pores
            c = tuple(int(v) for v in rng.integers(0, n, 2))
            cv2.circle(t, c, int(rng.integers(1, 4)), float(rng.uniform(0.05, 0.25)), -1)
        for _ in range(int(rng.integers(0, 6))):  # formwork tie holes
            c = tuple(int(v) for v in rng.integers(0, n, 2))
            cv2.circle(t, c, int(rng.integers(4, 10)), 0.08, -1)
        return t.astype(np.float32)
    if kind == "rebar":
        t = (0.45 + _noise(rng, n, 0.1, 30)).astype(np.float32)
        pitch = int(rng.integers(20, 70))
        thick = int(rng.integers(3, 9))
        for x in range(int(rng.integers(0, pitch)), n, pitch):
            cv2.line(t, (x, 0), (x, n), 0.08, thick)
        for y in range(int(rng.integers(0, pitch)), n, pitch):
            cv2.line(t, (0, y), (n, y), 0.1, thick)
        return t
    if kind == "drawing":
        t = np.full((n, n), PAPER, np.float32)
        for _ in range(int(rng.integers(10, 40))):
            p = rng.integers(0, n, 4)
            if rng.random() < 0.5:
                cv2.rectangle(t, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), INK, int(rng.integers(1, 4)))
            else:
                cv2.line(t, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), INK, int(rng.integers(1, 3)))
        for _ in range(int(rng.integers(3, 15))):  # text
            cv2.putText(
                t, "".join(rng.choice(list("ABCDEFGH0123456789-/."), int(rng.integers(3, 12)))),
                (int(rng.integers(0, n - 60)), int(rng.integers(10, n))), cv2.FONT_HERSHEY_SIMPLEX,
                float(rng.uniform(0.3, 1.2)), INK, 1,
            )  # fmt: skip
        for _ in range(int(rng.integers(0, 4))):  # filled hatches and solid blocks
            x, y = (int(v) for v in rng.integers(0, n - 60, 2))
            s = int(rng.integers(10, 60))
            if rng.random() < 0.5:
                t[y : y + s, x : x + s] = INK
            else:
                for k in range(0, 2 * s, 5):
                    cv2.line(t, (x + k, y), (x, y + k), INK, 1)
        return t
    if kind in ("markers", "qr", "chessboard"):
        t = np.full((n, n), PAPER, np.float32) + _noise(rng, n, 0.02, 4)
        if kind == "chessboard":
            sq = int(rng.integers(12, 50))
            yy, xx = np.mgrid[0:n, 0:n]
            t = np.where(((yy // sq) + (xx // sq)) % 2 == 0, INK, PAPER).astype(np.float32)
            return t
        slots = int(rng.integers(2, 5))
        step = n // slots
        for r in range(slots):
            for c in range(slots):
                img = _other_marker(rng) if kind == "markers" else _qr(rng)
                size = int(step * rng.uniform(0.5, 0.85))
                img = cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)
                y, x = r * step + (step - size) // 2, c * step + (step - size) // 2
                t[y : y + size, x : x + size] = np.where(img > 127, PAPER, INK)
        return t
    raise ValueError(f"site texture kind must be one of {SITE_KINDS}, got {kind!r}")


def _noise(rng: np.random.Generator, n: int, amp: float, scale: float) -> np.ndarray:
    m = max(2, int(n / max(scale, 1)))
    base = rng.standard_normal((m, m)).astype(np.float32)
    return cv2.resize(base, (n, n), interpolation=cv2.INTER_CUBIC) * np.float32(amp)


def _other_marker(rng: np.random.Generator) -> np.ndarray:
    d = cv2.aruco.getPredefinedDictionary(int(rng.choice(_OTHER_DICTS)))
    n_ids = d.bytesList.shape[0]
    bits = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, int(rng.integers(0, n_ids)), bits, borderBits=1)
    return cv2.copyMakeBorder(img, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=255)


def _qr(rng: np.random.Generator) -> np.ndarray:
    enc = cv2.QRCodeEncoder.create()
    text = "".join(rng.choice(list("abcdefghijklmnopqrstuvwxyz0123456789"), int(rng.integers(4, 60))))
    return enc.encode(text)


def site_frame(
    rng: np.random.Generator, kind: str, shape: tuple[int, int] = (360, 640), look: Look | None = None
) -> np.ndarray:
    """A tag-free wall of ``kind`` (:data:`SITE_KINDS`) seen in perspective: ``(H, W)`` uint8.

    The texture (1 mm per texture pixel, tiled by reflection) is seen from 0.6 to 2.5 m with a
    1000 px focal length, turned up to 60 degrees, under a random :data:`LOOKS` look."""
    h, w = shape
    tex = _texture(kind, rng)
    n = tex.shape[0]
    cam_from_plane = plane_camera_from_plane(
        shape, FOCAL_PX * rng.uniform(0.6, 2.5), rng.uniform(0, 60), rng.uniform(0, 180), rng.uniform(0, 360)
    )
    # texture pixel -> plane mm, texture centred on the optical axis, 1 mm per texture pixel
    m = cam_from_plane @ np.array([[1.0, 0, -n / 2], [0, 1.0, -n / 2], [0, 0, 1.0]])
    albedo = cv2.warpPerspective(tex, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if look is None:
        look = LOOKS[str(rng.choice(list(LOOKS)))]
    return _finish(np.clip(albedo, 0.0, 1.0), look, rng)
