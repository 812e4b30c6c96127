"""The README's picture: the simulated camera's view of the tagged wall beside the projector
frame the session computed from it (the demo scene, the demo IFC model behind the wall).

    .venv/bin/python scripts/readme_picture.py            # writes docs/img/demo.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from mpar_addon.bim.overlay import provider_from_scene  # noqa: E402
from mpar_addon.fileio import atomic_write_image  # noqa: E402
from mpar_addon.rig import RigModel  # noqa: E402
from mpar_addon.scene import load_scene  # noqa: E402
from mpar_addon.session import ProjectionSession  # noqa: E402
from mpar_addon.sim.rig import SimSource  # noqa: E402


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 34), (32, 32, 32), -1)
    cv2.putText(out, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "demo.png"))
    ap.add_argument("--frame", type=int, default=120, help="which frame of the sweep to show")
    ap.add_argument("--width", type=int, default=1400, help="width of the picture in pixels")
    args = ap.parse_args()

    scene = load_scene(ROOT / "samples" / "demo_scene.json")
    rig = scene.rig or RigModel.default()
    session = ProjectionSession(
        scene.layout, scene.projector_size, scene.camera_intrinsics or rig.camera,
        provider_from_scene(scene), scene.session_config(),
    )  # fmt: skip
    source = SimSource(layout=scene.layout, rig=rig, frames=args.frame + 2, seed=0,
                       sim_options=dict(scene.sim))  # fmt: skip
    camera = projector = None
    for k, frame in enumerate(source):
        result = session.step(frame.image, frame.timestamp_s)
        source.observe_output(result.projector_frame)
        if k == args.frame:
            camera, projector = frame.image, result.projector_frame
            break
    if camera is None:
        raise SystemExit("readme_picture: the sweep ended before the frame asked for")
    h = 540
    cam = cv2.resize(camera, (round(camera.shape[1] * h / camera.shape[0]), h), interpolation=cv2.INTER_AREA)
    proj = cv2.resize(projector, (round(projector.shape[1] * h / projector.shape[0]), h),
                      interpolation=cv2.INTER_AREA)  # fmt: skip
    gap = np.full((h, 12, 3), 255, np.uint8)
    both = np.hstack([_label(cam, "camera on the projector: the tagged wall, lit"), gap,
                      _label(proj, "projector frame: the BIM content warped to the wall, markers")])  # fmt: skip
    scale = args.width / both.shape[1]
    both = cv2.resize(both, (args.width, round(both.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    atomic_write_image(args.out, both)
    print(f"readme_picture: wrote {args.out} ({both.shape[1]}x{both.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
