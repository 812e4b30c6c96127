"""Soak: the worker on the simulated rig through the http sink to headless Chromium, with faults.

    .venv/bin/python bench/soak_site.py --seconds 60       # a short check first
    .venv/bin/python bench/soak_site.py                    # 30 minutes (1800 s)

What it does:

* pre-renders the wall as the rig's camera sees it at ``--loop-frames`` poses of the simulated
  trajectory (default 240, cached under ``out/soak/``; the simulator renders at ~0.2 s/frame);
* runs the rig live (:class:`LiveRig`): each camera frame is the next pose (played forth and
  back) lit by the projector frame the worker pushed last, so the camera always sees the markers
  the session placed, at up to ``--fps`` (default 30) with monotonic timestamps (~20 ms a frame);
* wraps it in :class:`FaultyCamera`, which injects one fault every ``--fault-every`` seconds, in
  turn: camera gone for 5 s, all tags occluded for 4 s, half of the picture occluded for 4 s, a
  sudden jump of the rig; and the browser page is sent away for 4 s and back (client gone);
* runs the real worker loop (``mpar_addon.worker.loop.run_loop``) in this process with the http sink,
  one headless Chromium showing the page (``tools/browser``);
* checks every pushed frame: a frame drawn with content (state ``fresh``/``held``) must rest on a
  pose no older than ``hold_s``; no ``fresh`` frame while every tag is occluded;
* samples resident memory and open file descriptors every ``--sample-every`` seconds; after the
  run, compares them with their values after the first minute (medians over 30 s: memory within
  10 %, no fd growth);
* takes screenshots of the page now and then (``out/soak/shot_*.png``);
* prints a summary (also ``out/soak/summary.json``); exit status 0 if every check passed.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import threading
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "tools" / "browser"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from mpar_addon.frames import Frame  # noqa: E402
from mpar_addon.scene import load_scene  # noqa: E402
from mpar_addon.session import ProjectionSession  # noqa: E402
from mpar_addon.worker.loop import run_loop  # noqa: E402

OUT = REPO / "out" / "soak"
SCENE = REPO / "samples" / "pipes_scene.json"
log = logging.getLogger("mpar.soak")


# ---------------------------------------------------------------------------------------------
# Camera frames


@dataclass
class WallViews:
    """The wall as the rig's camera sees it at each pose of a trajectory, lit by ambient light only.

    ``bases``: grey JPEG q95 bytes, one per pose (rendered by :class:`mpar_addon.sim.rig.SimRig` at its
    full fidelity, no noise); ``camera_from_projector``: the ground-truth homography per pose.
    """

    bases: list[bytes]
    camera_from_projector: list[np.ndarray]
    ambient: float
    gain: float
    gamma: float


def prerender_wall_views(n: int, seed: int = 0, cache_dir: Path | None = OUT) -> WallViews:
    """``n`` poses of the simulated trajectory, rendered once (~0.2 s each) and cached.

    Only the wall's own appearance is pre-rendered; the projector's light is added live by
    :class:`LiveRig` from what the session actually projects, so the camera always sees the
    markers the session placed (a recording of whole camera frames would show the markers of
    the recording session, which a live session no longer matches once it diverges).
    """
    from mpar_addon.rig import RigModel
    from mpar_addon.sim.rig import SimRig, trajectory

    scene = load_scene(SCENE)
    rig = scene.rig or RigModel.default()
    opts = dict(scene.sim)
    opts["noise_sigma"] = 0.0
    sim = SimRig(scene.layout, rig, seed=seed, **opts)
    cache = None if cache_dir is None else Path(cache_dir) / f"wall_views_{n}_{seed}.npz"
    poses = trajectory(n, scene.layout, seed=seed, period_frames=max(n, 600))
    hs = [sim.truth(p).camera_from_projector for p in poses]
    if cache is not None and cache.is_file():
        with np.load(cache, allow_pickle=False) as z:
            bases = [z[f"f{i}"].tobytes() for i in range(n)]
    else:
        bases = []
        t0 = time.monotonic()
        for k, pose in enumerate(poses):
            img = cv2.cvtColor(sim.render(pose, None), cv2.COLOR_BGR2GRAY)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            assert ok
            bases.append(buf.tobytes())
            if k % 60 == 59:
                print(
                    f"  pre-rendered {k + 1}/{n} ({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True
                )
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_suffix(".tmp.npz")
            np.savez(tmp, **{f"f{i}": np.frombuffer(b, np.uint8) for i, b in enumerate(bases)})
            os.replace(tmp, cache)
    return WallViews(bases, hs, sim.ambient, sim.projector_gain, sim.gamma)


class LiveRig:
    """The simulated rig as a live camera at up to ``fps``, on :func:`time.monotonic`.

    Each read shows the next pose (played forth and back: a rig swept to and fro, no jump where
    the trajectory ends) lit by ambient light plus the projector frame the worker pushed last
    (:meth:`observe_output`), like :class:`mpar_addon.sim.rig.SimSource` but ~10x cheaper: the wall is
    pre-rendered (:func:`prerender_wall_views`), the light is warped in at camera resolution with
    bilinear sampling, then a little blur, gamma and sensor noise.  ``jump(k)`` moves the rig on
    by ``k`` poses at once.  Timestamps are taken when the frame is ready (render time is not
    latency: a camera delivers a finished frame).
    """

    virtual_clock = False

    def __init__(self, views: WallViews, fps: float = 30.0, noise_sigma: float = 2.0, seed: int = 0) -> None:
        self.views = views
        self.frames = views.bases  # for FaultyCamera.jump
        self.fps = float(fps)
        self._k = 0
        self._offset = 0
        self._proj: np.ndarray | None = None
        self._next_t = time.monotonic()
        g = views.gamma
        self._dec = ((np.arange(256) / 255.0) ** g).astype(np.float32)  # camera 8 bit -> linear
        self._proj_lut = ((np.arange(256) / 255.0) ** 2.2).astype(np.float32)  # projector -> linear
        self._enc = np.clip(np.round((np.linspace(0, 1, 4096) ** (1 / g)) * 255), 0, 255).astype(np.uint8)
        rng = np.random.default_rng(seed)
        self._noise = [
            np.clip(rng.normal(0, noise_sigma / 255.0 * 4095 / 2.0, (720, 1280)), -200, 200).astype(np.int16)
            for _ in range(3)
        ]
        self.delivered = 0
        self.dropped = 0
        self.warnings: list[str] = []
        self.name = "simulated rig (live)"
        self._ended = False

    @property
    def ended(self) -> bool:
        return self._ended

    def observe_output(self, projector_frame: np.ndarray) -> None:
        self._proj = projector_frame

    def index(self, k: int) -> int:
        n = len(self.views.bases)
        period = max(2 * n - 2, 1)
        i = k % period
        return i if i < n else period - i

    def jump(self, frames: int) -> None:
        self._offset += int(frames)

    def skip_to_now(self) -> None:
        self._next_t = time.monotonic()

    def render(self, i: int) -> np.ndarray:
        v = self.views
        base = cv2.imdecode(np.frombuffer(v.bases[i], np.uint8), cv2.IMREAD_GRAYSCALE)
        h, w = base.shape
        albedo_amb = self._dec[base]  # ambient * albedo, linear
        if self._proj is not None:
            gray = cv2.cvtColor(self._proj, cv2.COLOR_BGR2GRAY)
            light = cv2.warpPerspective(
                self._proj_lut[gray], v.camera_from_projector[i], (w, h), flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT, borderValue=0,
            )  # fmt: skip
            rad = albedo_amb * (1.0 + (v.gain / v.ambient) * light)
        else:
            rad = albedo_amb
        rad = cv2.GaussianBlur(rad, (0, 0), 0.6)
        idx = np.clip(rad * 4095.0, 0, 4095).astype(np.int16)
        idx += self._noise[self.delivered % 3]
        np.clip(idx, 0, 4095, out=idx)
        return self._enc[idx]

    def read(self, timeout_s: float | None = None) -> Frame | None:
        if self._ended:
            return None
        wait = self._next_t - time.monotonic()
        if wait > 0:
            if timeout_s is not None and wait > timeout_s:
                time.sleep(timeout_s)
                return None
            time.sleep(wait)
        now = time.monotonic()
        self._next_t = max(self._next_t + 1.0 / self.fps, now)
        img = self.render(self.index(self._k + self._offset))
        self._k += 1
        self.delivered += 1
        return Frame(img, time.monotonic())

    def close(self) -> None:
        self._ended = True


@dataclass
class Fault:
    kind: str  # "camera" | "occlude_all" | "occlude_half" | "jump" | "client"
    t_start: float
    duration_s: float

    @property
    def t_end(self) -> float:
        return self.t_start + self.duration_s


class FaultyCamera:
    """A camera wrapper that injects the fault that is active at the time of each read.

    ``camera``: ``read`` gives nothing (returns ``None`` after its timeout) as an unplugged camera;
    ``occlude_all``: every frame is flat grey (all tags hidden, e.g. a person in front);
    ``occlude_half``: the left half of every frame is grey; ``jump``: the rig moves by a third of
    the loop at once.  ``client`` faults are the controller's (the browser page goes away).
    """

    virtual_clock = False

    def __init__(self, camera: LiveRig, faults: list[Fault]) -> None:
        self.camera = camera
        self.faults = faults
        self.name = camera.name
        self.warnings = camera.warnings
        self._jumped: set[int] = set()
        self._was_dropped = False
        # capture time -> the fault applied to that frame (None: none), for the frame checks:
        # a fault may begin while a frame is being rendered, after read() looked at the clock
        self.applied: OrderedDict[float, str | None] = OrderedDict()

    @property
    def ended(self) -> bool:
        return self.camera.ended

    def observe_output(self, projector_frame: np.ndarray) -> None:
        self.camera.observe_output(projector_frame)

    def active(self, t: float | None = None) -> Fault | None:
        t = time.monotonic() if t is None else t
        for f in self.faults:
            if f.t_start <= t < f.t_end:
                return f
        return None

    def read(self, timeout_s: float | None = None) -> Frame | None:
        f = self.active()
        if f is not None and f.kind == "camera":
            self._was_dropped = True
            time.sleep(min(timeout_s or 0.25, max(f.t_end - time.monotonic(), 0.0) + 0.01))
            return None
        if self._was_dropped:
            self._was_dropped = False
            self.camera.skip_to_now()
        if f is not None and f.kind == "jump" and id(f) not in self._jumped:
            self._jumped.add(id(f))
            self.camera.jump(len(self.camera.frames) // 3)
        frame = self.camera.read(timeout_s)
        if frame is None:
            return frame
        kind = None if f is None else f.kind
        self.applied[frame.timestamp_s] = kind
        while len(self.applied) > 256:
            self.applied.popitem(last=False)
        if kind == "occlude_all":
            return Frame(np.full_like(frame.image, 128), frame.timestamp_s)
        if kind == "occlude_half":
            img = frame.image.copy()
            img[:, : img.shape[1] // 2] = 128
            return Frame(img, frame.timestamp_s)
        return frame

    def close(self) -> None:
        self.camera.close()


def fault_schedule(t0: float, seconds: float, every_s: float) -> list[Fault]:
    """One fault every ``every_s`` seconds from ``t0 + every_s / 2``, cycling through the kinds."""
    kinds = [("camera", 5.0), ("client", 4.0), ("occlude_all", 4.0), ("occlude_half", 4.0), ("jump", 1.0)]
    out, t, i = [], t0 + every_s / 2, 0
    while t + 6.0 < t0 + seconds:
        kind, dur = kinds[i % len(kinds)]
        out.append(Fault(kind, t, dur))
        t += every_s
        i += 1
    return out


# ---------------------------------------------------------------------------------------------
# Checks


def rss_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def fd_count() -> int:
    return len(os.listdir("/proc/self/fd"))


@dataclass
class FrameChecker:
    """Checks every pushed frame's diagnostics (called by the worker loop as ``observer``)."""

    hold_s: float
    faulty: FaultyCamera
    n: int = 0
    states: Counter = field(default_factory=Counter)
    violations: list[str] = field(default_factory=list)
    max_content_pose_age_s: float = 0.0
    fresh_while_all_occluded: int = 0
    per_fault: dict[str, Counter] = field(default_factory=dict)
    last_push_t: float = 0.0
    recover_s: dict[str, list[float]] = field(default_factory=dict)
    _pending_recovery: dict[int, Fault] = field(default_factory=dict)

    def __call__(self, diag: Any, meta: dict[str, Any]) -> None:
        now = time.monotonic()
        self.n += 1
        self.last_push_t = now
        self.states[diag.state] += 1
        if diag.state != "blank":
            age = float(diag.pose_age_s)
            if not (age <= self.hold_s + 1e-9):
                if len(self.violations) < 20:
                    self.violations.append(f"frame {meta.get('seq')}: {diag.state} with pose age {age:.3f} s")
            elif math.isfinite(age):
                self.max_content_pose_age_s = max(self.max_content_pose_age_s, age)
        # the fault in force when the frame was captured (a frame taken just before a fault
        # starts may be pushed just after)
        t_cap = meta.get("t_capture_s")
        f = self.faulty.active(now)
        kind = f.kind if f is not None else None
        if isinstance(t_cap, float) and t_cap in self.faulty.applied:
            kind = self.faulty.applied[t_cap]  # what was done to this very frame
            if kind == "occlude_all" and diag.state == "fresh":
                self.fresh_while_all_occluded += 1
        if f is not None:
            self.per_fault.setdefault(f.kind, Counter())[diag.state] += 1
            self._pending_recovery[id(f)] = f
        for key, pf in list(self._pending_recovery.items()):
            if now >= pf.t_end and diag.state == "fresh":
                self.recover_s.setdefault(pf.kind, []).append(now - pf.t_end)
                del self._pending_recovery[key]


