"""Reader for the Micro-GPS ground image database layout (SPEC section 1).

A dataset is a folder of texture folders::

    DATA/<texture>/database.txt, database/, <seq>.test, <seq>/, <seq>.txt, calibration.json, splits.json

Everything is read eagerly except pixels: images are only opened (header) to check that
they exist, are 8-bit and share one size, and decoded on demand by ``Texture.load_image``.
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from groundret.data.pose_files import PoseList, read_image_list, read_pose_file
from groundret.io import read_text_lines
from groundret.errors import InputError

IMAGE_SUFFIXES = (".png", ".pgm", ".jpg", ".jpeg", ".tif", ".tiff")
DEFAULT_MM_PER_PX = 1.0


# ----------------------------------------------------------------------------- images
def image_header(path: Path) -> tuple[int, int, str]:
    """(width, height, mode) from the file header, without decoding the pixels."""
    from PIL import Image, UnidentifiedImageError

    try:
        if path.stat().st_size == 0:
            raise InputError(path, "image file is empty (0 bytes)")
        with Image.open(path) as im:
            return im.size[0], im.size[1], im.mode
    except FileNotFoundError:
        raise InputError(path, "listed image is missing") from None
    except IsADirectoryError:
        raise InputError(path, "listed image is a folder") from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise InputError(path, f"image is unreadable ({type(exc).__name__})") from None


_EIGHT_BIT_MODES = {"L", "P", "RGB", "RGBA", "LA", "CMYK", "YCbCr", "1"}


def load_gray(path: str | Path) -> np.ndarray:
    """Decode an image file to an (H, W) uint8 gray array (color is converted)."""
    import cv2

    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise InputError(path, "listed image is missing") from None
    except OSError as exc:
        raise InputError(path, f"cannot read image ({exc.strerror or exc})") from None
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise InputError(path, "image is unreadable or truncated")
    if image.dtype != np.uint8:
        raise InputError(path, f"image is {image.dtype.itemsize * 8}-bit; expected 8-bit gray or color")
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    return np.ascontiguousarray(image)


# ----------------------------------------------------------------------------- dataset model
@dataclass(frozen=True)
class ImageSequence:
    """A query sequence: its image paths and, where a ``<name>.txt`` exists, their poses (N,3,3)."""

    name: str
    paths: tuple[str, ...]
    poses: np.ndarray | None
    is_test: bool

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def has_poses(self) -> bool:
        return self.poses is not None


@dataclass(frozen=True)
class Texture:
    """One texture folder: its reference map, query sequences and calibration."""

    name: str
    root: Path
    database: PoseList
    sequences: dict[str, ImageSequence]
    mm_per_px: float
    image_size: tuple[int, int]  # (W, H) of every image of the texture
    calibrated: bool = True

    def load_image(self, rel: str) -> np.ndarray:
        """Decode one image of this texture to (H, W) uint8 gray, checking its size."""
        image = load_gray(self.root / rel)
        if (image.shape[1], image.shape[0]) != self.image_size:
            raise InputError(self.root / rel, f"image is {image.shape[1]}x{image.shape[0]}, the texture's images are {self.image_size[0]}x{self.image_size[1]}")
        return image

    @property
    def test_sequences(self) -> list[str]:
        return [n for n, s in self.sequences.items() if s.is_test]

    @property
    def train_sequences(self) -> list[str]:
        return [n for n, s in self.sequences.items() if not s.is_test]

    def fingerprint(self) -> str:
        """A key that changes when the map, the sequences or any listed image file changes."""
        digest = self._digest(())
        digest.update(self.database.poses.tobytes())
        files = list(self.database.paths)
        for name in sorted(self.sequences):
            seq = self.sequences[name]
            digest.update(name.encode())
            if seq.poses is not None:
                digest.update(seq.poses.tobytes())
            files.extend(seq.paths)
        self._add_files(digest, files)
        return digest.hexdigest()[:24]

    def map_fingerprint(self) -> str:
        """A key that changes when the map changes (its poses or a reference image file), and not
        when a query sequence is added or changed: the key of what is computed from the map alone."""
        digest = self._digest(self.database.paths)
        digest.update(self.database.poses.tobytes())
        return digest.hexdigest()[:24]

    def files_fingerprint(self, paths: Iterable[str]) -> str:
        """A key that changes when one of the image files ``paths`` changes (its size or time):
        the key of per-image results, which no other file of the texture changes."""
        return self._digest(paths).hexdigest()[:24]

    def _digest(self, paths: Iterable[str]) -> Any:
        digest = hashlib.sha256()
        digest.update(self.name.encode())
        digest.update(repr(self.image_size).encode())
        self._add_files(digest, paths)
        return digest

    def _add_files(self, digest: Any, paths: Iterable[str]) -> None:
        for rel in paths:
            stat = (self.root / rel).stat()
            digest.update(f"{rel}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())


@dataclass(frozen=True)
class Dataset:
    root: Path
    textures: dict[str, Texture] = field(default_factory=dict)

    def __getitem__(self, name: str) -> Texture:
        return self.textures[name]

    def select(self, names: Iterable[str] | None) -> list[Texture]:
        if names is None:
            return list(self.textures.values())
        out = []
        for name in names:
            if name not in self.textures:
                known = ", ".join(sorted(self.textures)) or "none"
                raise InputError(self.root, f"no texture named {name!r} (textures here: {known})")
            out.append(self.textures[name])
        return out


def _read_json_object(path: Path) -> dict:
    lines = read_text_lines(path)
    try:
        obj = json.loads("\n".join(lines))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"invalid JSON ({exc.msg})", line=exc.lineno) from None
    if not isinstance(obj, dict):
        raise InputError(path, "expected a JSON object")
    return obj


def read_calibration(path: Path) -> float:
    obj = _read_json_object(path)
    value = obj.get("mm_per_px")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InputError(path, "\"mm_per_px\" must be a positive finite number")
    return float(value)


def read_splits(path: Path, sequence_names: Iterable[str]) -> dict[str, bool]:
    """splits.json -> {sequence: is_test}."""
    obj = _read_json_object(path)
    names = set(sequence_names)
    out: dict[str, bool] = {}
    for key, is_test in (("train", False), ("test", True)):
        value = obj.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise InputError(path, f"\"{key}\" must be a list of sequence names")
        for seq in value:
            if seq not in names:
                raise InputError(path, f"\"{key}\" names sequence {seq!r}, which has no {seq}.test file")
            if seq in out:
                raise InputError(path, f"sequence {seq!r} is in both train and test")
            out[seq] = is_test
    return out


def _warn(message: str) -> None:
    print(f"groundret: warning: {message}", file=sys.stderr)


def load_texture(root: str | Path, check_images: bool = True) -> Texture:
    """Read one texture folder. With ``check_images`` every listed image's header is read."""
    root = Path(root)
    database = read_pose_file(root / "database.txt")
    sequence_files = sorted(p for p in root.glob("*.test") if p.is_file())
    names = [p.stem for p in sequence_files]
    split_file = root / "splits.json"
    splits = read_splits(split_file, names) if split_file.exists() else {}
    sequences: dict[str, ImageSequence] = {}
    for test_file in sequence_files:
        name = test_file.stem
        paths = read_image_list(test_file)
        pose_file = root / f"{name}.txt"
        poses = None
        if pose_file.exists():
            listed = read_pose_file(pose_file)
            lookup = dict(zip(listed.paths, listed.poses))
            missing = [p for p in paths if p not in lookup]
            if missing:
                raise InputError(pose_file, f"has no pose for {missing[0]!r} listed in {test_file.name} ({len(missing)} missing)")
            poses = np.stack([lookup[p] for p in paths])
        is_test = splits.get(name, name.startswith("test")) if split_file.exists() else name.startswith("test")
        sequences[name] = ImageSequence(name, paths, poses, is_test)
    calib = root / "calibration.json"
    if calib.exists():
        mm_per_px, calibrated = read_calibration(calib), True
    else:
        mm_per_px, calibrated = DEFAULT_MM_PER_PX, False
        _warn(f"{calib} not found; using mm_per_px = {DEFAULT_MM_PER_PX}")
    size = _check_sizes(root, database, sequences) if check_images else _first_size(root, database)
    return Texture(root.name, root, database, sequences, mm_per_px, size, calibrated)


