"""mpar_addon.bim.wall_face: the room-side face of an IfcWall as a wall frame, a wall in front of a model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpar_addon.bim.model import load_model
from mpar_addon.bim.wall_face import auto_wall_frame, wall_face
from mpar_addon.errors import IfcError

REPO = Path(__file__).resolve().parents[2]
SHARED_IFC = Path(__file__).resolve().parents[3] / "shared" / "ifc"
DEMO = REPO / "samples" / "demo_wall.ifc"
needs_shared = pytest.mark.skipif(
    not SHARED_IFC.is_dir(), reason=f"the shared real IFC models are not at {SHARED_IFC}"
)


@pytest.fixture(scope="module")
def demo():
    return load_model(DEMO, processes=1)


def _by_name(model, name):
    return next(e for e in model.elements if e.info.name == name)


@needs_shared
def test_ifc2x3_walls_and_a_wall_face():
    m = load_model(SHARED_IFC / "Duplex_A_20110907.ifc", classes=["IfcWall"], processes=2)
    assert m.schema == "IFC2X3" and len(m.elements) == m.counts["IfcWall"]["by_type"] == 57
    gid = m.elements[0].info.global_id
    face = wall_face(m, gid)
    assert 50 < face.thickness_mm < 600 and face.length_mm > 100 and face.height_mm > 100
    assert abs(face.frame.normal[2]) < 1e-9  # a vertical wall: horizontal normal, y up
    np.testing.assert_allclose(face.frame.y_axis, [0, 0, 1], atol=1e-9)


def test_demo_wall_face(demo):
    wall = demo.file.by_type("IfcWall")[0]
    face = wall_face(demo, wall.GlobalId)
    assert face.side == "-y"  # the services are at +y, so the room is at -y
    np.testing.assert_allclose(face.frame.origin_m, [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(face.frame.x_axis, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(face.frame.normal, [0, -1, 0], atol=1e-12)
    assert (face.thickness_mm, face.length_mm, face.height_mm) == pytest.approx((150.0, 4000.0, 2700.0))
    # the other side: the frame flips, origin at the other end's bottom corner of the back face
    back = wall_face(demo, wall.GlobalId, side="+y")
    np.testing.assert_allclose(back.frame.origin_m, [4.0, 0.15, 0.0], atol=1e-9)
    np.testing.assert_allclose(back.frame.normal, [0, 1, 0], atol=1e-12)
    assert wall_face(demo, "W-01 demo wall").global_id == wall.GlobalId  # by name too


def test_wall_errors(demo):
    with pytest.raises(IfcError, match="not found"):
        wall_face(demo, "0000000000000000000000")
    pipe = _by_name(demo, "P-CW-1").info.global_id
    with pytest.raises(IfcError, match="not an IfcWall"):
        wall_face(demo, pipe)
    with pytest.raises(IfcError, match="side"):
        wall_face(demo, "W-01 demo wall", side="left")


def test_auto_wall_frame(demo):
    frame, window = auto_wall_frame(demo)
    wall_mm = frame.to_wall_mm(np.vstack([e.vertices_m for e in demo.elements]))
    assert wall_mm[:, 2].max() == pytest.approx(0.0, abs=1e-9)  # touches the model, all behind
    assert wall_mm[:, 0].min() == pytest.approx(0.0, abs=1e-9) and wall_mm[:, 0].max() == pytest.approx(
        window[2]
    )
