"""mpar_addon.bim.provenance: digests of the silhouettes' inputs, and what changed."""

from __future__ import annotations

import numpy as np
import pytest

from mpar_addon.bim.model import ElementInfo, ElementMesh
from mpar_addon.bim.provenance import eye_digest, meshes_digest, stale_reasons, wall_digest


def _mesh(gid: str, offset=(0.0, 0.0, 0.0)) -> ElementMesh:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64) + offset
    return ElementMesh(ElementInfo(gid, "IfcPipeSegment"), v, np.array([[0, 1, 2]]))


def test_meshes_digest_sees_edits_not_noise_or_order():
    a, b = _mesh("A"), _mesh("B", (2.0, 0.0, 0.0))
    d = meshes_digest([a, b])
    assert len(d) == 16 and d == meshes_digest([b, a])  # order does not count
    f32 = ElementMesh(a.info, a.vertices_m.astype(np.float32).astype(np.float64) + 1e-9, a.faces)
    assert meshes_digest([f32, b]) == d  # float32 storage / rounding noise does not count
    assert meshes_digest([_mesh("A", (0.0, 0.0, 0.001)), b]) != d  # 1 mm moved
    assert meshes_digest([a]) != d and meshes_digest([]) != d  # an element gone
    assert meshes_digest([_mesh("C"), b]) != d  # another element in the same place
    with pytest.raises(ValueError, match=r"vertices_m must be \(V, 3\), got \(3, 2\)"):
        meshes_digest([type("Bad", (), {"info": a.info, "vertices_m": np.zeros((3, 2)), "faces": a.faces})()])


def test_wall_and_eye_digests():
    w = wall_digest([1.0, 2.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], (0.0, 0.0, 4400.0, 2800.0))
    assert w == wall_digest([1.0, 2.0, 1e-9], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], (0.0, 0.0, 4400.0, 2800.0))
    assert w != wall_digest([1.0, 2.001, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], (0.0, 0.0, 4400.0, 2800.0))
    assert w != wall_digest([1.0, 2.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], (0.0, 0.0, 4400.0, 2900.0))
    turned = np.array([np.cos(0.01), np.sin(0.01), 0.0])
    assert w != wall_digest([1.0, 2.0, 0.0], turned, [0.0, -1.0, 0.0], (0.0, 0.0, 4400.0, 2800.0))
    with pytest.raises(ValueError, match=r"window_mm must be \(4,\), got \(2,\)"):
        wall_digest([1.0, 2.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], (0.0, 0.0))
    e = eye_digest([1000.0, 1600.0, 2000.0])
    assert e == eye_digest([1000.001, 1600.0, 2000.0]) and e != eye_digest([1000.1, 1600.0, 2000.0])
    with pytest.raises(ValueError, match="NaN or inf"):
        eye_digest([np.nan, 0.0, 1.0])
    with pytest.raises(ValueError, match=r"eye_mm must be \(3,\)"):
        eye_digest([0.0, 1.0])


def test_stale_reasons():
    stamp = {"model": "a", "wall": "b", "depth": "1000"}
    assert stale_reasons(stamp, dict(stamp)) == []
    assert stale_reasons(stamp, {**stamp, "model": "x", "wall": "y"}) == [
        "the IFC elements changed (another import, or an element edited or moved)",
        "the wall moved or changed size",
    ]
    assert stale_reasons({**stamp, "eye": "e"}, {**stamp, "eye": "f"}) == ["the observer moved"]
    assert stale_reasons(stamp, {**stamp, "eye": "f"}) == ["the observer moved"]  # a key only on one side
