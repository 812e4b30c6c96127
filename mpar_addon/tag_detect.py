"""The full tag search: AprilTag 3's detector, a fast pass and a thorough one, MPAR's corners.

:class:`CascadeDetector` is what the session runs when it does not track (the first frame, every
``detect_every`` frames, whenever tracking loses its grip).  It has :class:`TagDetector`'s
interface (``detect(gray) -> Detections``, ``linearize``) plus an optional hint: the tags the
last pose predicts in this frame.

* **Fast pass.**  AprilTag 3 (the ``pupil-apriltags`` binding of the reference C library) on the
  whole frame with its quads found at half resolution (``quad_decimate`` 2).  It finds every tag
  above ~25 px on a side at a quarter of the cost of a full-resolution search.
* **Thorough pass, where tags are expected.**  Tags the hint puts in the frame but the fast pass
  did not find (small, far, oblique, in shadow) are searched again at full resolution in small
  crops around their predicted place; their total area is capped (``roi_budget``), so the pass
  costs a few milliseconds at most.  Without a hint (nothing known yet, tracking lost) and with
  fewer than ``lost_min_tags`` tags found, the whole frame is searched at full resolution once.
* **MPAR's corners and code check.**  AprilTag's corners are converted to OpenCV's convention at
  this boundary (its pixel centres are at +0.5 and its corners run the other way round the tag),
  re-measured by :func:`~mpar_addon.registration.refine_corners` in linear light, and every quad
  whose 8 x 8 cells do not show its id's pattern (:func:`verify_codes`) is dropped: a textured
  wall that decodes by chance never becomes a tag.

Where ``pupil-apriltags`` cannot be imported (it ships wheels for the extension's platforms;
a source checkout on another one may lack it), OpenCV's aruco detector does both passes (the
thorough one on crops enlarged 2x) and :attr:`CascadeDetector.backend` says ``"aruco"``; a
warning says so once.

The C detector's lifetime is owned here: the binding's own destructor frees the tag family
before the detector that still refers to it (a known crash at interpreter exit or on a second
detector's deletion), so :meth:`AprilTagBackend.close` frees them in the right order, once, at
exit at the latest, and the binding's destructor then has nothing left to free.
"""

from __future__ import annotations

import atexit
import ctypes
import threading
import warnings
import weakref
from collections.abc import Callable, Collection
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import GeometryError
from .registration import Detections, check_gray, code_correlation, linear_lut, refine_corners
from .tags import FAMILY, aruco_dictionary

#: AprilTag's C code reads past a frame narrower than this (it crashes on 1..4-pixel sides);
#: no tag fits in it anyway.
MIN_SIDE_PX = 16
#: A larger frame is no camera frame (a wrong file or a stitched panorama): refused.
MAX_SIDE_PX = 8192

# AprilTag's corner k is OpenCV's corner _FROM_APRILTAG[k]: it lists the tag's corners the other
# way round, starting at the top-right one (measured on rendered tags, tests/test_tag_detect.py).
_FROM_APRILTAG = np.array([1, 0, 3, 2])


# ---------------------------------------------------------------------------------------------
# The AprilTag 3 backend


class _DetectorStruct(ctypes.Structure):
    """The head of AprilTag 3.1's ``apriltag_detector`` with its ``qtp`` (quad threshold
    parameters), which the binding does not expose.  The layout is checked against the
    library's defaults when a backend is made (:meth:`AprilTagBackend.__init__`)."""

    _fields_ = [
        ("nthreads", ctypes.c_int),
        ("quad_decimate", ctypes.c_float),
        ("quad_sigma", ctypes.c_float),
        ("refine_edges", ctypes.c_int),
        ("decode_sharpening", ctypes.c_double),
        ("debug", ctypes.c_int),
        ("min_cluster_pixels", ctypes.c_int),
        ("max_nmaxima", ctypes.c_int),
        ("critical_rad", ctypes.c_float),
        ("cos_critical_rad", ctypes.c_float),
        ("max_line_fit_mse", ctypes.c_float),
        ("min_white_black_diff", ctypes.c_int),
        ("deglitch", ctypes.c_int),
    ]