# ---------------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1800.0, help="soak length (default 1800)")
    ap.add_argument("--fault-every", type=float, default=60.0, help="seconds between faults")
    ap.add_argument("--fps", type=float, default=30.0, help="replayed camera rate")
    ap.add_argument("--loop-frames", type=int, default=240, help="pre-rendered poses (played forth and back)")
    ap.add_argument("--sample-every", type=float, default=5.0, help="RSS/fd sampling period")
    ap.add_argument("--viewport", default="1920x1080", help="browser viewport WxH")
    ap.add_argument("--shot-every", type=float, default=300.0, help="seconds between screenshots")
    ap.add_argument("--status-interval", type=float, default=10.0)
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument(
        "--http-mode", choices=("vector", "mjpeg"), default=None, help="the page's mode (default: the sink's)"
    )
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    from client import Browser, missing

    from mpar_addon.io.http import HttpSink

    reason = missing()
    if reason:
        print(f"soak: cannot run: {reason}", file=sys.stderr)
        return 2
    t_prep = time.monotonic()
    views = prerender_wall_views(args.loop_frames, cache_dir=OUT)
    print(f"soak: {len(views.bases)} wall views ready ({time.monotonic() - t_prep:.0f} s)", flush=True)

    scene = load_scene(SCENE)
    cfg = scene.session_config()
    intr = scene.camera_intrinsics or (scene.rig.camera if scene.rig else None)
    session = ProjectionSession(scene.layout, scene.projector_size, intr, scene.overlay, cfg)
    sink = HttpSink(port=0) if args.http_mode is None else HttpSink(port=0, mode=args.http_mode)
    camera = LiveRig(views, args.fps)
    t0 = time.monotonic()
    faults = fault_schedule(t0, args.seconds, args.fault_every)
    faulty = FaultyCamera(camera, faults)
    checker = FrameChecker(cfg.hold_s, faulty)
    stop = threading.Event()
    vw, vh = (int(v) for v in args.viewport.lower().split("x"))
    browser = Browser(vw, vh)
    browser.call("goto", url=sink.url)

    samples: list[dict[str, float]] = []
    lat_samples: list[dict[str, Any]] = []
    shots: list[str] = []
    events: list[str] = []
    baseline_at = min(60.0, args.seconds / 3)

    def shoot(tag: str) -> None:
        path = out / f"shot_{len(shots):03d}_{tag}.png"
        try:
            browser.call("screenshot", path=str(path), timeout_s=30)
            shots.append(path.name)
        except Exception as exc:  # noqa: BLE001 - a screenshot must not end the soak
            events.append(f"screenshot {tag} failed: {exc}")

    def controller() -> None:
        """Samples memory, drives the browser (client faults, screenshots), ends the run."""
        next_sample = t0
        next_shot = t0 + min(30.0, args.seconds / 4)
        client_done: set[int] = set()
        shot_done: set[int] = set()
        while not stop.is_set():
            now = time.monotonic()
            if now - t0 >= args.seconds:
                stop.set()
                break
            if now >= next_sample:
                st = sink.stats()
                samples.append(
                    {
                        "t": now - t0,
                        "rss_kib": rss_kib(),
                        "fds": fd_count(),
                        "threads": threading.active_count(),
                    }
                )
                lat_samples.append(
                    {
                        "t": now - t0,
                        "lat": st["latency"].get("median_ms"),
                        "lat95": st["latency"].get("p95_ms"),
                        "paint": st["paint_latency"].get("median_ms"),
                        "paint95": st["paint_latency"].get("p95_ms"),
                        "fps": st["latency"].get("fps"),
                        "clients": st["clients"],
                    }
                )
                next_sample += args.sample_every
            f = faulty.active(now)
            if f is not None and f.kind == "client" and id(f) not in client_done:
                client_done.add(id(f))
                try:
                    browser.call("goto", url="about:blank", timeout_s=30)
                    events.append(f"t={now - t0:.0f}s client gone")
                    time.sleep(max(f.t_end - time.monotonic(), 0))
                    browser.call("goto", url=sink.url, timeout_s=30)
                    browser.call(
                        "wait", expr="window.mpar && window.mpar.frames > 0", timeout_ms=20000, timeout_s=30
                    )
                    events.append(f"t={time.monotonic() - t0:.0f}s client back, painting")
                except Exception as exc:  # noqa: BLE001
                    events.append(f"client fault: browser error {exc}")
            if (
                f is not None
                and f.kind in ("camera", "occlude_all", "occlude_half")
                and id(f) not in shot_done
            ):
                if now - f.t_start > 2.5:  # a camera drop is blank by then (hold 0.5 s)
                    shot_done.add(id(f))
                    shoot(f.kind)
            if now >= next_shot:
                next_shot += args.shot_every
                shoot("steady")
            stop.wait(0.2)

    ctl = threading.Thread(target=controller, name="soak-controller", daemon=True)
    ctl.start()
    print(
        f"soak: {args.seconds:g} s, {len(faults)} faults, camera {args.fps:g} fps replay, page {sink.url}",
        flush=True,
    )
    loop_error = None
    try:
        res = run_loop(
            faulty,
            sink,
            session,
            status_interval_s=args.status_interval,
            observer=checker,
            stop=stop,
        )
    except BaseException as exc:  # noqa: BLE001 - reported as a failed check
        loop_error = repr(exc)
        res = None
        stop.set()
    t_end = time.monotonic()
    still_running = (
        loop_error is None and (t_end - checker.last_push_t) < 1.5 and not (res and res.stopped_by_signal)
    )
    ctl.join(10)
    shoot("end")
    page = {}
    try:
        page = json.loads(browser.call("eval", expr="JSON.stringify(window.mpar)"))
        page_logs = [x for x in browser.call("logs") if x.startswith("pageerror")]
    except Exception as exc:  # noqa: BLE001
        page_logs = [f"browser: {exc}"]
    final_stats = sink.stats()
    sink.close()
    browser.close()
    camera.close()

    # memory and fds against their values after the first minute.  RSS swings by ~10 % from one
    # sample to the next (the allocator reusing 6 MB frame buffers), so both ends are medians over
    # a window (30 s): the samples from the first minute on, and the last ones.
    base = next((s for s in samples if s["t"] >= baseline_at), samples[0] if samples else None)
    window = max(3, int(round(30.0 / args.sample_every)))
    if base is not None:
        head = [s for s in samples if base["t"] <= s["t"] < base["t"] + window * args.sample_every]
        base = dict(base, rss_kib=float(np.median([s["rss_kib"] for s in head])))
    tail = samples[-window:] if samples else []
    rss_end = float(np.median([s["rss_kib"] for s in tail])) if tail else float("nan")
    fds_end = int(np.median([s["fds"] for s in tail])) if tail else -1
    rss_ratio = rss_end / base["rss_kib"] if base else float("nan")
    after = [s for s in samples if s["t"] >= base["t"]] if base else []
    if len(after) >= 3:
        tt = np.array([s["t"] for s in after])
        slope_kib_per_h = float(np.polyfit(tt, [s["rss_kib"] for s in after], 1)[0] * 3600)
    else:
        slope_kib_per_h = float("nan")
    paint = [s["paint"] for s in lat_samples if s["paint"] is not None]
    lat = [s["lat"] for s in lat_samples if s["lat"] is not None]
    checks = {
        "worker still running at the end": bool(still_running),
        "memory within 10 % of its value after the first minute": bool(base) and abs(rss_ratio - 1) <= 0.10,
        "no file descriptor growth": bool(base) and fds_end <= base["fds"] + 2,
        "no content drawn with a pose older than hold_s": not checker.violations,
        "no fresh pose while every tag was occluded": checker.fresh_while_all_occluded == 0,
        "page painted frames after the last fault": page.get("painted", 0) > 0,
        "no page errors": not page_logs,
    }
    summary = {
        "seconds": round(t_end - t0, 1),
        "http_mode": sink.mode,
        "faults": Counter(f.kind for f in faults),
        "pushed_frames": checker.n,
        "states": dict(checker.states),
        "states_during_faults": {k: dict(v) for k, v in checker.per_fault.items()},
        "recovery_s_median": {k: round(float(np.median(v)), 2) for k, v in checker.recover_s.items()},
        "recovery_s_max": {k: round(float(np.max(v)), 2) for k, v in checker.recover_s.items()},
        "max_content_pose_age_s": round(checker.max_content_pose_age_s, 3),
        "hold_s": cfg.hold_s,
        "violations": checker.violations,
        "camera_frames_delivered": camera.delivered,
        "camera_frames_dropped_by_slow_loop": camera.dropped,
        "loop": None
        if res is None
        else {
            "frames": res.frames,
            "skipped": res.frames_skipped,
            "refused": res.frames_rejected,
            "no_camera_pushes": res.no_camera_pushes,
            "step_ms_median": round(float(np.median(res.step_ms)), 2) if res.step_ms else None,
            "last_status": res.last_status,
        },
        "loop_error": loop_error,
        "rss_kib": {
            "baseline": base and base["rss_kib"],
            "baseline_t_s": base and base["t"],
            "window_samples": window,
            "min_after_baseline": min(
                (s["rss_kib"] for s in samples if base and s["t"] >= base["t"]), default=None
            ),
            "end": rss_end,
            "ratio": round(rss_ratio, 4),
            "max": max((s["rss_kib"] for s in samples), default=None),
            "slope_kib_per_h_after_baseline": round(slope_kib_per_h, 1),
        },
        "fds": {
            "baseline": base and base["fds"],
            "end": fds_end,
            "max": max((s["fds"] for s in samples), default=None),
        },
        "latency_capture_to_published_ms_median_of_samples": round(float(np.median(lat)), 1) if lat else None,
        "latency_capture_to_paint_ms_median_of_samples": round(float(np.median(paint)), 1) if paint else None,
        "latency_capture_to_paint_ms_p95_last": final_stats["paint_latency"].get("p95_ms"),
        "sink": {
            k: final_stats[k]
            for k in ("pushed", "dropped", "output", "errors", "clients_served", "jpeg_bytes", "vector_bytes")
        },
        "page": {k: page.get(k) for k in ("connects", "frames", "painted", "skipped", "errors", "state")},
        "page_errors": page_logs,
        "events": events,
        "screenshots": shots,
        "load_avg": os.getloadavg(),
        "checks": checks,
        "passed": all(checks.values()),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    (out / "samples.json").write_text(json.dumps({"mem": samples, "latency": lat_samples}, default=str))
    print("soak summary:")
    for k, v in summary.items():
        if k not in ("events", "screenshots", "checks"):
            print(f"  {k}: {v}")
    print("  events: " + "; ".join(events))
    print(f"  screenshots: {len(shots)} in {out}")
    for name, ok in checks.items():
        print(f"  [{'PASS' if ok else 'FAIL'}] {name}")
    print(
        f"reproduce: .venv/bin/python bench/soak_site.py --seconds {args.seconds:g} --fault-every {args.fault_every:g}"
    )
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
