"""The real photographs of tag36h11 tags in ``tests/data/apriltag_photos`` (see its README):
loading them, and scoring a detector's tags against the reference detector's list."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mpar_addon.registration import Detections

PHOTO_DIR = Path(__file__).resolve().parent / "data" / "apriltag_photos"
#: A reference tag is found when a reported tag with its id has every corner this close to it.
MATCH_PX = 2.0
# AprilTag's corner k is OpenCV's corner _FROM_APRILTAG[k] (as in mpar_addon.tag_detect).
_FROM_APRILTAG = np.array([1, 0, 3, 2])


@dataclass
class Photo:
    name: str
    gray: np.ndarray  #: (H, W) uint8
    ids: np.ndarray  #: (N,) the reference tags' ids
    corners: np.ndarray  #: (N, 4, 2) their corners, OpenCV pixels and corner order


def load_photos() -> list[Photo]:
    """Every photograph with its reference list, by name."""
    out = []
    for jpg in sorted(PHOTO_DIR.glob("*.jpg")):
        gray = cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise OSError(f"{jpg}: not a readable image")
        ids, corners = [], []
        for line in jpg.with_suffix(".txt").read_text().splitlines():
            nums = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", line)]
            if not nums:
                continue
            if len(nums) != 9:
                raise ValueError(f"{jpg.with_suffix('.txt')}: a line with {len(nums)} numbers, not 9")
            ids.append(int(nums[0]))
            corners.append((np.array(nums[1:]).reshape(4, 2) - 0.5)[_FROM_APRILTAG])
        out.append(Photo(jpg.stem, gray, np.array(ids, int), np.array(corners)))
    return out


def score(photo: Photo, dets: Detections) -> tuple[np.ndarray, np.ndarray, int]:
    """Which reference tags ``dets`` found ``(N,)`` bool, the worst corner distance of each
    match ``(N,)`` px (NaN where not found), and how many reported tags match none.

    Every tag in these photographs has id 0, so matching is by place: each reported tag is
    given to the nearest unmatched reference tag with its id.
    """
    n = len(photo.ids)
    found = np.zeros(n, bool)
    dist = np.full(n, np.nan)
    unmatched = 0
    for i, c in zip(dets.ids, dets.corners, strict=True):
        d = np.max(np.linalg.norm(photo.corners - c[None], axis=2), axis=1)
        d[(photo.ids != int(i)) | found] = np.inf
        k = int(np.argmin(d))
        if d[k] <= MATCH_PX:
            found[k], dist[k] = True, d[k]
        else:
            unmatched += 1
    return found, dist, unmatched