_LIVE: weakref.WeakSet = weakref.WeakSet()


def _close_all() -> None:
    for backend in list(_LIVE):
        backend.close()


atexit.register(_close_all)


def apriltag_available() -> bool:
    """Whether ``pupil-apriltags`` (AprilTag 3) can be imported here."""
    try:
        import pupil_apriltags  # noqa: F401
    except ImportError:
        return False
    return True


class AprilTagBackend:
    """One AprilTag 3 detector for tag36h11 (C library through ``pupil-apriltags``).

    ``detect(gray, decimate)`` returns tags in OpenCV's conventions.  :meth:`close` (or the
    interpreter's exit) frees the C objects, detector first and family second.
    """

    def __init__(self, nthreads: int = 1, decode_sharpening: float = 0.25):
        from pupil_apriltags import Detector

        self._lock = threading.Lock()
        self._det = Detector(families=FAMILY, nthreads=int(nthreads), quad_decimate=2.0, refine_edges=1)
        _LIVE.add(self)
        self._params = ctypes.cast(self._det.tag_detector_ptr, ctypes.POINTER(_DetectorStruct)).contents
        p = self._params
        if not (p.min_cluster_pixels == 5 and p.max_nmaxima == 10 and p.min_white_black_diff == 5):
            self.close()
            raise GeometryError("the AprilTag library's detector layout is not AprilTag 3.1's")
        # The binding stores decode_sharpening through int(), which makes 0.25 zero.
        p.decode_sharpening = float(decode_sharpening)

    def set_min_contrast(self, grey_levels: int) -> None:
        """AprilTag's ``min_white_black_diff``: a 3 x 3 block of its 4 x 4-pixel tiles whose
        grey range is below this is not thresholded (flat wall).  Its default, 5, thresholds
        every flat patch of a noisy frame into thousands of specks, which makes the search 5 to
        10 times slower; a few times the noise keeps only real edges."""
        with self._lock:
            if self._det is not None:
                self._params.min_white_black_diff = int(grey_levels)

    @property
    def closed(self) -> bool:
        return self._det is None

    def detect(
        self, gray: np.ndarray, decimate: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Tags in ``gray`` ``(H, W)`` uint8 (both sides >= :data:`MIN_SIDE_PX`).

        Returns ``ids`` ``(N,)`` int, ``corners`` ``(N, 4, 2)`` float64 OpenCV pixels in OpenCV's
        corner order, ``hamming`` ``(N,)`` int (bits corrected) and ``margin`` ``(N,)`` float
        (AprilTag's decision margin: how clearly the bits decoded).
        """
        with self._lock:
            if self._det is None:
                raise GeometryError("the AprilTag detector was closed")
            self._det.tag_detector_ptr.contents.quad_decimate = float(decimate)
            found = self._det.detect(gray)
        n = len(found)
        ids = np.array([d.tag_id for d in found], int)
        ham = np.array([d.hamming for d in found], int)
        margin = np.array([d.decision_margin for d in found], float)
        corners = np.zeros((n, 4, 2))
        for k, d in enumerate(found):
            # AprilTag's pixel (0, 0) covers [0, 1) x [0, 1), its centre at (0.5, 0.5); OpenCV's
            # centre is at (0, 0).
            corners[k] = np.asarray(d.corners, np.float64)[_FROM_APRILTAG] - 0.5
        return ids, corners, ham, margin

    def close(self) -> None:
        """Free the C detector and its family (idempotent)."""
        with self._lock:
            det, self._det = self._det, None
            self._params = None
            if det is None or det.tag_detector_ptr is None:
                return
            lib = det.libc
            lib.apriltag_detector_destroy.restype = None
            lib.apriltag_detector_destroy(det.tag_detector_ptr)  # it still reads the family
            for name, fam in det.tag_families.items():
                destroy = getattr(lib, f"{name}_destroy")
                destroy.restype = None
                destroy(fam)
            det.tag_families = {}
            det.tag_detector_ptr = None  # the binding's __del__ now frees nothing
        _LIVE.discard(self)

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - a destructor must not raise (e.g. at shutdown)
            pass


# ---------------------------------------------------------------------------------------------
# The cascade


@dataclass
class SearchStats:
    """What the last :meth:`CascadeDetector.detect` did (for diagnostics and benchmarks)."""

    fast: int = 0  #: tags the fast pass found (before the code check)
    expected_missing: int = 0  #: expected tags the fast pass did not find
    rois: int = 0  #: crops searched by the thorough pass
    roi_found: int = 0  #: tags the crops added
    full_thorough: bool = False  #: whether the whole frame was searched at full resolution
    near_rois: int = 0  #: crops searched round the tags found (no hint)
    hint: str = ""  #: where the expected tags came from: "given", "this frame" or ""
    rejected: int = 0  #: quads dropped by the code check
    unrefined: int = 0  #: tags kept with the detector's corners (the edge fit slid off)
    noise: float = 0.0  #: the frame's estimated sensor noise (grey levels)


class CascadeDetector:
    """The full tag search: fast pass, thorough pass where needed, MPAR's corner refinement.

    Args:
        gamma: the camera's encoding gamma (for the linear-light refinement).
        backend: ``"auto"`` (AprilTag 3 when installed, else aruco), ``"apriltag"`` or ``"aruco"``.
        fast_decimate / thorough_decimate: AprilTag's ``quad_decimate`` for the two passes.
        lost_min_tags: without a hint, fewer tags than this from the fast pass trigger a
            full-resolution search of the whole frame.
        roi_budget: the thorough pass's crops round expected tags may cover at most this
            fraction of the frame.
        near_budget: without a hint, the crops round the tags found may cover at most this
            fraction of the frame.
        everywhere: without a hint, search the whole frame at full resolution (still images,
            calibration sheets: where recall matters more than time) instead of round the tags
            found.
        max_hamming: AprilTag detections that needed more bit corrections are dropped.
        min_corr: :func:`verify_codes`'s threshold on the refined quad.
        nthreads: AprilTag's worker threads.
        print_contrast: the tags' paper over ink reflectance (for edges clipped at full scale,
            :func:`~mpar_addon.registration.refine_corners`).
    """

    def __init__(
        self,
        gamma: float = 2.2,
        backend: str = "auto",
        fast_decimate: float = 2.0,
        thorough_decimate: float = 1.0,
        lost_min_tags: int = 4,
        roi_budget: float = 0.25,
        near_budget: float = 0.5,
        everywhere: bool = False,
        max_hamming: int = 1,
        min_corr: float = 0.6,
        nthreads: int = 1,
        print_contrast: float = 17.0,
    ):
        if backend not in ("auto", "apriltag", "aruco"):
            raise ValueError(f"backend must be 'auto', 'apriltag' or 'aruco', got {backend!r}")
        if backend == "auto":
            backend = "apriltag" if apriltag_available() else "aruco"
            if backend == "aruco":
                warnings.warn(
                    "pupil-apriltags is not installed: tags are found by OpenCV's aruco detector, "
                    "which misses small and oblique tags that AprilTag 3 finds",
                    RuntimeWarning,
                    stacklevel=2,
                )
        self.backend = backend
        self.fast_decimate = float(fast_decimate)
        self.thorough_decimate = float(thorough_decimate)
        self.lost_min_tags = int(lost_min_tags)
        self.roi_budget = float(roi_budget)
        self.near_budget = float(near_budget)
        self.everywhere = bool(everywhere)
        self.max_hamming = int(max_hamming)
        self.min_corr = float(min_corr)
        self.lut = linear_lut(gamma)
        self.print_contrast = float(print_contrast)
        self._april = AprilTagBackend(nthreads) if backend == "apriltag" else None
        self._aruco = None
        if backend == "aruco":
            params = cv2.aruco.DetectorParameters()
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
            self._aruco = cv2.aruco.ArucoDetector(aruco_dictionary(), params)
        #: why the last frame gave no tag, when it is something about the frame ("" otherwise)
        self.note = ""
        self.stats = SearchStats()

    def close(self) -> None:
        if self._april is not None:
            self._april.close()

    def linearize(self, gray: np.ndarray) -> np.ndarray:
        return cv2.LUT(gray, self.lut)

    # -- one pass ---------------------------------------------------------------------------------

    def _search(self, img: np.ndarray, thorough: bool, enlarge: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """``ids`` and OpenCV-convention ``corners`` found in ``img`` by one pass.

        ``enlarge`` (thorough pass, AprilTag): the image is enlarged this many times (bicubic)
        before the search, for tags whose cells are 2 px or less across.
        """
        if self._april is not None:
            if enlarge > 1:
                big = cv2.resize(img, None, fx=enlarge, fy=enlarge, interpolation=cv2.INTER_CUBIC)
                ids, corners, ham, _ = self._april.detect(big, 1.0)
                corners = (corners + 0.5) / enlarge - 0.5  # enlarged pixel x' covers (x' + 0.5) / s - 0.5
            else:
                ids, corners, ham, _ = self._april.detect(
                    img, self.thorough_decimate if thorough else self.fast_decimate
                )
            keep = ham <= self.max_hamming
            return ids[keep], corners[keep]
        scale = 2 if thorough else 1
        if scale > 1:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
        corners, ids, _ = self._aruco.detectMarkers(img)
        if ids is None or len(ids) == 0:
            return np.zeros(0, int), np.zeros((0, 4, 2))
        c = np.stack([q.reshape(4, 2) for q in corners]).astype(np.float64)
        # pixel centres: enlarged pixel x' covers original (x' + 0.5) / s - 0.5
        return ids.reshape(-1).astype(int), (c + 0.5) / scale - 0.5

    # -- the cascade --------------------------------------------------------------------------

    def detect(
        self,
        gray: np.ndarray,
        expected: Detections | None = None,
        predict: Callable[[Detections], Detections | None] | None = None,
        printed: Collection[int] | None = None,
    ) -> Detections:
        """Every tag36h11 tag in ``gray`` ``(H, W)`` uint8, corners refined; see the module doc.

        ``expected``: the tags predicted in this frame (ids and ``(M, 4, 2)`` corners, OpenCV
        pixels), e.g. from the last pose; those not found by the fast pass are searched for at
        full resolution around their predicted place.

        ``predict``: a callable that, given the fast pass's tags in this frame, returns the tags
        the layout puts in the frame (or ``None`` when it cannot tell, e.g. fewer than 2 layout
        tags found).  Its answer, made from this very frame, replaces ``expected``: after a
        jump the last pose's places are wrong, this frame's are not.

        ``printed``: the ids of the printed tags (the layout's), whose edges clipped at full
        scale are fitted with ``print_contrast``; others (projected markers) keep the area
        method's edges there.  ``None``: every tag is printed.

        A tag found twice at the same place (by two passes) is reported once; two quads with
        the same id at different places are both reported (the caller's fit decides which one,
        if either, is the layout's tag).
        """
        check_gray(gray)
        h, w = gray.shape
        self.stats = SearchStats()
        self.note = ""
        if max(h, w) > MAX_SIDE_PX:
            raise GeometryError(
                f"frame of {w}x{h} pixels is larger than {MAX_SIDE_PX} on a side: not a camera frame"
            )
        if min(h, w) < MIN_SIDE_PX:
            self.note = f"frame of {w}x{h} pixels is too small to hold a tag"
            return Detections.empty()
        lo, hi = int(gray.min()), int(gray.max())
        if hi - lo < 16:
            level = "black" if hi < 64 else "white" if lo > 191 else "flat"
            self.note = f"frame is uniformly {level} (grey {lo}..{hi}): nothing to detect"
            return Detections.empty()

        if self._april is not None:
            self.stats.noise = noise_sigma(gray)
            self._april.set_min_contrast(int(np.clip(round(NOISE_TO_CONTRAST * self.stats.noise), 12, 60)))
        ids, corners = self._search(gray, thorough=False)
        self.stats.fast = len(ids)
        found = _Found()
        found.add(ids, corners)
        hint = expected
        if predict is not None and len(found):
            here = predict(found.detections())
            if here is not None:
                hint, self.stats.hint = here, "this frame"
        if hint is not None and len(hint):
            self.stats.hint = self.stats.hint or "given"
            self._search_expected(gray, hint, found)
        elif self.everywhere or len(found) < self.lost_min_tags:
            self.stats.full_thorough = True
            found.add(*self._search(gray, thorough=True))
        else:
            self._search_near(gray, found)
        if not len(found):
            self.note = "no tag36h11 tag in the frame"
            return Detections.empty()
        dets = found.detections()
        linear = self.linearize(gray)
        is_printed = True if printed is None else np.array([int(i) in printed for i in dets.ids], bool)
        if hi < 255:
            is_printed = False  # no pixel at full scale: no clipped edge to fit
        refined = refine_corners(linear, dets.corners, clipped=is_printed, print_contrast=self.print_contrast)
        corr = code_correlation(linear, dets.ids, refined)
        # The edge fit assumes white paper round the dark square.  Where something else lies
        # just past the quiet zone (a cube's edge, a frame, a shadow) it can pull an edge
        # outwards, and the refined quad then shows the tag's pattern clearly worse than the
        # detector's own quad: such a tag keeps the detector's corners.
        # A refined corner half a cell or more from the detector's is one of the two measures
        # gone wrong: there the better-correlating quad is kept.
        corr_raw = code_correlation(linear, dets.ids, dets.corners)
        far = (
            np.max(np.linalg.norm(refined - dets.corners, axis=2), axis=1)
            > 0.5 * _sides(dets.corners).max(1) / 8.0
        )
        raw = (corr_raw >= self.min_corr) & ((corr < corr_raw - SLID_OFF_CORR) | (far & (corr < corr_raw)))
        refined[raw] = dets.corners[raw]
        corr = np.where(raw, corr_raw, corr)
        ok = corr >= self.min_corr
        self.stats.unrefined = int(raw.sum())
        self.stats.rejected = int((~ok).sum())
        if not ok.any():
            self.note = f"{len(ok)} quad(s) decoded but none shows its tag's pattern"
        return Detections(dets.ids[ok], refined[ok])

    def _search_expected(self, gray: np.ndarray, expected: Detections, found: _Found) -> None:
        """Full-resolution crops round the expected tags the fast pass did not find."""
        h, w = gray.shape
        quads = np.asarray(expected.corners, np.float64)
        if quads.ndim != 3 or quads.shape[1:] != (4, 2) or len(expected.ids) != len(quads):
            raise ValueError(f"expected corners must have shape (N, 4, 2) with N ids, got {quads.shape}")
        have = found.id_set()
        missing = [
            k for k, i in enumerate(expected.ids) if int(i) not in have and np.all(np.isfinite(quads[k]))
        ]
        self.stats.expected_missing = len(missing)
        if not missing:
            return
        boxes = []
        for k in missing:
            q = quads[k]
            sides = _sides(q[None])[0]
            side = float(np.max(sides))
            grow = 0.6 * side + 8.0  # the quiet zone, the prediction's error, the detector's border
            box = _box(q, grow, w, h)
            if box is not None:
                # AprilTag needs about 2 px per cell; a tag narrower than ENLARGE_BELOW_PX on its
                # short side that the crop does not show is searched in it enlarged 2x.
                enlarge = 2 if self._april is not None and float(np.min(sides)) < ENLARGE_BELOW_PX else 1
                boxes.append((side, box, enlarge))
        # Smallest first: the fast pass misses those most; what the budget leaves out is
        # searched at the next full detection.  Crops are not merged (neighbouring tags' crops
        # overlap, and their union can be most of the frame); a tag found twice is kept once.
        # Only the layout's tags count in a crop: it is searched for them.
        boxes.sort(key=lambda b: b[0])
        budget = self.roi_budget * h * w
        wanted = {int(i) for i in expected.ids}
        n0 = len(found)
        # Every crop at full resolution first, then the enlarged ones with what budget is left:
        # an enlarged crop costs 4 plain ones, and the smallest tags (searched first) are the
        # ones least likely to be read even enlarged.
        for scale in (1, 2):
            for _, (x0, y0, x1, y1), enlarge in boxes:
                if scale > enlarge:
                    continue
                area = (x1 - x0) * (y1 - y0) * scale * scale
                have = found.id_set()
                if area > budget or all(
                    int(expected.ids[k]) in have for k in missing if _inside(quads[k], (x0, y0, x1, y1))
                ):
                    continue  # over budget, or every expected tag in this crop is found
                budget -= area
                self.stats.rois += 1
                ids, corners = self._search(
                    np.ascontiguousarray(gray[y0:y1, x0:x1]), thorough=True, enlarge=scale
                )
                mine = np.array([int(i) in wanted for i in ids], bool)
                found.add(ids[mine], corners[mine] + np.array([x0, y0], np.float64))
        self.stats.roi_found = len(found) - n0

    def _search_near(self, gray: np.ndarray, found: _Found) -> None:
        """Without a hint: full-resolution crops round the tags the fast pass found.

        Tags come in groups (a layout's grid, the faces of a marker cube); those the fast pass
        misses next to the ones it found are smaller or more oblique, and are read at full
        resolution.  Each crop reaches :data:`NEAR_REACH` sides past its tag (a cube's other
        faces, a layout's neighbours); crops are merged where that costs little
        (:data:`MERGE_GAIN`) and cover at most ``near_budget`` of the frame, the smallest tags'
        first.
        """
        h, w = gray.shape
        dets = found.detections()
        sides = _sides(dets.corners).max(axis=1)
        boxes = []
        for q, side in sorted(zip(dets.corners, sides, strict=True), key=lambda t: t[1]):
            box = _box(q, NEAR_REACH * side + 8.0, w, h)
            if box is not None:
                boxes.append(box)
        budget = self.near_budget * h * w
        n0 = len(found)
        for x0, y0, x1, y1 in _merge_boxes(boxes):
            area = (x1 - x0) * (y1 - y0)
            if area > budget:
                continue
            budget -= area
            self.stats.near_rois += 1
            ids, corners = self._search(np.ascontiguousarray(gray[y0:y1, x0:x1]), thorough=True)
            found.add(ids, corners + np.array([x0, y0], np.float64))
        self.stats.roi_found = len(found) - n0


class _Found:
    """The tags a search has found so far: a quad with an id already found at the same place
    (its centre within half a side of the other's) is the same tag found again."""

    def __init__(self):
        self.ids: list[int] = []
        self.corners: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.ids)

    def id_set(self) -> set[int]:
        return set(self.ids)

    def add(self, ids: np.ndarray, corners: np.ndarray) -> None:
        if len(ids) == 0:
            return
        c = np.asarray(corners, np.float64)
        new = np.ones(len(ids), bool)
        if self.ids:  # the same id within half a side of one already found is that tag again
            have = np.array(self.ids)
            centres = np.stack(self.corners).mean(axis=1)  # (M, 2)
            side = _sides(c).max(axis=1)  # (N,)
            dist = np.linalg.norm(c.mean(axis=1)[:, None] - centres[None], axis=2)  # (N, M)
            same = (np.asarray(ids)[:, None] == have[None]) & (dist < 0.5 * side[:, None])
            new = ~same.any(axis=1)
        for i, q in zip(np.asarray(ids)[new], c[new], strict=True):
            self.ids.append(int(i))
            self.corners.append(q)

    def detections(self) -> Detections:
        if not self.ids:
            return Detections.empty()
        return Detections(np.array(self.ids, int), np.stack(self.corners))


def _sides(quads: np.ndarray) -> np.ndarray:
    """The side lengths ``(N, 4)`` px of quads ``(N, 4, 2)`` (side k from corner k to k + 1)."""
    return np.linalg.norm(quads - quads[:, [1, 2, 3, 0]], axis=2)


def _box(quad: np.ndarray, grow: float, w: int, h: int) -> tuple[int, int, int, int] | None:
    """The crop round ``quad`` grown by ``grow`` px, clipped to the frame; ``None`` when too small."""
    x0, y0 = np.floor(quad.min(axis=0) - grow).astype(int)
    x1, y1 = np.ceil(quad.max(axis=0) + grow).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 >= MIN_SIDE_PX and y1 - y0 >= MIN_SIDE_PX:
        return int(x0), int(y0), int(x1), int(y1)
    return None


def _merge_boxes(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Boxes merged into their bounding box wherever that is no larger than the two apart
    (overlapping crops would search their overlap twice), until no such pair is left."""
    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for a in range(len(out)):
            for b in range(a + 1, len(out)):
                p, q = out[a], out[b]
                u = (min(p[0], q[0]), min(p[1], q[1]), max(p[2], q[2]), max(p[3], q[3]))
                if _area(u) <= MERGE_GAIN * (_area(p) + _area(q)):
                    out[a] = u
                    out.pop(b)
                    merged = True
                    break
            if merged:
                break
    return out


def _area(b: tuple[int, int, int, int]) -> int:
    return (b[2] - b[0]) * (b[3] - b[1])


#: Two crops are searched as one when their bounding box is at most this times their areas' sum.
MERGE_GAIN = 1.3
#: Expected tags narrower than this on their short side (px) are searched in crops enlarged 2x.
ENLARGE_BELOW_PX = 40.0
#: Without a hint, the crops round found tags reach this many of the tag's sides out.
NEAR_REACH = 1.5
#: A refined quad whose code correlation is this much below the detector's own quad's slid off
#: its tag (:meth:`CascadeDetector.detect`).
SLID_OFF_CORR = 0.05

#: AprilTag's ``min_white_black_diff`` per grey level of noise (:meth:`AprilTagBackend.set_min_contrast`)
NOISE_TO_CONTRAST = 6.0


def noise_sigma(gray: np.ndarray) -> float:
    """The frame's sensor noise, grey levels: from the differences of horizontal neighbours on
    every 32nd row, edges trimmed (a neighbour difference of pure noise has sigma * sqrt(2))."""
    rows = gray[::32].astype(np.int16)
    d = np.abs(np.diff(rows, axis=1)).astype(np.float32).reshape(-1)
    if d.size == 0:
        return 0.0
    m = float(np.median(d))
    d = d[d <= 3.0 * m + 2.0]
    return float(np.sqrt(np.mean(d * d) / 2.0)) if d.size else 0.0


def _inside(quad: np.ndarray, box: tuple[int, int, int, int]) -> bool:
    x0, y0, x1, y1 = box
    return bool(np.all((quad[:, 0] >= x0) & (quad[:, 0] < x1) & (quad[:, 1] >= y0) & (quad[:, 1] < y1)))


__all__ = [
    "AprilTagBackend",
    "CascadeDetector",
    "SearchStats",
    "noise_sigma",
    "apriltag_available",
    "MIN_SIDE_PX",
    "MAX_SIDE_PX",
]
