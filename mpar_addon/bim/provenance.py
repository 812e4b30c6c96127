"""What derived content (silhouettes) was computed from: short digests of its inputs.

A silhouette depends on the element meshes, the wall (its frame and the window of its face),
the eye (observer silhouettes) and the depth limit.  Each digest is 16 hex characters of
SHA-256 over the inputs *quantised* — lengths to 0.01 mm, directions to 1e-9 — so re-reading
the same scene (float32 meshes in Blender, float64 here) gives the same digest, and any change
a user can make by moving or editing an object gives another.  The tags are not an input: the
tags and the silhouettes are both placed in the wall frame, so moving a tag changes neither.

:func:`stale_reasons` compares a stored stamp with the current one and says what changed.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping

import numpy as np

__all__ = ["LENGTH_QUANTUM_MM", "meshes_digest", "wall_digest", "eye_digest", "stale_reasons"]

#: Lengths are compared on this grid (mm): finer than any edit, coarser than float32 noise at 100 m.
LENGTH_QUANTUM_MM = 0.01


def _h(*chunks: bytes) -> str:
    h = hashlib.sha256()
    for c in chunks:
        h.update(len(c).to_bytes(8, "little"))
        h.update(c)
    return h.hexdigest()[:16]


def _q(values, quantum: float) -> bytes:
    a = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"digest input has NaN or inf (shape {a.shape})")
    return np.round(a / quantum).astype(np.int64).tobytes()


def meshes_digest(meshes: Iterable) -> str:
    """Digest of element meshes (objects with ``info.global_id``, ``vertices_m`` ``(V, 3)`` world
    metres and ``faces`` ``(F, 3)``), in GlobalId order, so the order they come in does not count."""
    parts = []
    for m in sorted(meshes, key=lambda m: m.info.global_id):
        v = np.asarray(m.vertices_m, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices_m must be (V, 3), got {v.shape}")
        parts += [m.info.global_id.encode(), _q(v * 1000.0, LENGTH_QUANTUM_MM)]
        parts.append(np.asarray(m.faces, dtype=np.int64).tobytes())
    return _h(b"meshes", *parts)


def wall_digest(origin_m, x_axis, normal, window_mm) -> str:
    """Digest of the wall frame (origin ``(3,)`` m, unit ``x_axis`` and ``normal`` ``(3,)``) and the
    face's window ``(x0, y0, x1, y1)`` mm."""
    origin = np.asarray(origin_m, dtype=np.float64)
    axes = np.asarray([x_axis, normal], dtype=np.float64)
    if origin.shape != (3,) or axes.shape != (2, 3):
        raise ValueError(f"origin_m must be (3,) and the axes (3,), got {origin.shape} and {axes.shape}")
    window = np.asarray(window_mm, dtype=np.float64)
    if window.shape != (4,):
        raise ValueError(f"window_mm must be (4,), got {window.shape}")
    return _h(b"wall", _q(origin * 1000.0, LENGTH_QUANTUM_MM), _q(axes, 1e-9), _q(window, LENGTH_QUANTUM_MM))


def eye_digest(eye_mm) -> str:
    """Digest of an eye ``(3,)`` in wall mm (an observer's)."""
    eye = np.asarray(eye_mm, dtype=np.float64)
    if eye.shape != (3,):
        raise ValueError(f"eye_mm must be (3,), got {eye.shape}")
    return _h(b"eye", _q(eye, LENGTH_QUANTUM_MM))


_WHAT = {
    "model": "the IFC elements changed (another import, or an element edited or moved)",
    "wall": "the wall moved or changed size",
    "eye": "the observer moved",
    "depth": "the depth limit changed",
}


def stale_reasons(stamp: Mapping[str, str], current: Mapping[str, str]) -> list[str]:
    """What differs between the ``stamp`` stored with derived content and the ``current``
    digests of the same keys (``model``, ``wall``, ``eye``, ``depth``; a key in only one of
    them differs too), in that order; ``[]`` when it is up to date."""
    out = []
    for key in ("model", "wall", "eye", "depth"):
        if stamp.get(key) != current.get(key):
            out.append(_WHAT[key])
    extra = sorted((set(stamp) ^ set(current)) - set(_WHAT))
    out += [f"{k} changed" for k in extra]
    return out
