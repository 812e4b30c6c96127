"""The tunables of a projection session (:class:`SessionConfig`) and their ranges in a scene file.

Its own module so that the scene file, the worker's settings and the Blender layer can read and
check a session's settings without the session's detection and drawing code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import ConfigError
from .motion.predict import PosePredictor
from .schema import Int, Num, Obj, Rule, Str, check, nullable, rule_for_annotation

# The ranges of SessionConfig's fields in a scene file (the others: their type, finite).
SESSION_RANGES: dict[str, Rule] = {
    "hold_s": Num(0, 3600),
    "marker_mode": Str(16, choices=("tiles", "single")),
    "marker_cell_px": Int(1, 256),
    "max_active_markers": Int(1, 1000),
    "detect_every": Int(1, 10_000),
    "max_rms_px": Num(0, 1000, lo_open=True),
    "min_wall_tags": Int(0, 10_000),
    "min_markers": Int(0, 10_000),
    "min_marker_coverage": Num(0, 1, hi_open=True),
    "camera_gamma": Num(0.5, 4.0),
    "reject_px": Num(0, 1000, lo_open=True),
    "jump_mm": Num(0, 1e6, lo_open=True, hi_open=True),
    "jump_ref_fps": Num(0, 1000, lo_open=True),
    "max_track_tags": Int(0, 10_000),
    "display_latency_s": nullable(Num(0, 1, lo_open=True)),
    "camera_exposure_s": nullable(Num(0, 1)),
    "latency_probe_every": Int(6, 10_000),
    "markers": Str(8, choices=("auto", "on", "check", "off")),
    "self_calibrate_every_s": Num(0, 3600),
    "marker_check_every": Int(2, 100_000),
    "marker_check_tiles": Int(2, 1000),
    "marker_check_mm": Num(0, 1000, lo_open=True),
}


@dataclass
class SessionConfig:
    """Tunables of a session (all have working defaults).

    hold_s: how long the last good pose is held when a frame gives none, before blanking.
    marker_mode: ``"tiles"`` (border markers every frame, re-placed off the printed tags) or
        ``"single"`` (the paper's one centred marker).
    adaptive_markers: move the projected markers off the printed tags as the rig moves (turn off
        to replay camera frames recorded while the default markers were shown).
    detect_every: full tag detection every N frames; tracking in between (1 = always detect).
    max_rms_px: a fit with a larger reprojection RMS is not trusted.
    min_wall_tags / min_markers: fewest wall tags / projected markers a pose may rest on.
    min_marker_coverage: the seen markers' convex hull must cover this share of the picture, or
        ``camera_from_projector`` would be extrapolated too far.
    camera_gamma: the camera's encoding gamma (corners are measured in linear light).
    jump_mm: a new pose whose picture corners land further than this on the wall from the last
        pose's is a jump: it is shown only once the next frame confirms it (within ``jump_mm``).
    jump_ref_fps: ``jump_mm`` is the allowance between frames this far apart (1/30 s); frames
        further apart allow proportionally more, up to 4 times ``jump_mm``.
    confirm_first: also require confirmation of the very first pose (and after blanking).
    max_track_tags: between full detections, re-measure at most this many wall tags (spread
        over the view; every tag when 0): the pose rests on 64 corners either way.
    display_latency_s: from a camera frame's timestamp (mid-exposure) to the moment the projector
        starts showing the frame computed from it, in (0, 1] s; ``None``: measured by the session
        itself from its projected markers (:mod:`mpar_addon.motion.latency`).
    predict: draw each frame for the pose predicted at its display time
        (:mod:`mpar_addon.motion.predict`); off, it is drawn for the pose at capture time.
    predict_alpha / predict_beta / predict_still_mm: the predictor's gains and still-rig
        threshold (docs/MOTION.md).
    camera_exposure_s: the camera's exposure time, for the latency measurement's sub-frame
        refinement (``None``: half the frame interval is assumed).
    latency_probe_every: while measuring, one projected marker blinks (is left out of 3 frames)
        every this many frames.
    markers: what the projected markers are for once the projector is calibrated
        (:mod:`mpar_addon.calibrated`): ``"on"`` every frame, ``"check"`` a brief sparse check,
        ``"off"`` never; ``"auto"``: ``"check"`` when calibrated, else markers every frame.
    self_calibrate: learn the projector's calibration from ordinary use (:mod:`mpar_addon.selfcal`)
        while the markers are on; ``self_calibrate_every_s``: solve at most this often (s).
    marker_check_every / marker_check_tiles / marker_check_mm: in ``"check"`` mode, one frame in
        this many shows at most this many markers, and a disagreement with the calibration
        beyond this many mm on the wall (twice in a row) brings the markers back.
    """

    hold_s: float = 0.5
    marker_mode: str = "tiles"
    marker_cell_px: int = 14
    adaptive_markers: bool = True
    max_active_markers: int = 10
    detect_every: int = 10
    max_rms_px: float = 0.8
    min_wall_tags: int = 1
    min_markers: int = 3
    min_marker_coverage: float = 0.15
    camera_gamma: float = 2.2
    reject_px: float = 1.5
    use_intrinsics: bool = True
    jump_mm: float = 60.0
    jump_ref_fps: float = 30.0
    confirm_first: bool = False
    max_track_tags: int = 16
    display_latency_s: float | None = None
    predict: bool = True
    predict_alpha: float = 0.6
    predict_beta: float = 0.4
    predict_still_mm: float = 0.6
    camera_exposure_s: float | None = None
    latency_probe_every: int = 30
    markers: str = "auto"
    self_calibrate: bool = False
    self_calibrate_every_s: float = 1.0
    marker_check_every: int = 10
    marker_check_tiles: int = 4
    marker_check_mm: float = 3.0

    def __post_init__(self):
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise ConfigError(f"hold_s must be >= 0, got {self.hold_s}")
        if self.marker_mode not in ("tiles", "single"):
            raise ConfigError(f"marker_mode must be 'tiles' or 'single', got {self.marker_mode!r}")
        if int(self.detect_every) < 1:
            raise ConfigError(f"detect_every must be >= 1, got {self.detect_every}")
        for name in ("jump_mm", "jump_ref_fps", "max_rms_px", "reject_px", "camera_gamma"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 < v < 1e6):
                raise ConfigError(f"{name} must be a positive number below 1e6, got {v!r}")
        if not (isinstance(self.max_track_tags, int) and self.max_track_tags >= 0):
            raise ConfigError(f"max_track_tags must be an integer >= 0, got {self.max_track_tags!r}")
        if not (0.0 <= float(self.min_marker_coverage) < 1.0):
            raise ConfigError(f"min_marker_coverage must be in [0, 1), got {self.min_marker_coverage}")
        lat = self.display_latency_s
        if lat is not None and not (
            isinstance(lat, int | float)
            and not isinstance(lat, bool)
            and math.isfinite(lat)
            and 0 < lat <= 1.0
        ):
            raise ConfigError(
                f"display_latency_s must be a number of seconds in (0, 1] or null (measure), got {lat!r}"
            )
        exp = self.camera_exposure_s
        if exp is not None and not (isinstance(exp, int | float) and math.isfinite(exp) and 0 <= exp <= 1.0):
            raise ConfigError(f"camera_exposure_s must be in [0, 1] s or null, got {exp!r}")
        if not (isinstance(self.latency_probe_every, int) and self.latency_probe_every >= 6):
            raise ConfigError(
                f"latency_probe_every must be an integer >= 6, got {self.latency_probe_every!r}"
            )
        if self.markers not in ("auto", "on", "check", "off"):
            raise ConfigError(f"markers must be 'auto', 'on', 'check' or 'off', got {self.markers!r}")
        if not isinstance(self.predict, bool):
            raise ConfigError(f"predict must be true or false, got {self.predict!r}")
        # the predictor checks its gains itself (ConfigError naming them)
        PosePredictor(self.predict_alpha, self.predict_beta, self.predict_still_mm)

    @classmethod
    def from_dict(cls, d: dict | None) -> SessionConfig:
        """The settings of a scene file's ``session`` object, checked strictly: every key a
        field, each value of its field's type (an integer is an integer, true/false is a
        boolean) and inside its range (:data:`SESSION_RANGES`); one :class:`ConfigError`
        naming ``session.<key>`` otherwise."""
        if d is None:
            d = {}
        fields_ = cls.__dataclass_fields__
        unknown = sorted(set(d) - set(fields_)) if isinstance(d, dict) else []
        if unknown:
            names = ", ".join(repr(k[:40]) for k in unknown[:5]) + (", ..." if len(unknown) > 5 else "")
            raise ConfigError(
                f"session: unknown session setting(s) {names} (known: {', '.join(sorted(fields_))})"
            )
        rule = Obj({name: rule_for_annotation(f.type, SESSION_RANGES, name) for name, f in fields_.items()})
        check(d, rule, "session")
        try:
            return cls(**d)
        except TypeError as e:
            raise ConfigError(f"bad session settings: {e}") from None

    def to_dict(self) -> dict:
        return {f: getattr(self, f) for f in self.__dataclass_fields__}
