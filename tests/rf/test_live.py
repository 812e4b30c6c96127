"""Tests of mpar_addon.rf.live: the scan path on the real projection session and simulated rig.

The module fixture runs one closed-loop sweep (each camera frame rendered with the previous
projector frame and the scanner at its place, lit by it) through a real ProjectionSession and
ScanPipeline; a hand covers the scanner's tag for a few frames.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.geometry import apply_homography
from mpar_addon.overlay import Raster
from mpar_addon.registration import Detections
from mpar_addon.rf.detections import polyline_distance, sample_segment
from mpar_addon.rf.live import ScannerTagTracker, _extrapolate, make_simulated, run_simulated
from mpar_addon.rf.sensor import ScannerSpec, tag_corners_on_wall
from mpar_addon.rf.sim_scanner import wall3d_from_sensor3d_rigid
from mpar_addon.rf.sim_sweep import LiveSweepSource, render_scanner_on_rig
from mpar_addon.rig import invert_rigid, plane_homography, rigid

RECT = (1550.0, 950.0, 1850.0, 1200.0)  # over the water and the heating pipe
COVERED = tuple(range(46, 51))
N = 90


def _tag_zone_px(source, k: int, grow: float = 1.25) -> np.ndarray:
    """Projector px of the scanner's tag (with its white margin, grown a little) at frame k."""
    spec = source.spec
    truth = source.sim.truth(source.poses[k])
    wall3d_from_back3d = wall3d_from_sensor3d_rigid(source.sweep.wall_from_sensor[k]) @ rigid(
        np.eye(3), [0.0, 0.0, spec.thickness_mm]
    )
    projector_from_back = plane_homography(
        source.rig.projector, invert_rigid(truth.wall3d_from_projector3d) @ wall3d_from_back3d
    )
    h = grow * spec.tag_size_mm * 10 / 16  # half the tag + one cell margin, grown
    quad = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
    return apply_homography(projector_from_back, quad)


@pytest.fixture(scope="module")
def live_run():
    live, source = make_simulated(
        N,
        3,
        sim_options={"supersample": 2},
        covered_frames=COVERED,
        source_kw={"sweep_rect": RECT, "pass_spacing_mm": 80.0},
        map_rect_mm=(1400.0, 800.0, 2000.0, 1350.0),
    )
    records = []

    def on_step(st, src):
        k = src.index
        rec = {
            "k": k,
            "scan": st.scan,
            "how": st.tag_how,
            "state": st.diag.state,
            "acc_sum": float(live.pipeline.map.accumulators[..., 1].sum()),
            "n_fused": live.pipeline.n_fused,
        }
        if k + 1 < N:
            # projector frame k is what the camera sees at frame k + 1, with the scanner there
            quad = _tag_zone_px(src, k + 1)
            pf = st.projector_frame
            import cv2

            mask = np.zeros(pf.shape[:2], np.uint8)
            cv2.fillPoly(mask, [np.round(quad).astype(np.int32).reshape(-1, 1, 2)], 255)
            ring = cv2.dilate(mask, np.ones((301, 301), np.uint8)) & ~cv2.dilate(
                mask, np.ones((201, 201), np.uint8)
            )
            rec["inside_max"] = int(pf[mask > 0].max()) if mask.any() else -1
            rec["ring_lit"] = float((pf[ring > 0].max(axis=1) > 30).mean()) if ring.any() else 0.0
        records.append(rec)

    steps = run_simulated(live, source, on_step)
    return live, source, steps, records


def test_live_sweep_detects_the_pipes(live_run):
    live, source, steps, records = live_run
    p = live.pipeline
    fused = [r for r in records if r["scan"].fused]
    assert len(fused) >= N - len(COVERED) - 8, dict(p.skipped)
    # the tag was mostly tracked between the session's full detections, not searched for
    assert live.tracker.counts["tracked"] >= 0.5 * len(fused), live.tracker.counts
    # placements match the truth
    errs = [
        np.linalg.norm(
            r["scan"].geometry.wall_from_sensor[:2, 2] - source.sweep.wall_from_sensor[r["k"]][:2, 2]
        )
        for r in fused
    ]
    assert np.median(errs) < 1.0 and max(errs) < 5.0
    lines = [d for d in p.detections() if d.kind == "line"]
    truth = source.pipes[:2]  # the drain pipe lies outside RECT
    for pipe in truth:
        best = min(polyline_distance(sample_segment(d.points_mm), pipe.centreline_2d()).mean() for d in lines)
        assert best < 5.0, pipe.name
    for d in lines:  # nothing false
        assert (
            min(polyline_distance(sample_segment(d.points_mm), q.centreline_2d()).mean() for q in truth)
            < 15.0
        )
    # the live overlay: map, detections, comparison with the design, next to the design content
    ov = live.session.overlay
    layers = {getattr(x, "layer", "") for x in ov.primitives}
    assert {"design", "rf_map", "rf_detections", "rf_design"} <= layers
    assert any(isinstance(x, Raster) for x in ov.primitives)
    statuses = {c.status for c in p.comparisons()}
    assert "agrees" in statuses and "offset" in statuses  # heating is built 45 mm off its design


