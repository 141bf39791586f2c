"""The map mosaic: reference images warped at their poses into one downscaled image per texture,
at a few levels of detail.

Mosaic pixel (c, r) shows map point ``origin + (c + 0.5, r + 0.5) / scale``. The mosaic is
split into tiles no larger than ``tile`` pixels a side (viewers cap texture sizes at about
8,192 px), and cached by a key of everything that made it. A large map has finer levels too
(``mosaic_levels``): each twice the side of the one before, up to ``detail_side`` or the images'
own resolution, in tiles of ``detail_tile`` px, so that a viewer can show the coarse level
whole and the fine tiles only where it looks. The coverage layer counts, on
its own coarser grid, how many reference footprints cover each floor point; a gap is a
point inside the convex hull of the map that no reference covers.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from typing import Iterator

import numpy as np

from groundret.cache import cached_arrays, make_key
from groundret.data.dataset import Texture
from groundret.geometry.overlap import footprints

VERSION = 2  # bump when the drawing changes: part of the cache key


@dataclass(frozen=True)
class MosaicConf:
    max_side: int = 4096        # longest side of the whole mosaic (its coarsest level), px
    tile: int = 8192            # longest side of one tile, px
    coverage_side: int = 1024   # longest side of the coverage grid, px
    detail_side: int = 16384    # longest side of the finest level, px (at most the images' own resolution)
    detail_tile: int = 1024     # longest side of one tile of the finer levels, px


@dataclass
class Mosaic:
    """image (H, W) uint8 gray (0 where no reference), scale (mosaic px per map px), origin (2,) map px."""

    image: np.ndarray
    scale: float
    origin: np.ndarray
    tile: int

    def tiles(self) -> Iterator[tuple[int, int, np.ndarray]]:
        """(row0, col0, view) for each tile, row-major."""
        h, w = self.image.shape[:2]
        for r in range(0, h, self.tile):
            for c in range(0, w, self.tile):
                yield r, c, self.image[r:r + self.tile, c:c + self.tile]

    def to_mosaic(self, xy: np.ndarray) -> np.ndarray:
        """Map px (..., 2) -> mosaic px (..., 2) (continuous, pixel edges at integers)."""
        return (np.asarray(xy, dtype=np.float64) - self.origin) * self.scale


@dataclass
class Coverage:
    """count (H, W) int32 references covering each cell; inside (H, W) bool: within the map's hull."""

    count: np.ndarray
    inside: np.ndarray
    scale: float
    origin: np.ndarray

    @property
    def gaps(self) -> np.ndarray:
        return self.inside & (self.count == 0)

    def stats(self) -> dict:
        inside = int(self.inside.sum())
        covered = self.count[self.inside]
        return {"gap_fraction": float(self.gaps.sum() / inside) if inside else 0.0,
                "mean_coverage": float(covered.mean()) if inside else 0.0,
                "max_coverage": int(self.count.max()) if self.count.size else 0}

    def colors(self) -> np.ndarray:
        """(H, W, 4) uint8 RGBA: viridis by count, gaps red, outside the hull transparent."""
        import cv2

        top = max(int(self.count.max()), 1)
        level = np.clip(self.count * (255.0 / top), 0, 255).astype(np.uint8)
        rgb = cv2.applyColorMap(level, cv2.COLORMAP_VIRIDIS)[..., ::-1]
        rgba = np.dstack([rgb, np.full(level.shape, 200, np.uint8)])
        rgba[self.gaps] = (230, 30, 30, 230)
        rgba[~self.inside] = 0
        return rgba


def _frame(fp: np.ndarray, max_side: int) -> tuple[np.ndarray, float, tuple[int, int]]:
    lo, hi = fp.reshape(-1, 2).min(axis=0), fp.reshape(-1, 2).max(axis=0)
    extent = np.maximum(hi - lo, 1e-9)
    scale = float(max_side / extent.max())
    w, h = (int(np.ceil(v)) for v in extent * scale)
    return lo, scale, (max(w, 1), max(h, 1))


def _texture_key(texture: Texture, what: str, side: int) -> str:
    return make_key(what=what, version=VERSION, texture=texture.fingerprint(), root=str(texture.root.resolve()), side=side)


def level_sides(texture: Texture, conf: MosaicConf = MosaicConf()) -> list[int]:
    """The longest side of each level, coarsest first: ``max_side``, then doubled while the level
    before is coarser than the images (one mosaic px a map px) and the next is at most
    ``detail_side``."""
    fp = footprints(texture.database.poses, texture.image_size)
    native = float(np.max(fp.reshape(-1, 2).max(axis=0) - fp.reshape(-1, 2).min(axis=0))) if len(fp) else 0.0
    sides = [conf.max_side]
    while sides[-1] < native and 2 * sides[-1] <= conf.detail_side:
        sides.append(2 * sides[-1])
    return sides


