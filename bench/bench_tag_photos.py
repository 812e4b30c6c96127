"""Benchmark of the full tag search on real photographs: AprilTag 3's own test photographs.

Three outdoor photographs (800x533) of sunlit tag36h11 marker cubes, 47 tags 17-60 px across
the diagonal, many faces oblique, with the list of tags AprilTag 3's reference detector finds
(``tests/data/apriltag_photos``, see its README for sources and licences).  A listed tag counts
as found when a reported tag with its id has every corner within 2 px of the listed corners
(the list's corners are the reference detector's, not the truth: MPAR's refined corners and
the list's differ by 0.5-1 px on these small tags).  Detectors on the same photographs:

* AprilTag 3 (pupil-apriltags) alone, at full resolution (``quad_decimate`` 1) and at half
  (2), with its edge refinement: the reference.
* aruco: OpenCV's aruco detector with MPAR's edge refinement (:class:`TagDetector`).
* cascade: :class:`mpar_addon.tag_detect.CascadeDetector` with nothing known (the fast pass,
  then full-resolution crops round the tags it found).
* cascade, everywhere: the same with the whole frame searched at full resolution
  (``everywhere=True``, for still images).

Times are medians over ``--repeats`` interleaved runs, with a 1920x1080x3 warpPerspective in
the same runs as the reference.

    python bench/bench_tag_photos.py
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see mpar_addon/__init__.py
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mpar_addon.registration import Detections, TagDetector  # noqa: E402
from mpar_addon.tag_detect import AprilTagBackend, CascadeDetector  # noqa: E402
from tests.tag_photos import MATCH_PX, load_photos, score  # noqa: E402


class _Plain:
    """AprilTag 3 alone (its own corners), at one decimation."""

    def __init__(self, decimate: float):
        self.backend = AprilTagBackend()
        self.decimate = decimate

    def detect(self, gray: np.ndarray) -> Detections:
        ids, corners, _, _ = self.backend.detect(gray, self.decimate)
        return Detections(ids, corners)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=20, help="timed runs per photograph and detector")
    args = ap.parse_args()
    print(f"command: python bench/bench_tag_photos.py --repeats {args.repeats}")
    photos = load_photos()
    total = sum(len(p.ids) for p in photos)
    detectors = {
        "AprilTag 3 alone, decimate 1": _Plain(1.0),
        "AprilTag 3 alone, decimate 2": _Plain(2.0),
        "aruco + edge refinement": TagDetector(refine="edges"),
        "cascade (no hint)": CascadeDetector(backend="apriltag"),
        "cascade, everywhere": CascadeDetector(backend="apriltag", everywhere=True),
    }
    big = np.full((1080, 1920, 3), 128, np.uint8)
    h = np.array([[1.01, 0.02, 3.0], [0.01, 0.99, 2.0], [1e-6, 2e-6, 1.0]])
    times: dict[str, list[float]] = {k: [] for k in [*detectors, "warp"]}
    res = {}
    for name, det in detectors.items():
        found, dist, extra = 0, [], 0
        per_photo = []
        for p in photos:
            f, d, u = score(p, det.detect(p.gray))
            found += int(f.sum())
            dist += list(d[f])
            extra += u
            per_photo.append(f"{int(f.sum())}/{len(p.ids)}")
        res[name] = (found, np.array(dist), extra, per_photo)
    for _ in range(args.repeats):  # interleaved, so that the machine's load hits all alike
        for p in photos:
            for name, det in detectors.items():
                t0 = time.perf_counter()
                det.detect(p.gray)
                times[name].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            cv2.warpPerspective(big, h, (1920, 1080))
            times["warp"].append(time.perf_counter() - t0)
    warp = float(np.median(times["warp"])) * 1e3
    print(f"\n{total} listed tags in {len(photos)} photographs; found = every corner within {MATCH_PX} px")
    print(f"reference: 1920x1080x3 warpPerspective {warp:.2f} ms (median)\n")
    print(
        f"  {'detector':30s} {'found':>9s}  {'per photo':18s} {'unlisted':>8s}  {'corner distance':>22s}  time"
    )
    for name, (found, dist, extra, per_photo) in res.items():
        t = float(np.median(times[name])) * 1e3
        q = np.percentile(dist, [50, 90]) if len(dist) else (np.nan, np.nan)
        print(
            f"  {name:30s} {found:3d} / {total}  {' '.join(per_photo):18s} {extra:8d}  "
            f"median {q[0]:.2f}, p90 {q[1]:.2f} px  {t:6.2f} ms = {t / warp:.2f} x warp"
        )


if __name__ == "__main__":
    main()