def test_projector_frame_is_dark_over_the_scanner(live_run):
    live, source, steps, records = live_run
    # projector frame k is drawn with the dark region from frame k's own placement (the scan
    # stage runs inside the session step, before it draws): check every frame placed at k
    fused = {r["k"] for r in records if r["scan"].fused}
    checked = [r for r in records if "inside_max" in r and r["k"] in fused and r["k"] >= 5]
    assert len(checked) > 40
    assert max(r["inside_max"] for r in checked) <= 8, [
        (r["k"], r["inside_max"]) for r in checked if r["inside_max"] > 8
    ]
    # ...while content is drawn around it (so the check is not passed by an empty frame)
    assert np.mean([r["ring_lit"] > 0.02 for r in checked]) > 0.3


def test_frames_with_the_tag_covered_are_skipped(live_run):
    live, source, steps, records = live_run
    by_k = {r["k"]: r for r in records}
    for k in COVERED:
        r = by_k[k]
        assert r["scan"].status == "skipped" and r["scan"].reason_code == "tag_not_visible", (
            k,
            r["scan"].reason,
        )
        assert r["how"] == ""
        # nothing was fused: the map and the count did not move
        assert r["acc_sum"] == by_k[k - 1]["acc_sum"] and r["n_fused"] == by_k[k - 1]["n_fused"]
    # and the scan picks up again afterwards
    assert any(by_k[k]["scan"].fused for k in range(COVERED[-1] + 1, COVERED[-1] + 6))


def test_extrapolate_constant_velocity():
    def m(x, y, a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, x], [s, c, y], [0, 0, 1.0]])

    hist = [(0.1 * i, m(10 + 3 * i, 5 - i, 0.01 * i)) for i in range(5)]
    out = _extrapolate(hist, 0.6)
    np.testing.assert_allclose(out, m(28.0, -1.0, 0.06), atol=1e-9)
    np.testing.assert_allclose(_extrapolate(hist[:1], 5.0), hist[0][1])


def _one_frame(source_kw=None, covered=False):
    src = LiveSweepSource(
        n_frames=4, seed=1, sim_options={"supersample": 2, "noise_sigma": 1.0}, **(source_kw or {})
    )
    pose = src.poses[0]
    truth = src.sim.truth(pose)
    img = src.sim.render(pose)
    wfs = src.sweep.wall_from_sensor[0]
    img = render_scanner_on_rig(
        img, src.sim, truth, wfs, src.spec, None, np.random.default_rng(0), cover_tag=covered
    )
    return src, truth, img, wfs


def _session_view(src, truth, img):
    from mpar_addon.session import to_gray

    gray = to_gray(img)
    import cv2

    from mpar_addon.registration import linear_lut

    return gray, cv2.LUT(gray, linear_lut(2.2))


