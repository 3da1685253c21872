"""Issue 13: DTU scan 37 (NeuS layout) written again as a nerfstudio capture and as a COLMAP
text model, to train and inspect the same real photos through every reader.

    python bench/issue13_dtu_formats.py ../shared/data/dtu_scan37 OUT

writes ``OUT/nerfstudio`` (``transforms.json``: per-file ``fl_x, fl_y, cx, cy, w, h``,
``camera_model`` PINHOLE, a ``mask_path`` per frame) and ``OUT/colmap`` (``sparse/0`` as
text, ``images/``, ``masks/``), both in DTU's normalised world (NeuS's scale_mat)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry.camera import GL_TO_CV
from core.io.neus import read_neus


def main(src: str, out: str) -> None:
    frames = read_neus(Path(src))
    ns, cm = Path(out) / "nerfstudio", Path(out) / "colmap"
    for d in (ns / "images", ns / "masks", cm / "images", cm / "masks", cm / "sparse" / "0"):
        d.mkdir(parents=True, exist_ok=True)
    c = frames[0].camera
    meta = {"fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": c.width, "h": c.height,
            "camera_model": "PINHOLE", "frames": []}
    images = []
    for i, f in enumerate(frames):
        name = f"{i:06d}.png"
        for root in (ns, cm):
            shutil.copy(f.image, root / "images" / name)
            shutil.copy(f.mask, root / "masks" / name)
        w2c = f.camera.world_to_cam.double().numpy()
        c2w_gl = np.linalg.inv(w2c) @ GL_TO_CV.numpy()
        meta["frames"].append({"file_path": f"images/{name}", "mask_path": f"masks/{name}",
                               "transform_matrix": c2w_gl.tolist()})
        x, y, z, w = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        t = w2c[:3, 3]
        images += [f"{i + 1} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]} 1 {name}", ""]
    (ns / "transforms.json").write_text(json.dumps(meta, indent=1))
    (cm / "sparse/0/cameras.txt").write_text(
        f"1 PINHOLE {c.width} {c.height} {c.fx} {c.fy} {c.cx} {c.cy}\n")
    (cm / "sparse/0/images.txt").write_text("\n".join(images) + "\n")
    (cm / "sparse/0/points3D.txt").write_text("")
    print(f"wrote {ns} and {cm}: {len(frames)} views")


if __name__ == "__main__":
    main(*sys.argv[1:3])