def mosaic_levels(texture: Texture, conf: MosaicConf = MosaicConf()) -> list[Mosaic]:
    """The mosaic at each of ``level_sides``, coarsest first (level 0 in tiles of ``tile``, the
    finer ones in tiles of ``detail_tile``); each level cached on its own."""
    sides = level_sides(texture, conf)
    return [build_mosaic(texture, replace(conf, max_side=side, tile=conf.tile if i == 0 else conf.detail_tile))
            for i, side in enumerate(sides)]


def build_mosaic(texture: Texture, conf: MosaicConf = MosaicConf()) -> Mosaic:
    """Warp every reference image into the map frame (later references drawn on top); cached."""

    def compute() -> dict[str, np.ndarray]:
        import cv2
        from tqdm import tqdm

        fp = footprints(texture.database.poses, texture.image_size)
        origin, scale, (w, h) = _frame(fp, conf.max_side)
        canvas = np.zeros((h, w), np.uint8)
        shift = np.array([[scale, 0, -scale * origin[0]], [0, scale, -scale * origin[1]], [0, 0, 1]])
        iw, ih = texture.image_size
        for rel, pose in tqdm(list(zip(texture.database.paths, texture.database.poses)), desc=f"mosaic {texture.name}",
                              disable=not sys.stderr.isatty(), leave=False):
            m = shift @ pose
            f = min(1.0, float(np.sqrt(abs(np.linalg.det(m[:2, :2])))))  # pre-shrink: no aliasing
            sw, sh = max(1, round(iw * f)), max(1, round(ih * f))
            image = cv2.resize(texture.load_image(rel), (sw, sh), interpolation=cv2.INTER_AREA) if f < 1 else texture.load_image(rel)
            m = m @ np.diag([iw / sw, ih / sh, 1.0])
            corners = np.array([[0, 0, 1], [sw, 0, 1], [sw, sh, 1], [0, sh, 1]], float) @ m.T
            x0, y0 = np.floor(corners[:, :2].min(axis=0)).astype(int)
            x1, y1 = np.ceil(corners[:, :2].max(axis=0)).astype(int)
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
            if x1 <= x0 or y1 <= y0:
                continue
            local = (np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]]) @ m)[:2]
            # Edge pixels sample the image's own border, not black (no dark seams between references).
            warped = cv2.warpAffine(image, local, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            mask = cv2.warpAffine(np.full((sh, sw), 255, np.uint8), local, (x1 - x0, y1 - y0), flags=cv2.INTER_NEAREST)
            roi = canvas[y0:y1, x0:x1]
            np.copyto(roi, np.maximum(warped, 1), where=mask > 0)  # 0 is kept for "no reference"
        return {"image": canvas, "scale": np.array(scale), "origin": origin}

    arrays = cached_arrays("groundviz-mosaic", _texture_key(texture, "mosaic", conf.max_side), compute)
    return Mosaic(arrays["image"], float(arrays["scale"]), arrays["origin"], conf.tile)


def build_coverage(texture: Texture, conf: MosaicConf = MosaicConf()) -> Coverage:
    """Count the footprints covering each cell of a grid of at most ``coverage_side`` px; cached."""

    def compute() -> dict[str, np.ndarray]:
        import cv2

        fp = footprints(texture.database.poses, texture.image_size)
        origin, scale, (w, h) = _frame(fp, conf.coverage_side)
        count = np.zeros((h, w), np.int32)
        one = np.zeros((h, w), np.uint8)
        # Cell centres are inside a footprint when fillConvexPoly (pixel centres at integers) says so.
        pts = (fp - origin) * scale - 0.5
        for quad in pts:
            x0, y0 = np.maximum(np.floor(quad.min(axis=0)).astype(int), 0)
            x1, y1 = np.minimum(np.ceil(quad.max(axis=0)).astype(int) + 1, (w, h))
            if x1 <= x0 or y1 <= y0:
                continue
            sub = one[y0:y1, x0:x1]
            sub[:] = 0
            cv2.fillConvexPoly(sub, np.round((quad - (x0, y0)) * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
            count[y0:y1, x0:x1] += sub
        hull = cv2.convexHull(np.round(pts.reshape(-1, 2) * 16).astype(np.int32))
        inside = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(inside, hull, 1, shift=4)
        return {"count": count, "inside": inside.astype(bool), "scale": np.array(scale), "origin": origin}

    arrays = cached_arrays("groundviz-coverage", _texture_key(texture, "coverage", conf.coverage_side), compute)
    return Coverage(arrays["count"], arrays["inside"], float(arrays["scale"]), arrays["origin"])
