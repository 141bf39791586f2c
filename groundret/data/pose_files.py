"""Pose files and image lists of the Micro-GPS layout (SPEC section 1): read and write.

``database.txt`` and ``<seq>.txt`` alternate an image path line and a pose line (9 numbers
of a 3x3 matrix row-major, or 6 numbers HD-Ground style); ``<seq>.test`` lists one image
path a line. Paths stay relative to the texture folder; errors name file and line.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from groundret.errors import InputError
from groundret.io import atomic_write, read_text_lines


def parse_pose_numbers(text: str, path: Path | str, line: int) -> np.ndarray:
    """One pose line -> 3x3 float64 matrix (9 numbers row-major, or 6 numbers HD-Ground style)."""
    parts = text.replace(",", " ").split()
    if len(parts) not in (6, 9):
        raise InputError(path, f"pose line has {len(parts)} numbers, expected 9 (3x3 matrix) or 6 (a b c d e f)", line)
    try:
        values = [float(p) for p in parts]
    except ValueError:
        bad = next(p for p in parts if not _is_float(p))
        raise InputError(path, f"pose line has a non-number {bad!r}", line) from None
    if not all(math.isfinite(v) for v in values):
        raise InputError(path, "pose line has a non-finite number", line)
    if len(values) == 6:
        values = values + [0.0, 0.0, 1.0]
    matrix = np.asarray(values, dtype=np.float64).reshape(3, 3)
    with np.errstate(all="ignore"):
        det = np.linalg.det(matrix[:2, :2])
    if not np.isfinite(det) or abs(det) < 1e-12:
        raise InputError(path, "pose matrix is degenerate (its 2x2 part has zero determinant)", line)
    return matrix


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def check_relative_path(rel: str, path: Path | str, line: int) -> str:
    """Image paths in lists must stay inside the texture folder."""
    if not rel:
        raise InputError(path, "empty image path", line)
    if rel.startswith(("/", "\\")) or (len(rel) > 1 and rel[1] == ":"):
        raise InputError(path, f"image path {rel!r} is absolute; paths must be relative to the texture folder", line)
    parts = rel.replace("\\", "/").split("/")
    if ".." in parts:
        raise InputError(path, f"image path {rel!r} leaves the texture folder", line)
    return rel


@dataclass(frozen=True)
class PoseList:
    """Image paths (as written in the file) and their poses.

    Attributes:
        paths: N relative image paths.
        poses: (N, 3, 3) float64 matrices mapping image pixels (u, v, 1) to map pixels.
    """

    paths: tuple[str, ...]
    poses: np.ndarray

    def __len__(self) -> int:
        return len(self.paths)


def read_pose_file(path: str | Path) -> PoseList:
    """Parse a ``database.txt`` style file: image path line, pose line, alternating.

    Blank lines are ignored; line numbers in errors are those of the file.
    """
    path = Path(path)
    numbered = [(i + 1, ln.strip()) for i, ln in enumerate(read_text_lines(path)) if ln.strip()]
    if not numbered:
        raise InputError(path, "is empty: no images listed")
    if len(numbered) % 2:
        raise InputError(path, f"odd number of non-empty lines ({len(numbered)}): each image needs a path line and a pose line", numbered[-1][0])
    paths: list[str] = []
    poses = np.empty((len(numbered) // 2, 3, 3), dtype=np.float64)
    seen: dict[str, int] = {}
    for j in range(0, len(numbered), 2):
        (pline, ptext), (mline, mtext) = numbered[j], numbered[j + 1]
        if _looks_like_numbers(ptext):
            raise InputError(path, "expected an image path, found numbers (are path and pose lines swapped or missing?)", pline)
        rel = check_relative_path(ptext, path, pline)
        if rel in seen:
            raise InputError(path, f"image {rel!r} is listed twice (first on line {seen[rel]})", pline)
        seen[rel] = pline
        paths.append(rel)
        poses[j // 2] = parse_pose_numbers(mtext, path, mline)
    return PoseList(tuple(paths), poses)


def _looks_like_numbers(text: str) -> bool:
    parts = text.replace(",", " ").split()
    return len(parts) > 1 and all(_is_float(p) for p in parts)


def read_image_list(path: str | Path) -> tuple[str, ...]:
    """Parse a ``<sequence>.test`` file: one relative image path a line."""
    path = Path(path)
    numbered = [(i + 1, ln.strip()) for i, ln in enumerate(read_text_lines(path)) if ln.strip()]
    if not numbered:
        raise InputError(path, "is empty: no images listed")
    out: list[str] = []
    seen: dict[str, int] = {}
    for line, text in numbered:
        rel = check_relative_path(text, path, line)
        if rel in seen:
            raise InputError(path, f"image {rel!r} is listed twice (first on line {seen[rel]})", line)
        seen[rel] = line
        out.append(rel)
    return tuple(out)


def format_pose(matrix: np.ndarray) -> str:
    """The 9-number pose line; ``repr`` so that reading it back gives the same floats."""
    return " ".join(repr(float(v)) for v in np.asarray(matrix, dtype=np.float64).reshape(9))


def write_pose_file(path: str | Path, image_paths: Sequence[str], poses: np.ndarray) -> Path:
    """Write a SPEC pose file (path line, 9-number pose line) atomically. Exact round trip."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3, 3)
    if len(image_paths) != len(poses):
        raise ValueError(f"{len(image_paths)} paths but {len(poses)} poses")
    with atomic_write(path) as handle:
        for rel, pose in zip(image_paths, poses):
            handle.write(f"{rel}\n{format_pose(pose)}\n")
    return Path(path)


def write_image_list(path: str | Path, image_paths: Iterable[str]) -> Path:
    """Write a ``<sequence>.test`` file (one path a line) atomically."""
    with atomic_write(path) as handle:
        for rel in image_paths:
            handle.write(f"{rel}\n")
    return Path(path)
