"""RF scan recordings: timestamped sensor frames with the camera frames and registration of a sweep.

A recording (:func:`write_recording`, :class:`RecordingWriter`, :func:`load_recording`) is a
directory holding ``recording.json`` (metadata, camera frame list), ``sensor.npz`` (timestamped
sensor frames, :class:`mpar_addon.rf.sensor.SensorFrame`) and optional ``camera/NNNNNN.png``
frames.  ``recording.json`` is written last and atomically: a directory without it is an
incomplete recording and is refused.  Times are seconds on one clock shared by the camera and the
sensor; matrices are 3x3 (``camera_from_wall``, ``projector_from_camera``, ``wall_from_sensor``).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import MparError, ScanError
from ..fileio import atomic_write, atomic_write_image, atomic_write_json
from ..rig import Intrinsics
from .sensor import ScannerSpec, SensorFrame

__all__ = [
    "RECORDING_FORMAT",
    "RECORDING_VERSION",
    "CameraRecord",
    "Recording",
    "RecordingWriter",
    "write_recording",
    "load_recording",
]


RECORDING_FORMAT = "mpar-rf-recording"
RECORDING_VERSION = 1


@dataclass
class CameraRecord:
    """One recorded camera frame: its time and whatever the recorder had.

    Attributes:
        timestamp_s: camera clock (same time base as the sensor frames), seconds.
        image_path: grey PNG of the frame, if recorded.
        scanner_tag_px: ``(4, 2)`` detected back-tag corners, or ``None`` (not recorded / not seen:
            see ``tag_seen``).
        tag_seen: ``False`` when the recorder looked for the tag and did not find it.
        camera_from_wall, projector_from_camera: the session's 3x3 registration at that frame.
        wall_points_px: ``{tag id: (4, 2) corners}`` of the wall tags (for the paper's inter-frame DLT).
    """

    timestamp_s: float
    image_path: Path | None = None
    scanner_tag_px: np.ndarray | None = None
    tag_seen: bool = True
    camera_from_wall: np.ndarray | None = None
    projector_from_camera: np.ndarray | None = None
    wall_points_px: dict[int, np.ndarray] | None = None

    def load_image(self) -> np.ndarray | None:
        """``(H, W)`` uint8 grey frame, or ``None`` when none was recorded."""
        if self.image_path is None:
            return None
        img = cv2.imread(str(self.image_path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ScanError(f"recording camera frame {self.image_path} cannot be read")
        return img


@dataclass
class Recording:
    """A loaded, validated recording.  ``truth`` holds simulation ground truth when present."""

    path: Path
    spec: ScannerSpec
    sensor_frames: list[SensorFrame]
    camera_frames: list[CameraRecord]
    camera: Intrinsics | None = None
    started_utc: str | None = None
    truth: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def pairs(self, max_age_s: float = 0.1) -> Iterator[tuple[SensorFrame, CameraRecord | None]]:
        """Each sensor frame with the latest camera frame at or before it (within ``max_age_s``)."""
        times = np.array([c.timestamp_s for c in self.camera_frames])
        for sf in self.sensor_frames:
            k = int(np.searchsorted(times, sf.timestamp_s + 1e-9, side="right")) - 1
            cam = self.camera_frames[k] if k >= 0 and sf.timestamp_s - times[k] <= max_age_s else None
            yield sf, cam


def _mat_or_none(v, shape, what: str):
    if v is None:
        return None
    try:
        m = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ScanError(f"{what} is not numeric") from None
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise ScanError(f"{what} must be a finite {shape} array, got shape {m.shape}")
    return m


def _camera_record_to_dict(c: CameraRecord, base: Path) -> dict:
    d: dict = {"t": float(c.timestamp_s)}
    if c.image_path is not None:
        try:
            d["image"] = Path(c.image_path).resolve().relative_to(base.resolve()).as_posix()
        except ValueError:
            raise ScanError(f"camera frame image {c.image_path} is not inside the recording {base}") from None
    if c.scanner_tag_px is not None:
        d["scanner_tag_px"] = np.asarray(c.scanner_tag_px, float).round(4).tolist()
    d["tag_seen"] = bool(c.tag_seen)
    for k in ("camera_from_wall", "projector_from_camera"):
        v = getattr(c, k)
        if v is not None:
            d[k] = np.asarray(v, float).tolist()
    if c.wall_points_px:
        d["wall_points_px"] = {
            str(i): np.asarray(p, float).round(4).tolist() for i, p in c.wall_points_px.items()
        }
    return d


def write_recording(
    path: str | Path,
    spec: ScannerSpec,
    sensor_frames: Sequence[SensorFrame],
    camera_frames: Sequence[CameraRecord] = (),
    camera: Intrinsics | None = None,
    started_utc: str | None = None,
    truth: dict | None = None,
    meta: dict | None = None,
) -> Path:
    """Write a whole recording into directory ``path`` (sensor arrays, then ``recording.json``).

    ``camera_frames[i].image_path`` must already lie inside ``path`` (use :class:`RecordingWriter`
    to save images as they come).  ``truth`` maps names to arrays with one row per sensor frame
    (the simulator stores ``wall_from_sensor`` ``(N, 3, 3)``).
    """
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    if not sensor_frames:
        raise ScanError("a recording needs at least one sensor frame")
    images = np.stack([np.asarray(f.image, np.float32) for f in sensor_frames])
    if images.shape[1:] != spec.shape:
        raise ScanError(f"sensor frames have shape {images.shape[1:]}, the spec says {spec.shape}")
    arrays = {
        "timestamps_s": np.array([f.timestamp_s for f in sensor_frames], np.float64),
        "images": images,
        "confidence": np.array([f.confidence for f in sensor_frames], np.float32),
    }
    if all(f.depth_mm is not None for f in sensor_frames):
        arrays["depth_mm"] = np.stack([np.asarray(f.depth_mm, np.float32) for f in sensor_frames])
    for k, v in (truth or {}).items():
        arrays["truth_" + k] = np.asarray(v)

    def _write_npz(p: Path) -> None:
        with open(p, "wb") as f:
            np.savez_compressed(f, **arrays)

    atomic_write(root / "sensor.npz", _write_npz)
    doc = {
        "format": RECORDING_FORMAT,
        "version": RECORDING_VERSION,
        "started_utc": started_utc,
        "scanner": spec.to_dict(),
        "camera": camera.to_dict() if camera is not None else None,
        "sensor": {"file": "sensor.npz", "count": len(sensor_frames)},
        "camera_frames": [_camera_record_to_dict(c, root) for c in camera_frames],
        "meta": meta or {},
    }
    atomic_write_json(root / "recording.json", doc)
    return root


class RecordingWriter:
    """Record a live sweep: camera frames are written as they come, the index at :meth:`close`.

    Use as a context manager; an exception inside the block leaves no ``recording.json`` (the
    directory is then refused as incomplete, never read as a shorter sweep).
    """

    def __init__(
        self,
        path: str | Path,
        spec: ScannerSpec,
        camera: Intrinsics | None = None,
        started_utc: str | None = None,
        save_images: bool = True,
    ):
        self.root = Path(path)
        self.spec = spec
        self.camera = camera
        self.started_utc = started_utc
        self.save_images = save_images
        self.sensor_frames: list[SensorFrame] = []
        self.camera_frames: list[CameraRecord] = []
        self.truth: dict[str, list] = {}
        self.meta: dict = {}
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "recording.json").unlink(missing_ok=True)

    def add_camera(
        self,
        timestamp_s: float,
        image: np.ndarray | None = None,
        scanner_tag_px: np.ndarray | None = None,
        tag_seen: bool = True,
        camera_from_wall: np.ndarray | None = None,
        projector_from_camera: np.ndarray | None = None,
        wall_points_px: dict[int, np.ndarray] | None = None,
    ) -> None:
        img_path = None
        if image is not None and self.save_images:
            img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            img_path = self.root / "camera" / f"{len(self.camera_frames):06d}.png"
            atomic_write_image(img_path, img)
        self.camera_frames.append(
            CameraRecord(
                float(timestamp_s),
                img_path,
                None if scanner_tag_px is None else np.asarray(scanner_tag_px, float),
                tag_seen,
                camera_from_wall,
                projector_from_camera,
                wall_points_px,
            )
        )

    def add_sensor(self, frame: SensorFrame, **truth) -> None:
        """Add a sensor frame; keyword arrays (e.g. ``wall_from_sensor=``) are stored as truth."""
        self.sensor_frames.append(frame)
        for k, v in truth.items():
            self.truth.setdefault(k, []).append(np.asarray(v))

    def close(self, meta: dict | None = None) -> Path:
        truth = {k: np.stack(v) for k, v in self.truth.items() if len(v) == len(self.sensor_frames)}
        return write_recording(
            self.root,
            self.spec,
            self.sensor_frames,
            self.camera_frames,
            self.camera,
            self.started_utc,
            truth,
            meta if meta is not None else self.meta,
        )

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()


def _check_times(times: np.ndarray, what: str, where: Path) -> None:
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise ScanError(f"recording {where}: {what} {int(bad[0])} has no valid timestamp")
    step = np.diff(times)
    back = np.flatnonzero(step <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise ScanError(
            f"recording {where}: {what} {i} timestamp {times[i]:.6f} s is not after "
            f"{what} {i - 1} ({times[i - 1]:.6f} s); timestamps must increase"
        )


def load_recording(path: str | Path) -> Recording:
    """Read and validate a recording directory; raise ``ScanError`` naming the first problem.

    Checks: ``recording.json`` present and of this format/version, a valid scanner spec, sensor
    arrays of matching shapes, timestamps present, finite and strictly increasing (sensor frames
    and camera frames each), camera images present on disk.  NaN inside a sensor image is not a
    load error: the pipeline refuses that frame with a message and fuses the others.
    """
    root = Path(path)
    index = root / "recording.json"
    if not index.is_file():
        raise ScanError(f"{root} is not a complete RF recording (recording.json missing)")
    try:
        doc = json.loads(index.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ScanError(f"recording {root}: recording.json is not valid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != RECORDING_FORMAT:
        raise ScanError(f"recording {root}: not an {RECORDING_FORMAT} file")
    if doc.get("version") != RECORDING_VERSION:
        raise ScanError(f"recording {root}: version {doc.get('version')!r} is not {RECORDING_VERSION}")
    try:
        spec = ScannerSpec.from_dict(doc.get("scanner"))
        camera = Intrinsics.from_dict(doc["camera"]) if doc.get("camera") else None
    except MparError as e:
        raise ScanError(f"recording {root}: {e}") from None
    sensor_file = root / str((doc.get("sensor") or {}).get("file", "sensor.npz"))
    try:
        with np.load(sensor_file, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ScanError(f"recording {root}: sensor data {sensor_file.name} missing") from None
    except Exception as e:  # zip / pickle / format errors from numpy
        raise ScanError(f"recording {root}: sensor data {sensor_file.name} is corrupt ({e})") from None
    for k in ("timestamps_s", "images"):
        if k not in arrays:
            raise ScanError(f"recording {root}: sensor data lacks {k!r}")
    times = np.asarray(arrays["timestamps_s"], np.float64)
    images = arrays["images"]
    n = len(times)
    if times.ndim != 1 or images.shape != (n, *spec.shape):
        raise ScanError(
            f"recording {root}: sensor images have shape {images.shape}, expected ({n}, {spec.shape[0]}, {spec.shape[1]})"
        )
    if (doc.get("sensor") or {}).get("count", n) != n:
        raise ScanError(f"recording {root}: index says {doc['sensor']['count']} sensor frames, data has {n}")
    depth = arrays.get("depth_mm")
    if depth is not None and depth.shape != images.shape:
        raise ScanError(f"recording {root}: depth_mm has shape {depth.shape}, images {images.shape}")
    conf = arrays.get("confidence", np.ones(n, np.float32))
    if conf.shape != (n,):
        raise ScanError(f"recording {root}: confidence has shape {conf.shape}, expected ({n},)")
    _check_times(times, "sensor frame", root)
    sensor_frames = [
        SensorFrame(
            images[i].astype(np.float32), float(times[i]), None if depth is None else depth[i], float(conf[i])
        )
        for i in range(n)
    ]
    cams = []
    raw = doc.get("camera_frames", [])
    if not isinstance(raw, list):
        raise ScanError(f"recording {root}: camera_frames must be a list")
    for i, c in enumerate(raw):
        if not isinstance(c, dict) or c.get("t") is None:
            raise ScanError(f"recording {root}: camera frame {i} has no timestamp 't'")
        try:
            t = float(c["t"])
        except (TypeError, ValueError):
            raise ScanError(
                f"recording {root}: camera frame {i} timestamp {c['t']!r} is not a number"
            ) from None
        img_path = None
        if c.get("image"):
            img_path = root / str(c["image"])
            if not img_path.is_file():
                raise ScanError(f"recording {root}: camera frame {i} image {c['image']} missing")
        wall_pts = None
        if c.get("wall_points_px"):
            try:
                wall_pts = {
                    int(k): _mat_or_none(v, (4, 2), f"camera frame {i} wall tag {k}")
                    for k, v in c["wall_points_px"].items()
                }
            except (TypeError, ValueError, AttributeError):
                raise ScanError(f"recording {root}: camera frame {i} wall_points_px is malformed") from None
        cams.append(
            CameraRecord(
                t,
                img_path,
                _mat_or_none(
                    c.get("scanner_tag_px"), (4, 2), f"recording {root}: camera frame {i} scanner_tag_px"
                ),
                bool(c.get("tag_seen", True)),
                _mat_or_none(
                    c.get("camera_from_wall"), (3, 3), f"recording {root}: camera frame {i} camera_from_wall"
                ),
                _mat_or_none(
                    c.get("projector_from_camera"),
                    (3, 3),
                    f"recording {root}: camera frame {i} projector_from_camera",
                ),
                wall_pts,
            )
        )
    if cams:
        _check_times(np.array([c.timestamp_s for c in cams]), "camera frame", root)
    truth = {k[len("truth_") :]: v for k, v in arrays.items() if k.startswith("truth_")}
    return Recording(
        root, spec, sensor_frames, cams, camera, doc.get("started_utc"), truth, doc.get("meta") or {}
    )
