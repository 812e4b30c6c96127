"""The worker's command line: argument handling (plain Python and after Blender's `--`), bad input."""

import json
import os
import subprocess
import sys
import time

import pytest

import run_projection

PY = sys.executable


def run(root, *args, timeout=300):
    return subprocess.run(
        [PY, str(root / "run_projection.py"), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=root,
    )


def test_script_argv_after_double_dash():
    assert run_projection.script_argv(
        ["blender", "-b", "x.blend", "--python", "run_projection.py", "--", "--sink", "null"]
    ) == ["--sink", "null"]
    assert run_projection.script_argv(["run_projection.py", "--frames", "3"]) == ["--frames", "3"]
    assert run_projection.script_argv(["/opt/blender/blender", "-b", "--python", "run_projection.py"]) == []


def test_sim_run_writes_frames_and_a_summary(root, tmp_path):
    out = tmp_path / "frames"
    summary = tmp_path / "summary.json"
    r = run(root, "--frames", "6", "--sink", str(out), "--summary-json", str(summary), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "registration error on the wall" in r.stdout and "frames/s" in r.stdout
    s = json.loads(summary.read_text())
    assert s["frames"] == 6 and s["states"]["fresh"] >= 4
    assert s["registration_error_mm"]["rms_mm"] < 1.0
    assert s["camera_frames_dropped"] == 0 and 0 <= s["capture_wait_ms_median"] < s["session_step_ms_median"]
    assert "capture -> push: the session step + " in r.stdout
    assert len(list(out.glob("frame_*.png"))) == 6
    assert not list(out.glob(".*tmp*"))


def test_main_in_process_with_eye_and_null_sink(root, capsys):
    code = run_projection.main(
        ["run_projection.py", "--frames", "3", "--sink", "null", "--no-progress", "--eye", "1800,1600,1500"]
    )
    assert code == 0
    assert "frames: 3" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, msg",
    [
        (["missing_scene.json"], "scene file not found"),
        (["missing.blend"], "Blender file not found"),
        (["--source", "nosuchthing"], "unknown source"),
        (["--frames", "0"], "--frames must be positive"),
        (["--eye", "1,2"], "--eye"),
        (["--observer", "nobody"], "--observer"),
        (["--seed", "-1"], "--seed must be 0..4.29497e+09, got -1"),
        (["--frames", "99999999999"], "the simulated rig runs at most 1000000 frames"),
        (["--latency-ms", "0"], "--latency-ms must be in (0, 1000]"),
        (["--latency-ms", "1000.5"], "--latency-ms must be in (0, 1000]"),
        (["--latency-ms", "nan"], "--latency-ms"),
        (["--motion", "bogus:x"], "unknown motion source 'bogus:x'"),
        (["--motion", "udp://127.0.0.1:0"], "expected udp://HOST:PORT with a port 1-65535"),
        (["--motion", "sim"], "--motion sim needs a timed simulated rig"),
        (["--measure-latency", "--latency-ms", "50"], "--measure-latency measures the loop's latency"),
        (["--source", "sim:handheld:-3"], "the simulated latency must be 0..1000 ms"),
    ],
)
def test_bad_input_one_line_nonzero(root, args, msg):
    r = run(root, *args, "--sink", "null", "--no-progress")
    assert r.returncode == 2
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and msg in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_malformed_scene_and_empty_folder_source(root, tmp_path):
    bad = tmp_path / "scene.json"
    bad.write_text('{"mpar_scene": 1, "layout": {"tags": "no"}}')
    r = run(root, str(bad), "--sink", "null")
    assert r.returncode == 2 and "tags" in r.stderr and "Traceback" not in r.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    r = run(root, "samples/pipes_scene.json", "--source", str(empty), "--sink", "null")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_folder_source_of_recorded_frames(root, tmp_path):
    # Record 4 simulated camera frames, then run the worker on the folder as a user would.
    import cv2

    from mpar_addon.sim.rig import SimSource

    src = SimSource(frames=4, seed=2)
    from mpar_addon.projector_markers import MarkerTiles

    src.observe_output(MarkerTiles((1920, 1080)).template.copy())
    cams = tmp_path / "cams"
    cams.mkdir()
    for k, (img, _t) in enumerate(src):
        cv2.imwrite(str(cams / f"cam_{k:03d}.png"), img)
    r = run(root, "samples/pipes_scene.json", "--source", str(cams), "--sink", "null", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "frames: 4" in r.stdout


def test_every_option_reaches_the_settings(tmp_path):
    """The parser's option names are the keys the core's resolve_settings reads."""
    from mpar_addon.worker.site_config import resolve_settings

    site = tmp_path / "site.json"
    site.write_text('{"http": {"mode": "mjpeg"}}')
    args = run_projection.build_parser().parse_args(
        ["x.json", "--config", str(site), "--source", "3", "--sink", "null", "--frames", "7"]
        + ["--seed", "5", "--eye", "1,2,3", "--observer", "eye", "--http-mode", "vector", "--allow-remote"]
        + ["--hold-s", "0.5", "--status-interval", "2", "--summary-json", "s.json", "--log-level", "INFO"]
        + ["--latency-ms", "67", "--motion", "udp://127.0.0.1:5005", "--measure-latency"]
    )
    s = resolve_settings(args)
    assert (s.scene, s.source, s.sink, s.frames, s.seed, s.eye, s.observer) == (
        "x.json",
        "3",
        "null",
        7,
        5,
        [1.0, 2.0, 3.0],
        "eye",
    )
    assert (s.hold_s, s.status_interval_s, s.summary_json, s.log_level) == (0.5, 2.0, "s.json", "INFO")
    assert (s.latency_ms, s.motion, s.measure_latency) == (67.0, "udp://127.0.0.1:5005", True)
    assert s.sink_options == {"mode": "vector", "allow_remote": True}  # the command line wins
    assert (
        resolve_settings(run_projection.build_parser().parse_args(["--no-progress"])).status_interval_s == 0
    )


def test_http_mode_choices_are_the_sinks_modes():
    from mpar_addon.io.http import MODES

    parser = run_projection.build_parser()
    (action,) = [a for a in parser._actions if a.dest == "http_mode"]
    assert tuple(action.choices) == tuple(MODES) == ("vector", "mjpeg")
    with pytest.raises(SystemExit):
        parser.parse_args(["--http-mode", "h264"])


# -- arguments on both sides of `--`, output folders, frames that could not be written ----------
def test_plain_python_keeps_the_arguments_before_double_dash():
    assert run_projection.script_argv(["run_projection.py", "s.json", "--", "--frames", "2"]) == [
        "s.json",
        "--frames",
        "2",
    ]
    assert run_projection.script_argv(["blender.exe", "-b", "--python", "r.py", "--", "--frames", "2"]) == [
        "--frames",
        "2",
    ]


def test_nonexistent_scene_before_double_dash_is_not_ignored(root):
    r = run(root, "/nonexistent.json", "--", "--frames", "2")
    assert r.returncode == 2, r.stdout
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "scene file not found: /nonexistent.json" in lines[0], r.stderr
    assert "frames:" not in r.stdout  # the demo did not run


def test_a_folder_holding_another_run_gets_a_new_run_folder(root, tmp_path):
    out = tmp_path / "frames"
    first = run(root, "--frames", "3", "--sink", str(out), "--no-progress")
    assert first.returncode == 0, first.stderr
    before = sorted(p.name for p in out.iterdir())
    second = run(root, "--frames", "2", "--sink", str(out), "--no-progress")
    assert second.returncode == 0, second.stderr
    assert sorted(p.name for p in out.iterdir()) == before  # the first run is untouched
    new = tmp_path / "frames-2"
    assert (
        len(list(new.glob("frame_*.png"))) == 2 and len((new / "frames.jsonl").read_text().splitlines()) == 2
    )
    assert f"frames written to {new}/: 2 of 2" in second.stdout


def test_frames_that_cannot_be_written_are_counted_and_the_exit_status_says_so(root, tmp_path):
    out = tmp_path / "frames"
    proc = subprocess.Popen(
        [PY, str(root / "run_projection.py"), "--frames", "60", "--sink", str(out), "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=root,
    )
    try:
        deadline = time.monotonic() + 120
        while len(list(out.glob("frame_*.png"))) < 3 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        # Mid-run the folder becomes a regular file: every later write really fails (ENOTDIR /
        # EEXIST from the kernel), as a lost disk would.
        out.rename(tmp_path / "moved")
        out.write_text("not a folder")
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        proc.kill()
    written = len(list((tmp_path / "moved").glob("frame_*.png")))
    assert proc.returncode == 3, stderr
    assert "Traceback" not in stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("run_projection: error: folder sink: ") and "could not be written to" in last
    lost = int(last.split("folder sink: ")[1].split(" of ")[0])
    assert lost >= 1 and written + lost <= 60
    assert f"{lost} could not be written" in stdout


def test_window_sink_without_a_display_fails_in_one_line(root):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER")}
    r = subprocess.run(
        [PY, str(root / "run_projection.py"), "--sink", "window", "--frames", "2", "--no-progress"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=root,
        env=env,
    )
    assert r.returncode == 2
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "window sink: no display available" in lines[0], r.stderr


def test_a_timed_simulated_rig_reports_motion_to_photon_error_and_its_latency(root, tmp_path):
    """``--source sim:handheld:67``: the projector shows each frame 67 ms after its camera frame;
    the session measures that latency itself and the summary gives the error when shown."""
    out = tmp_path / "summary.json"
    r = run(root, "--source", "sim:handheld:67", "--frames", "75", "--sink", "null", "--no-progress",
            "--summary-json", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "motion-to-photon error" in r.stdout and "display latency" in r.stdout
    s = json.loads(out.read_text())
    assert s["display_latency"]["source"] == "measured"
    assert abs(s["display_latency"]["ms"] - 67.0) <= 4.0
    e = s["motion_to_photon_error_mm"]
    assert e["n"] > 0 and e["rms_mm"] < 30.0  # not predicted before the latency is known, then predicted


@pytest.mark.slow
def test_the_simulated_imu_is_aligned_and_fused_and_the_summary_says_so(root, tmp_path):
    """``--motion sim``: the simulator's IMU (clock 12 ms off the camera's) is aligned online and
    then gives the predictor's rotations; the summary reports the state, the counts and the
    estimated clock offset, so an operator sees whether the sensor helped at all."""
    out = tmp_path / "summary.json"
    r = run(root, "--source", "sim:handheld:67", "--motion", "sim", "--frames", "300", "--sink", "null",
            "--no-progress", "--summary-json", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    m = json.loads(out.read_text())["motion_sensor"]
    assert m["spec"] == "sim" and m["state"] == "fused", m
    assert m["counts"]["fused"] > 50 and m["counts"].get("aligning", 0) > 0, m
    assert abs(m["time_offset_ms"] - 12.0) < 3.0, m
    assert "motion sensor (sim): fused" in r.stdout and "aligned (clock offset" in r.stdout


def test_a_fixed_latency_is_used_as_given(root, tmp_path):
    out = tmp_path / "summary.json"
    r = run(root, "--source", "sim:robot:50", "--latency-ms", "50", "--frames", "30", "--sink", "null",
            "--no-progress", "--summary-json", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    s = json.loads(out.read_text())
    assert s["display_latency"] == {"ms": 50.0, "source": "fixed"}


@pytest.mark.slow
def test_the_site_set_up_mode_prints_the_measured_latency(root):
    r = run(root, "--source", "sim:still:80", "--sink", "null", "--measure-latency", "--no-progress")
    assert r.returncode == 0, r.stderr
    line = r.stdout.strip().splitlines()[-1]
    assert line.startswith("camera-to-light latency: ")
    assert abs(float(line.split()[2]) - 80.0) <= 4.0, line


def test_a_scene_of_several_surfaces_runs_the_calibrated_projector_on_the_corner(root, tmp_path):
    """``samples/corner_scene.json``: two walls at 90 degrees, tags on both; the worker draws
    each wall's content through the calibrated projector (no markers) and the simulator's truth
    on the main wall holds to well under a millimetre."""
    out = tmp_path / "summary.json"
    r = run(root, str(root / "samples" / "corner_scene.json"), "--frames", "6", "--sink", "null",
            "--no-progress", "--summary-json", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    s = json.loads(out.read_text())
    assert s["states"]["fresh"] >= 5, s["states"]
    e = s["registration_error_mm"]
    assert e["n"] > 0 and e["rms_mm"] < 0.5 and e["max_mm"] < 2.0, e


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--eye", "1500,1200,1600"], "--observer/--eye (observer-dependent content) is not available with a scene of several surfaces"),
        (["--motion", "sim"], "--motion (motion sensor fusion) is not available with a scene of several surfaces"),
        (["--source", "sim:handheld"], "--source sim:handheld (the timed single-wall simulator; use --source sim) is not available"),
    ],
)  # fmt: skip
def test_what_only_the_single_wall_session_does_is_refused_with_surfaces(root, extra, words):
    r = run(
        root,
        str(root / "samples" / "corner_scene.json"),
        "--frames",
        "2",
        "--sink",
        "null",
        "--no-progress",
        *extra,
    )
    assert r.returncode == 2
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in r.stderr, r.stderr


def _corner_variant(root, tmp_path, change) -> str:
    scene = json.loads((root / "samples" / "corner_scene.json").read_text())
    change(scene)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))
    return str(path)


def test_a_surface_without_usable_geometry_is_one_warning_and_the_run_goes_on(root, tmp_path):
    """An IFC-named surface the scene cannot place (no wall frame in it): one warning line,
    nothing drawn there, and the simulated rig does not show it either."""
    scene = _corner_variant(
        root,
        tmp_path,
        lambda s: s["surfaces"].append({"name": "ceiling", "ifc_global_id": "1xS3BCk291UvhgP2dvNMKI"}),
    )
    r = run(root, scene, "--frames", "3", "--sink", "null", "--no-progress")
    assert r.returncode == 0, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "surface 'ceiling'" in lines[0] and "nothing drawn there" in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_a_corner_scene_refuses_a_calibration_for_another_projector_resolution(root, tmp_path):
    """The scene's projector is 1280x720, its projector calibration was made at 1920x1080: one
    line naming both, exit 2 (never frames of the wrong size)."""
    src = json.loads((root / "samples" / "corner_scene.json").read_text())
    cal = {"projector": dict(src["rig"]["projector"]), "projector_from_camera3d": src["rig"]["projector_from_camera3d"],
           "camera": dict(src["rig"]["camera"])}  # fmt: skip

    def small_projector(s):
        s["projector"] = {"width": 1280, "height": 720}
        s["rig"]["projector"] = {
            "fx": 1536,
            "fy": 1536,
            "cx": 639.5,
            "cy": 611.5,
            "width": 1280,
            "height": 720,
        }
        s["rig"]["projector_calibration"] = cal

    scene = _corner_variant(root, tmp_path, small_projector)
    r = run(root, scene, "--frames", "2", "--sink", "null", "--no-progress")
    assert r.returncode == 2
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "the projector calibration is for a 1920x1080 projector, this one is 1280x720" in lines[0]


def test_the_views_a_run_collected_for_the_projector_calibration_are_written_for_the_calibrate_cli(
    root, tmp_path
):
    """``--calibration-views FILE`` with ``session.self_calibrate``: the views are written (the
    file ``python -m mpar_addon.calibrate projector --views`` reads); a scene that does not
    self-calibrate is refused before the run, in one line."""
    from mpar_addon.selfcal import load_views

    scene = json.loads((root / "samples" / "demo_scene.json").read_text())
    scene.setdefault("session", {})["self_calibrate"] = True
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    for name in ("demo_wall.ifc", "demo_layout.json", "pipes_overlay.json"):
        if (root / "samples" / name).exists():
            (tmp_path / name).write_bytes((root / "samples" / name).read_bytes())
    views = tmp_path / "views.json"
    r = run(root, str(tmp_path / "scene.json"), "--frames", "20", "--sink", "null", "--no-progress",
            "--calibration-views", str(views))  # fmt: skip
    assert r.returncode == 0, r.stderr
    got, camera, size = load_views(views)
    assert len(got) >= 1 and size == tuple(scene["projector"].values()) and camera.size == (1280, 720)
    assert f"written to {views}" in r.stdout

    r = run(
        root,
        "--frames",
        "2",
        "--sink",
        "null",
        "--no-progress",
        "--calibration-views",
        str(tmp_path / "no.json"),
    )
    assert r.returncode == 2 and not (tmp_path / "no.json").exists()
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert (
        len(lines) == 1
        and "--calibration-views needs a single-wall scene" in lines[0]
        and "Traceback" not in r.stderr
    )


@pytest.mark.slow
def test_a_run_aiming_around_the_wall_self_calibrates_and_the_saved_scene_projects_without_markers(
    root, tmp_path
):
    """The whole chain from the command line: ``sim:aiming`` with ``self_calibrate`` converges
    and writes its views; ``calibrate projector --views --save`` puts the calibration in the
    scene; that scene with ``markers: off`` registers without a marker."""
    scene = json.loads((root / "samples" / "demo_scene.json").read_text())
    scene["session"] = {"self_calibrate": True}
    for name in ("demo_wall.ifc", "demo_layout.json"):
        (tmp_path / name).write_bytes((root / "samples" / name).read_bytes())
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))
    views = tmp_path / "views.json"
    r = run(root, str(path), "--source", "sim:aiming", "--frames", "240", "--sink", "null", "--no-progress",
            "--calibration-views", str(views))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "projector calibration: calibrated: projector calibrated from" in r.stdout, r.stdout
    c = subprocess.run([PY, "-m", "mpar_addon.calibrate", "projector", "--views", str(views), "--scene", str(path), "--save"],
                       capture_output=True, text=True, timeout=300, cwd=root)  # fmt: skip
    assert c.returncode == 0, c.stderr
    saved = json.loads(path.read_text())
    k = saved["rig"]["projector_calibration"]["projector"]
    assert abs(k["fx"] / 2304.0 - 1) < 0.003 and abs(k["cy"] - 917.5) < 3.0, k
    saved["session"] = {"markers": "off"}
    path.write_text(json.dumps(saved))
    out = tmp_path / "summary.json"
    r = run(root, str(path), "--frames", "20", "--sink", "null", "--no-progress", "--summary-json", str(out))
    assert r.returncode == 0, r.stderr
    s = json.loads(out.read_text())
    assert s["projector_calibration"]["status"] == "calibrated (loaded)"
    assert s["states"]["fresh"] >= 18 and s["registration_error_mm"]["rms_mm"] < 0.3, s[
        "registration_error_mm"
    ]