def _first_size(root: Path, database: PoseList) -> tuple[int, int]:
    w, h, _ = image_header(root / database.paths[0])
    return (w, h)


def _check_sizes(root: Path, database: PoseList, sequences: dict[str, ImageSequence]) -> tuple[int, int]:
    size: tuple[int, int] | None = None
    first = ""
    rels = list(database.paths) + [p for s in sequences.values() for p in s.paths]
    for rel in rels:
        path = root / rel
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            raise InputError(path, f"unsupported image type {path.suffix!r} (use {', '.join(IMAGE_SUFFIXES)})")
        w, h, mode = image_header(path)
        if mode not in _EIGHT_BIT_MODES:
            raise InputError(path, f"image mode {mode} is not 8-bit gray or color")
        if size is None:
            size, first = (w, h), rel
        elif (w, h) != size:
            raise InputError(path, f"image is {w}x{h} but {first} is {size[0]}x{size[1]}; all images of a texture must share one size")
    assert size is not None
    return size


def is_texture_folder(path: Path) -> bool:
    return path.is_dir() and (path / "database.txt").is_file()


def load_dataset(root: str | Path, textures: Iterable[str] | None = None, check_images: bool = True) -> Dataset:
    """Read a dataset folder (or a single texture folder) into a ``Dataset``.

    Args:
        root: the DATA folder holding texture folders; a texture folder itself also works.
        textures: names to load (default: every folder with a database.txt).
    """
    root = Path(root)
    if not root.exists():
        raise InputError(root, "dataset folder not found")
    if not root.is_dir():
        raise InputError(root, "is not a folder")
    if is_texture_folder(root):
        folders = {root.name: root}
    else:
        folders = {p.name: p for p in sorted(root.iterdir()) if is_texture_folder(p)}
    if not folders:
        raise InputError(root, "no texture folders here (a texture folder holds a database.txt)")
    wanted = list(folders) if textures is None else list(textures)
    for name in wanted:
        if name not in folders:
            raise InputError(root, f"no texture named {name!r} (textures here: {', '.join(folders)})")
    return Dataset(root, {name: load_texture(folders[name], check_images) for name in wanted})


def parse_name_list(text: str | None) -> list[str] | None:
    """``"a,b"`` -> ``["a", "b"]``; None stays None."""
    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    return names or None


def resolve_sequences(texture: Texture, sequence: str | None) -> list[ImageSequence]:
    """The sequences a command works on: the named one, or the evaluation sequences."""
    if sequence is not None:
        if sequence not in texture.sequences:
            known = ", ".join(texture.sequences) or "none"
            raise InputError(texture.root, f"no sequence named {sequence!r} (sequences here: {known})")
        return [texture.sequences[sequence]]
    return [texture.sequences[n] for n in texture.test_sequences]
