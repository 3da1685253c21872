"""Dataset layouts: the two benchmarks (MAD-Sim, NeRF-synthetic) and real captures
(nerfstudio / instant-ngp, COLMAP, NeuS; :mod:`.capture`).

MAD-Sim (one folder per object class)::

    <class>/transforms.json                  NeRF format: camera_angle_x, frames[file_path,
                                             transform_matrix]; cameras of train/good
    <class>/train/good/*.png                 defect-free training views
    <class>/test/<type>/*.png                <type> = good, Burrs, Missing, Stains (any name)
    <class>/ground_truth/<type>/<n>_mask.png masks of the defective test images
    <class>/test_poses.json                  optional: true test poses (written by core.synth)

NeRF-synthetic (one folder per scene)::

    <scene>/transforms_{train,val,test}.json  file_path like "./train/r_0" (no extension)

Images are paired with their poses by ``file_path``, never by sort order. A ``file_path``
is resolved relative to the JSON's folder, with or without a leading ``./`` and with or
without an image extension. RGBA images are composited onto white. Everything is resized on
load to the requested ``size`` (an int: the width, aspect kept; or ``(width, height)``) with
``cv2.INTER_AREA`` when shrinking, and each camera is scaled to match
(:meth:`core.geometry.Camera.scaled`). NeRF/Blender camera-to-world OpenGL matrices become
OpenCV world-to-camera matrices here, once (:meth:`core.geometry.Camera.from_nerf`).

Real captures (``detect_layout`` names them)::

    "capture"  <scene>/transforms.json without train/good/ (nerfstudio, instant-ngp)
    "colmap"   <scene>/sparse/0/ + images/ (:mod:`.colmap`)
    "neus"     <scene>/cameras_sphere.npz + image/ (:mod:`.neus`)

have no test split: every 8th view is held out as a good test view with its camera
(:func:`.capture.split_views`), the others train.

Problems with the data raise :class:`DatasetError` (a ``ValueError``) naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..geometry.camera import GL_TO_CV
from ..geometry.distortion import Distortion
from .capture import (
    CaptureFrame,
    Similarity,
    decode_with_alpha,
    finish_view,
    folder_mask,
    load_capture_view,
    look_at_similarity,
    split_views,
)
from .colmap import is_colmap, read_colmap
from .images import (
    DatasetError,
    PathLike,
    Size,
    list_images,
    load_rgb,
    read_mask,
    resize_array,
    target_size,
    to_tensor,
)
from .neus import is_neus, read_neus
from .transforms import Frame, frame_camera, frames_by_image, read_transforms, relative_name, resolve
from .views import GOOD, TestItem, View

NERF_SPLITS = ("train", "val", "test")
CAPTURE_LAYOUTS = ("capture", "colmap", "neus")


def _read_view(path: Path, fr: Frame, angle: float | None, size: Size, root: Path,
               masks: bool = True) -> View:
    """A frame of a ``transforms*.json``: its photo with the frame's camera, undistorted and
    masked (``mask_path``) like any capture."""
    rgb, alpha = decode_with_alpha(path)
    h0, w0 = rgb.shape[:2]
    cam = frame_camera(fr, angle, w0, h0, w0, h0, source=path)
    mask = None
    if fr.mask_path is not None:
        try:
            mask = resolve(root, fr.mask_path)
        except ValueError as e:
            raise DatasetError(f"{path}: mask_path: {e}") from None
        if mask is None:
            raise DatasetError(f"{path}: its mask_path {fr.mask_path!r} is not a file under "
                               f"{root}")
    else:
        mask = folder_mask(root, path)
    distortion = fr.lens.distortion if fr.lens is not None else Distortion()
    frame = CaptureFrame(path, cam, relative_name(path, root), distortion, mask)
    return finish_view(frame, rgb, alpha, size, masks)


def detect_layout(path: PathLike) -> str:
    """``"mad"`` (MAD-Sim class), ``"nerf"`` (NeRF-synthetic scene), or a capture:
    ``"capture"`` (nerfstudio / instant-ngp), ``"colmap"`` or ``"neus"``."""
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    if (root / "train" / "good").is_dir() and (root / "transforms.json").is_file():
        return "mad"
    if any((root / f"transforms_{s}.json").is_file() for s in NERF_SPLITS):
        return "nerf"
    if (root / "train" / "good").is_dir():
        return "mad"  # loading will report the missing transforms.json
    if is_neus(root):
        return "neus"
    if is_colmap(root):
        return "colmap"
    if (root / "transforms.json").is_file():
        return "capture"
    raise DatasetError(f"{root}: not a dataset folder: none of a MAD-Sim class (train/good/ + "
                       f"transforms.json), a NeRF-synthetic scene (transforms_train.json), a "
                       f"nerfstudio / instant-ngp capture (transforms.json), a COLMAP model "
                       f"(sparse/0/) or a NeuS scene (cameras_sphere.npz + image/)")


def load_mad_train(path: PathLike, size: Size = None) -> list[View]:
    """The views in ``<class>/train/good``, each with its pose from ``transforms.json``."""
    root = Path(path)
    tj = root / "transforms.json"
    good = root / "train" / "good"
    if not good.is_dir():
        raise DatasetError(f"{good}: training folder not found")
    if not tj.is_file():
        raise DatasetError(f"{tj}: not found (MAD-Sim keeps the training poses there)")
    angle, by_image = frames_by_image(tj)
    images = list_images(good)
    if not images:
        raise DatasetError(f"{good}: no images")
    views = []
    for p in images:
        fr = by_image.get(p.resolve())
        if fr is None:
            raise DatasetError(f"{p}: no frame in {tj} has this image (its pose is missing)")
        views.append(_read_view(p, fr, angle, size, root))
    return views


def load_nerf_split(path: PathLike, split: str, size: Size = None) -> list[View]:
    """The frames of ``transforms_<split>.json`` in file order, with their images."""
    root = Path(path)
    tj = root / f"transforms_{split}.json"
    angle, by_image = frames_by_image(tj)
    if not by_image:
        raise DatasetError(f"{tj}: no frames")
    frames = sorted(by_image.items(), key=lambda kv: kv[1].index)
    return [_read_view(p, fr, angle, size, root) for p, fr in frames]


def capture_similarity(path: PathLike) -> Similarity | None:
    """How a COLMAP or nerfstudio capture's world becomes the model's (centred on what the
    cameras look at, a median camera distance of 3; from the cameras alone), ``None`` for
    the other layouts (NeuS is normalised by its ``scale_mat``; the benchmarks already are)."""
    root = Path(path)
    layout = detect_layout(root)
    if layout == "colmap":
        return look_at_similarity([f.camera.world_to_cam for f in read_colmap(root)])
    if layout == "capture":
        _, frames = read_transforms(root / "transforms.json")
        if not frames:
            raise DatasetError(f"{root / 'transforms.json'}: no frames")
        return look_at_similarity([np.linalg.inv(f.matrix @ GL_TO_CV.numpy()) for f in frames])
    return None


def load_capture(path: PathLike, size: Size = None, masks: bool = True) -> list[View]:
    """Every view of a real capture (nerfstudio, COLMAP or NeuS), in the capture's order,
    in the model's frame (:func:`capture_similarity`); ``masks=False`` leaves the photos
    whole (a scene model)."""
    root = Path(path)
    layout = detect_layout(root)
    if layout == "neus":
        return [load_capture_view(f, size, masks) for f in read_neus(root)]
    if layout == "colmap":
        views = [load_capture_view(f, size, masks) for f in read_colmap(root)]
    elif layout == "capture":
        tj = root / "transforms.json"
        angle, by_image = frames_by_image(tj)
        if not by_image:
            raise DatasetError(f"{tj}: no frames")
        frames = sorted(by_image.items(), key=lambda kv: kv[1].index)
        views = [_read_view(p, fr, angle, size, root, masks) for p, fr in frames]
    else:
        raise DatasetError(f"{root}: a {layout} dataset, not a capture")
    sim = capture_similarity(root)
    return [View(v.image, sim.camera(v.camera), v.name) for v in views]


def load_train_views(path: PathLike, size: Size = None, masks: bool = True) -> list[View]:
    """Posed defect-free training views of any layout (MAD train/good, NeRF train, a
    capture's views but every 8th; ``masks=False`` leaves a capture's photos whole)."""
    layout = detect_layout(path)
    if layout == "mad":
        return load_mad_train(path, size)
    if layout in CAPTURE_LAYOUTS:
        return split_views(load_capture(path, size, masks))[0]
    return load_nerf_split(path, "train", size)


def _mask_path(root: Path, defect_type: str, image: Path) -> Path:
    gt = root / "ground_truth" / defect_type
    for name in (f"{image.stem}_mask{image.suffix}", f"{image.stem}_mask.png",
                 f"{image.stem}{image.suffix}", f"{image.stem}.png"):
        if (gt / name).is_file():
            return gt / name
    return gt / f"{image.stem}_mask.png"


def load_mad_test(path: PathLike, size: Size = None) -> list[TestItem]:
    """Every image under ``<class>/test/<type>/``: label 0 for ``good`` and 1 for any other
    folder, with its mask from ``ground_truth/<type>/<n>_mask.png`` (all False for good).
    ``camera`` comes from ``test_poses.json`` when that file exists (else ``None``)."""
    root = Path(path)
    test = root / "test"
    if not test.is_dir():
        raise DatasetError(f"{test}: test folder not found")
    poses: dict = {}
    angle = 0.0
    if (root / "test_poses.json").is_file():
        angle, poses = frames_by_image(root / "test_poses.json")
    types = sorted((d for d in test.iterdir() if d.is_dir() and not d.name.startswith(".")),
                   key=lambda d: (d.name.lower() != GOOD, d.name))
    items = []
    for folder in types:
        label = 0 if folder.name.lower() == GOOD else 1
        for p in list_images(folder):
            img = load_rgb(p)
            h0, w0 = img.shape[:2]
            w, h = target_size(w0, h0, size)
            if label:
                mp = _mask_path(root, folder.name, p)
                if not mp.is_file():
                    raise DatasetError(f"{p}: defective test image without a mask "
                                       f"(expected {mp})")
                mask = read_mask(mp, (h0, w0), (w, h))
            else:
                mask = torch.zeros(1, h, w, dtype=torch.bool)
            fr = poses.get(p.resolve())
            cam = frame_camera(fr, angle, w0, h0, w, h) if fr is not None else None
            items.append(TestItem(to_tensor(resize_array(img, w, h)), label, folder.name, mask,
                                  relative_name(p, root), cam))
    if not items:
        raise DatasetError(f"{test}: no test images")
    return items


def load_nerf_test(path: PathLike, size: Size = None, split: str = "test") -> list[TestItem]:
    """A NeRF split as defect-free test items with their true cameras (pose benchmarks)."""
    return [TestItem(v.image, 0, GOOD, torch.zeros(1, *v.image.shape[1:], dtype=torch.bool),
                     v.name, v.camera) for v in load_nerf_split(path, split, size)]


def load_test_items(path: PathLike, size: Size = None, masks: bool = True) -> list[TestItem]:
    """Test items of any layout (MAD test/, the NeRF test split, a capture's every 8th view
    as a good view with its camera; whole photos with ``masks=False``)."""
    layout = detect_layout(path)
    if layout == "mad":
        return load_mad_test(path, size)
    if layout in CAPTURE_LAYOUTS:
        return split_views(load_capture(path, size, masks))[1]
    return load_nerf_test(path, size)


def seed_points(path: PathLike, points: PathLike | None = None) -> torch.Tensor | None:
    """A seed point cloud ``[N, 3]`` for the dataset at ``path`` in the model's frame:
    ``points`` (a ``.ply`` or a COLMAP model folder, in the capture's world) when given,
    else a COLMAP capture's own ``points3D`` (``None`` when it has none, and for the
    other layouts)."""
    from .colmap import read_colmap_points
    from .points import read_points

    root = Path(path)
    if points is not None:
        xyz = read_points(points)
    elif detect_layout(root) == "colmap":
        xyz = read_colmap_points(root)[0]
        if len(xyz) == 0:
            return None
    else:
        return None
    sim = capture_similarity(root)
    if sim is not None:
        xyz = sim.points(xyz)
    return torch.from_numpy(np.ascontiguousarray(xyz, np.float32))
