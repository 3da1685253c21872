"""Training uploads: from a multipart form to a validated dataset folder on disk.

Two ways to send the data:

* ``images`` (repeated file field) and ``transforms`` (a NeRF/MAD ``transforms`` JSON, as
  a file or a text field). Each frame's ``file_path`` is paired with the upload of the same
  name (the same relative path, or failing that the same file name), with or without an
  extension. The folder is staged in the NeRF layout: ``transforms_train.json`` and each
  image at its frame's ``file_path``.
* ``archive``: one zip or tar (optionally gzip, bzip2 or xz) of a MAD-Sim class folder or a
  NeRF-synthetic scene folder, at its top or one or more folders down.

The staged folder is then read with :func:`core.io.load_train_views` exactly as the
worker will read it, so that every problem with the data is a 422 now rather than a failed
job later. Archives are unpacked defensively: no absolute paths, no ``..``, no links or
devices, and limits on the number of files and on the unpacked size.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from core.io.images import IMAGE_EXTS
from core.io.jsonio import parse_json
from core.io.transforms import frame_key, relative_path

from ..settings import Settings
from .errors import BadInput, DomainError, TooLarge, UnsupportedMedia
from .images import check_image

ZIP_METHODS = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)  # bounded-memory decompression
ARCHIVE_SUFFIXES = (".tar.gz", ".tar.bz2", ".tar.xz", ".tgz", ".tbz2", ".txz", ".tar", ".zip")
_PRODUCT_CHARS = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass
class StagedData:
    root: Path  # the dataset folder (MAD or NeRF layout)
    source: str  # "images" | "archive"
    product_hint: str | None


def product_from_name(name: str | None) -> str | None:
    """A product name made from a folder or file name, or ``None``."""
    if not name:
        return None
    s = _PRODUCT_CHARS.sub("-", name).strip("-._")[:64]
    return s if s and s[0].isalnum() else None


# --- images + transforms ------------------------------------------------------------------
def _safe_rel(path: str, what: str) -> PurePosixPath:
    try:
        return relative_path(path)
    except ValueError as exc:
        raise BadInput(f"{what}: {exc}", kind="invalid-poses") from None


def parse_transforms(raw: bytes | str) -> dict:
    try:
        meta = parse_json(raw)
    except ValueError as exc:
        raise BadInput(f"transforms: {exc}", kind="invalid-poses") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise BadInput("transforms: expected a JSON object with camera_angle_x and a "
                        "'frames' list (NeRF/MAD transforms format)", kind="invalid-poses")
    for i, fr in enumerate(meta["frames"]):
        if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
            raise BadInput(f"transforms: frame {i} has no file_path string",
                            kind="invalid-poses")
        _safe_rel(fr["file_path"], f"transforms: frame {i}")
    return meta


def stage_images(meta: dict, uploads: list[tuple[str, bytes]], dest: Path,
                 settings: Settings) -> StagedData:
    """Pair ``uploads`` ``(filename, bytes)`` with the frames of ``meta`` and write the
    NeRF-layout folder ``dest``."""
    frames = meta["frames"]
    names: dict[str, int] = {}
    for k, (name, data) in enumerate(uploads):
        if not name:
            raise BadInput(f"images[{k}]: the file part has no filename; the filename "
                            f"pairs it with its frame in transforms", kind="invalid-images")
        check_image(data, name, min_side=settings.min_image_side,
                    max_pixels=settings.max_image_pixels)
        key = frame_key(name)
        if key in names:
            raise BadInput(f"images: two uploads are named {name!r}", kind="invalid-images")
        names[key] = k
    by_base: dict[str, list[str]] = {}
    for key in names:
        by_base.setdefault(PurePosixPath(key).name, []).append(key)

    paired: dict[int, int] = {}  # frame index -> upload index
    for i, fr in enumerate(frames):
        key = frame_key(fr["file_path"])
        if key in names:
            paired[i] = names[key]
            continue
        base = by_base.get(PurePosixPath(key).name, [])
        if len(base) == 1:
            paired[i] = names[base[0]]
        elif len(base) > 1:
            raise BadInput(f"transforms: frame {i} ({fr['file_path']!r}) matches several "
                            f"uploads by file name ({', '.join(base)}); send them with their "
                            f"relative paths", kind="invalid-images")
        else:
            raise BadInput(f"transforms: frame {i} ({fr['file_path']!r}) has no uploaded "
                            f"image (send it in an 'images' part named like its file_path)",
                            kind="missing-images")
    used = {}
    for i, k in paired.items():
        if k in used:
            raise BadInput(f"images: {uploads[k][0]!r} is the image of frames {used[k]} and "
                            f"{i}", kind="invalid-images")
        used[k] = i
    unposed = [uploads[k][0] for k in range(len(uploads)) if k not in used]
    if unposed:
        more = f" and {len(unposed) - 3} more" if len(unposed) > 3 else ""
        raise BadInput(f"images without a pose in transforms: "
                        f"{', '.join(map(repr, unposed[:3]))}{more}", kind="missing-poses")

    dest.mkdir(parents=True)
    for i, fr in enumerate(frames):
        rel = _safe_rel(fr["file_path"], f"transforms: frame {i}")
        name, data = uploads[paired[i]]
        if rel.suffix.lower() not in IMAGE_EXTS:
            rel = rel.with_name(rel.name + (".png" if data.startswith(b"\x89PNG") else ".jpg"))
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
    (dest / "transforms_train.json").write_text(json.dumps(meta))
    return StagedData(dest, "images", None)


# --- archives ------------------------------------------------------------------------------
def archive_kind(head: bytes) -> str | None:
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return "zip"
    if head.startswith(b"\x1f\x8b") or head.startswith(b"BZh") \
            or head.startswith(b"\xfd7zXZ\x00") or head[257:262] == b"ustar":
        return "tar"
    return None


def _member_rel(name: str) -> PurePosixPath | None:
    """The member's safe relative path, ``None`` to skip it; raises on an unsafe one."""
    p = name.replace("\\", "/")
    rel = PurePosixPath(p)
    if rel.is_absolute() or ".." in rel.parts or re.match(r"^[A-Za-z]:", p):
        raise BadInput(f"archive: member {name!r} points outside the archive",
                        kind="invalid-archive")
    parts = [q for q in rel.parts if q not in ("", ".")]
    if not parts or parts[0] == "__MACOSX" or any(q.startswith("._") for q in parts):
        return None
    return PurePosixPath(*parts)


