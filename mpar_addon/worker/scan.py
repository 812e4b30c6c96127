"""The worker's RF scanner job (``run_projection.py --scan``): the live scan through the projection
loop on the simulated rig, or a recording replayed; the fused map, the detections and their
picture saved.  Times printed are milliseconds (medians)."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..errors import ScanError
from ..io.sinks import open_sink
from .loop import print_page_url, run_loop
from .site_config import DEFAULT_SINK, Settings
from .status import lost_frames_message, outputs_of

__all__ = ["run_scan"]


def _check_output_folder(out: Path) -> None:
    """Refuse, in one line, an output folder ``out`` that cannot be made or written (the scan's
    map, logs, picture and BCF file go there), before any work; nothing is created yet (a scan
    that fails leaves no empty folder).  :class:`~mpar_addon.errors.ScanError` naming the folder."""
    import os

    probe = out
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ScanError(f"scan output folder {out} cannot be made: {probe} is a file")
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise ScanError(f"scan output folder {out} is not writable ({probe})")


def run_scan(spec: str, settings: Settings | None = None, out_dir: str = "out/scan") -> int:
    """The RF scanner job (paper section 4.2), fused and searched for pipes; prints the
    detections and saves the map, the logs and its picture in ``out_dir``.

    ``spec == "sim"``: the live path on the simulated rig -- the projection session registers
    every camera frame (the scanner pressed on the wall in it, the wall lit by the previous
    projector frame), the scan pipeline takes the session's registration and frame, and the
    projector frames (the as-designed model, the fused map, the detections, the scanner kept
    dark) go to the sink of ``settings`` (``--sink``; default ``<out_dir>/projector_frames``);
    ``settings.frames`` squeezes the 300-frame sweep into that many frames, ``settings.seed``
    seeds it.  Otherwise ``spec`` is a recording folder, replayed with its recorded registration.
    """
    from ..rf import live as rf_live
    from ..rf import pipeline as rf_pipeline
    from ..rf import recording as rf_recording

    st = settings or Settings()
    out = Path(out_dir)
    _check_output_folder(out)  # before the sweep: a scan is not run only to be lost
    lost = None
    if spec == "sim":
        sink_spec = st.sink if st.sink != DEFAULT_SINK else str(out / "projector_frames")
        live, source = rf_live.make_simulated(st.frames or 300, st.seed)
        loop = rf_live.LoopScan(live, source.sensor_frame)
        sink = open_sink(sink_spec, **st.sink_options)
        try:
            print_page_url(sink)
            res = run_loop(
                source,
                sink,
                loop,
                frames=len(source),
                virtual_clock=True,
                scene=SimpleNamespace(layout=source.layout, projector_size=source.rig.projector.size),
                status_interval_s=st.status_interval_s,
            )
        finally:
            try:
                sink.close()
            finally:
                source.close()
        lost = lost_frames_message(outputs_of(sink.stats()))
        pipeline = live.pipeline
        print(
            f"frames: {res.frames}  (fresh {res.states['fresh']}, held {res.states['held']}, blank {res.states['blank']}); "
            f"projector frames to {sink_spec}"
        )
        if res.errors_mm:
            from ..evaluate import summarize

            e = summarize(np.concatenate(res.errors_mm))
            print(
                f"registration error on the wall vs ground truth: RMS {e['rms_mm']:.3f} mm, max {e['max_mm']:.3f} mm"
            )
        how = live.tracker.counts
        print(
            f"scanner tag: in the session's detection {how['detected']}, tracked {how['tracked']}, "
            f"searched {how['searched']}, not found {how['lost']}"
        )
        fused = loop.fused_stage_ms
        if fused.get("total"):
            print(
                "scan path per fused frame (ms, median): "
                + ", ".join(f"{k} {float(np.median(v)):.2f}" for k, v in fused.items())
                + f"; session step {float(np.median(loop.session_ms)):.2f}"
            )
    else:
        pipeline = rf_pipeline.replay(rf_recording.load_recording(spec))
    pipeline.save(out / "scan.rfmap.npz")
    image = pipeline.save_map_image(out / "fused_map.png")
    pipeline.write_log(out / "detections.json", map_image=str(image))
    pipeline.write_log(out / "detections.csv", map_image=str(image))
    print("\n".join(pipeline.summary()))
    if pipeline.designed:
        from ..rf.bcf_export import SIM_WALL_FRAME, export_pipeline_bcf

        # the simulated wall is not placed in a model: its own frame is the BCF world
        topics = export_pipeline_bcf(pipeline, out / "disagreements.bcf", SIM_WALL_FRAME, st.eye)
        print(f"scan versus design: {len(topics)} disagreements as BCF topics in {out / 'disagreements.bcf'}")
    print(f"fused map, logs and picture in {out}/")
    if lost:
        print(f"run_projection: error: {lost}", file=sys.stderr)
        return 3
    return 0