def test_tracker_tracks_and_refuses_what_is_not_the_tag():
    src, truth, img, wfs = _one_frame()
    gray, lin = _session_view(src, truth, img)
    tr = ScannerTagTracker(src.spec, src.rig.camera)
    # the true corners on the tag plane
    from mpar_addon.rf.sensor import camera_from_tag_plane

    h = camera_from_tag_plane(src.rig.camera, invert_rigid(truth.wall3d_from_camera3d), src.spec.thickness_mm)
    true_c = apply_homography(h, tag_corners_on_wall(src.spec, wfs))
    # placed 13 mm off at the last two frames (~4 px, beyond the edge refinement's reach): the
    # pattern alignment and the refinement fix it
    off = wfs.copy()
    off[:2, 2] += [10.0, -8.0]
    tr.confirm(-2 / 30, off)
    tr.confirm(-1 / 30, off)
    c = tr.find(0.0, gray, lin, Detections.empty(), truth.camera_from_wall)
    assert tr.how == "tracked" and c is not None
    assert np.abs(c - true_c).max() < 0.5  # as good as aruco + the same refinement here (0.32)
    # the same prediction on a frame where a hand covers the tag: not confirmed, nothing returned
    src2, truth2, img2, _ = _one_frame(covered=True)
    gray2, lin2 = _session_view(src2, truth2, img2)
    tr2 = ScannerTagTracker(src.spec, src.rig.camera)
    tr2.confirm(-2 / 30, off)
    tr2.confirm(-1 / 30, off)
    assert tr2.find(0.0, gray2, lin2, Detections.empty(), truth2.camera_from_wall) is None and tr2.how == ""
    # a scanner with another tag id: the tracker for 530 does not take it
    other = ScannerSpec(tag_id=531)
    src3, truth3, img3, _ = _one_frame({"spec": other})
    gray3, lin3 = _session_view(src3, truth3, img3)
    tr3 = ScannerTagTracker(src.spec, src.rig.camera)
    tr3.confirm(-2 / 30, off)
    tr3.confirm(-1 / 30, off)
    assert tr3.find(0.0, gray3, lin3, Detections.empty(), truth3.camera_from_wall) is None
    # the session's full detection wins when it has the tag
    dets = Detections(np.array([3, 530]), np.stack([true_c + 50, true_c]))
    np.testing.assert_allclose(tr.find(0.0, gray, lin, dets, truth.camera_from_wall), true_c)
    assert tr.how == "detected"


def test_live_scan_refuses_bad_setups():
    from mpar_addon.rf.live import LiveScan
    from mpar_addon.rf.pipeline import ScanPipeline
    from mpar_addon.rig import RigModel
    from mpar_addon.session import ProjectionSession
    from mpar_addon.sim.rig import default_layout

    rig = RigModel.default()
    layout = default_layout()
    pipeline = ScanPipeline(rig.camera, ScannerSpec(), layout)
    with pytest.raises(ConfigError, match="intrinsics"):
        LiveScan(ProjectionSession(layout, rig.projector.size, None), pipeline)
    with pytest.raises(ConfigError, match="Intrinsics"):
        ScannerTagTracker(ScannerSpec(), None)
    with pytest.raises(ConfigError):
        LiveSweepSource(n_frames=1)


def test_run_projection_scan_sim_through_a_sink(tmp_path, monkeypatch, capsys, root):
    import run_projection

    monkeypatch.chdir(tmp_path)
    rc = run_projection.main(
        ["run_projection.py", "--scan", "sim", "--frames", "24", "--sink", "frames", "--no-progress"]
    )
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "scanner tag:" in out and "scan path per fused frame" in out and "frames fused" in out
    assert len(list((tmp_path / "frames").glob("frame_*.png"))) == 24
    for name in ("scan.rfmap.npz", "fused_map.png", "detections.json", "detections.csv"):
        assert (tmp_path / "out" / "scan" / name).is_file()
    # the default design's disagreements as BCF, one topic per disagreement the summary names
    from bcf.v2.bcfxml import BcfXml

    n = int(out.split("scan versus design: ")[1].split()[0])
    with BcfXml.load(tmp_path / "out" / "scan" / "disagreements.bcf") as bcf:
        assert len(bcf.topics) == n
        assert all(t.topic.labels[0] in ("missing", "offset", "unexpected") for t in bcf.topics.values())


def test_run_projection_scan_recording(tmp_path, monkeypatch, capsys):
    import run_projection
    from mpar_addon.rf.sim_sweep import simulate_recording

    rec = simulate_recording(tmp_path / "rec", n_frames=12, seed=2, sweep_rect=RECT)
    monkeypatch.chdir(tmp_path)
    assert run_projection.main(["run_projection.py", "--scan", str(rec)]) == 0
    assert "frames fused" in capsys.readouterr().out
    assert (tmp_path / "out" / "scan" / "detections.json").is_file()
    assert run_projection.main(["run_projection.py", "--scan", str(tmp_path / "nothing")]) == 2


def test_run_projection_scan_refuses_an_output_folder_it_cannot_make_before_scanning(tmp_path):
    """``out`` is a file: the scan's output folder ``out/scan`` cannot be made.  One line, exit 2,
    and the sweep is not run only for its results to be lost (nothing is printed of it)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    (tmp_path / "out").write_text("a file, not a folder\n")
    r = subprocess.run(
        [
            sys.executable,
            str(root / "run_projection.py"),
            "--scan",
            "sim",
            "--frames",
            "10",
            "--sink",
            "null",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "scan output folder out/scan cannot be made: out is a file" in lines[0], (
        r.stderr
    )
    assert "Traceback" not in r.stderr and "frames:" not in r.stdout
    assert (tmp_path / "out").read_text() == "a file, not a folder\n"