class _Budget:
    def __init__(self, settings: Settings):
        self.files_left = settings.max_files
        self.bytes_left = settings.max_extracted_bytes
        self.limit = settings.max_extracted_bytes

    def file(self, name: str) -> None:
        self.files_left -= 1
        if self.files_left < 0:
            raise TooLarge("archive holds more files than the limit", kind="archive-too-large")

    def declared(self, name: str, size: int) -> None:
        """Refuse a member whose declared size alone would break the budget, before any
        of it is unpacked."""
        if size > self.bytes_left:
            raise TooLarge(f"archive member {name!r} declares {size} bytes; the archive may "
                           f"unpack to at most {self.limit // (1024 * 1024)} MiB",
                           kind="archive-too-large")

    def take(self, n: int) -> None:
        self.bytes_left -= n
        if self.bytes_left < 0:
            raise TooLarge(f"archive unpacks to more than {self.limit // (1024 * 1024)} "
                               f"MiB", kind="archive-too-large")


def _copy(src, target: Path, budget: _Budget) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target, "wb") as out:
        while True:
            chunk = src.read(1 << 20)
            if not chunk:
                break
            budget.take(len(chunk))
            out.write(chunk)


def extract_archive(fileobj, filename: str | None, dest: Path, settings: Settings) -> StagedData:
    """Unpack an uploaded archive under ``dest`` and find the dataset folder in it."""
    fileobj.seek(0)
    head = fileobj.read(512)
    fileobj.seek(0)
    kind = archive_kind(head)
    if kind is None:
        raise UnsupportedMedia(f"archive {filename or ''!r}: not a zip or tar archive "
                          f"(tar may be gzip, bzip2 or xz compressed)")
    out = dest / "unpacked"
    out.mkdir(parents=True)
    budget = _Budget(settings)
    try:
        if kind == "zip":
            with zipfile.ZipFile(fileobj) as zf:
                for info in zf.infolist():
                    rel = _member_rel(info.filename)
                    if rel is None or info.is_dir():
                        continue
                    mode = (info.external_attr >> 16) & 0o170000
                    if mode and mode != 0o100000:  # symlinks and other non-regular files
                        raise BadInput(f"archive: member {info.filename!r} is not a regular "
                                        f"file", kind="invalid-archive")
                    if info.compress_type not in ZIP_METHODS:
                        # bzip2 and LZMA members are unpacked without a cap on memory
                        raise UnsupportedMedia(f"archive: member {info.filename!r} uses "
                                               f"compression method {info.compress_type}; "
                                               f"send a zip with stored or deflated members, "
                                               f"or a tar")
                    budget.file(info.filename)
                    budget.declared(info.filename, info.file_size)
                    with zf.open(info) as src:
                        _copy(src, out / rel, budget)
        else:
            with tarfile.open(fileobj=fileobj, mode="r:*") as tf:
                for member in tf:
                    rel = _member_rel(member.name)
                    if rel is None or member.isdir():
                        continue
                    if not member.isfile():
                        raise BadInput(f"archive: member {member.name!r} is not a regular "
                                        f"file (links and devices are refused)",
                                        kind="invalid-archive")
                    budget.file(member.name)
                    budget.declared(member.name, member.size)
                    src = tf.extractfile(member)
                    if src is None:
                        continue
                    with src:
                        _copy(src, out / rel, budget)
    except DomainError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, tarfile.TarError, EOFError, OSError,
            ValueError, NotImplementedError, RuntimeError) as exc:
        raise BadInput(f"archive {filename or ''!r} is damaged or truncated "
                        f"({type(exc).__name__}: {exc})", kind="invalid-archive") from exc

    root = find_dataset(out)
    if root is None:
        raise BadInput("archive: no dataset folder inside; expected a MAD-Sim class folder "
                        "(transforms.json + train/good/), a NeRF-synthetic scene "
                        "(transforms_train.json + its images), or a capture (a nerfstudio "
                        "transforms.json, a COLMAP sparse/0/, a NeuS cameras_sphere.npz)",
                        kind="invalid-archive")
    hint = root.name if root != out else _stem(filename)
    data = dest / "data"
    os.replace(root, data)
    if out.exists():
        shutil.rmtree(out, ignore_errors=True)
    return StagedData(data, "archive", product_from_name(hint))


