"""A hand-made dataset for the DML tests: crops of one smooth random 'world' image per texture.

Images are rendered from the world by their poses with OpenCV, so pixels and poses agree
exactly (SPEC convention: continuous pixel coordinates, pixel centres at +0.5).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

IMAGE_WH = (48, 36)


def make_world(seed: int, size: tuple[int, int] = (400, 300)) -> np.ndarray:
    """(H, W) float32 smooth noise in [0, 255]."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.random((size[1], size[0])).astype(np.float32)
    world = cv2.GaussianBlur(noise, (0, 0), 2.0)
    world = (world - world.min()) / (np.ptp(world) + 1e-9)
    return world * 255.0


def render(world: np.ndarray, pose: np.ndarray, wh: tuple[int, int] = IMAGE_WH) -> np.ndarray:
    """(H, W) float32 image at ``pose`` (image -> world continuous coordinates)."""
    import cv2

    # cv2 works in pixel-index coordinates (centres at integers): shift by 0.5 on both sides.
    shift = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    unshift = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]])
    m = (unshift @ pose @ shift)[:2]
    return cv2.warpAffine(world, m, wh, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)


def pose(x: float, y: float, theta: float) -> np.ndarray:
    """Image -> world: rotate about the image centre by theta, centre at (x, y)."""
    w, h = IMAGE_WH
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, x - (c * w / 2 - s * h / 2)], [s, c, y - (s * w / 2 + c * h / 2)], [0, 0, 1.0]])


def write_texture(root: Path, name: str, seed: int, n_train: int = 40, n_test: int = 10) -> Path:
    import cv2

    tex = root / name
    world = make_world(seed)
    rng = np.random.default_rng(seed + 100)
    sections = {}
    grid = [(x, y) for y in np.arange(40, 261, 30) for x in np.arange(40, 361, 40)]
    sections["database"] = [pose(x, y, rng.uniform(-0.3, 0.3)) for x, y in grid]
    for seq, n in (("train", n_train), ("test", n_test)):
        start = rng.uniform([60, 60], [340, 240])
        poses, p, th = [], start, rng.uniform(-np.pi, np.pi)
        for _ in range(n):
            th += rng.normal(0, 0.3)
            p = np.clip(p + 8 * np.array([np.cos(th), np.sin(th)]), 40, [360, 260])
            poses.append(pose(p[0], p[1], th))
        sections[seq] = poses
    for folder, poses in sections.items():
        (tex / folder).mkdir(parents=True, exist_ok=True)
        lines, rels = [], []
        for i, P in enumerate(poses):
            rel = f"{folder}/{i:04d}.png"
            cv2.imwrite(str(tex / rel), np.clip(render(world, P), 0, 255).astype(np.uint8))
            rels.append(rel)
            lines += [rel, " ".join(repr(float(v)) for v in P.reshape(9))]
        target = "database.txt" if folder == "database" else f"{folder}.txt"
        (tex / target).write_text("\n".join(lines) + "\n")
        if folder != "database":
            (tex / f"{folder}.test").write_text("\n".join(rels) + "\n")
    (tex / "calibration.json").write_text(json.dumps({"mm_per_px": 0.5}))
    return tex


def make_dataset(root: Path, textures: int = 2) -> Path:
    for t in range(textures):
        write_texture(root, f"world{t}", seed=t)
    return root