def _stem(filename: str | None) -> str | None:
    if not filename:
        return None
    name = PurePosixPath(filename.replace("\\", "/")).name
    for suffix in ARCHIVE_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return PurePosixPath(name).stem


def find_dataset(top: Path, max_depth: int = 4) -> Path | None:
    """The shallowest folder under ``top`` in a dataset layout: MAD-Sim, NeRF-synthetic, or
    a capture (nerfstudio ``transforms.json``, COLMAP ``sparse/``, NeuS)."""
    from core.io.colmap import is_colmap
    from core.io.neus import is_neus

    level = [top]
    for _ in range(max_depth + 1):
        for d in level:
            if (d / "transforms.json").is_file() or (d / "transforms_train.json").is_file() \
                    or is_neus(d) or is_colmap(d):
                return d
        level = sorted(c for d in level for c in d.iterdir()
                       if c.is_dir() and not c.name.startswith("."))
        if not level:
            return None
    return None


# --- validation ---------------------------------------------------------------------------
VALIDATION_WIDTH = 64  # views are checked at this width: the checks hold, the memory stays small


def validate_views(root: Path, min_views: int) -> tuple[int, int]:
    """Read the staged folder as the worker will (at :data:`VALIDATION_WIDTH`, so that a
    small upload cannot cost gigabytes); :class:`BadInput` on any problem. Returns the
    number of views and the width of the images as uploaded."""
    from core.io import DatasetError, load_train_views, read_image

    size = VALIDATION_WIDTH
    try:
        views = load_train_views(root, size)
    except DatasetError as exc:
        raise BadInput(_relative(str(exc), root), kind="invalid-dataset") from exc
    if len(views) < min_views:
        raise BadInput(f"too few views: {len(views)} posed images; training needs at least "
                        f"{min_views}", kind="too-few-views")
    first = views[0]
    for v in views[1:]:
        if v.image.shape != first.image.shape:
            raise BadInput(f"images differ in shape: {v.name} is {_shape(v)} and "
                            f"{first.name} is {_shape(first)} at the width {size}; "
                            f"every view must have the same aspect ratio",
                            kind="invalid-image-size")
    try:
        width = int(read_image(root / first.name).shape[2])
    except DatasetError as exc:
        raise BadInput(_relative(str(exc), root), kind="invalid-dataset") from exc
    return len(views), width


def _shape(v) -> str:
    return f"{v.image.shape[2]}x{v.image.shape[1]}"


def _relative(message: str, root: Path) -> str:
    return message.replace(f"{root}{os.sep}", "").replace(str(root), "dataset")
