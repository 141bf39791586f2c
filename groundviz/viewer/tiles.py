"""The map's finer mosaic levels in the web viewer, loaded per browser where its camera looks.

The coarse mosaic is sent once, whole. A large map has finer levels (``groundviz.mosaic``): when
a browser's camera comes close enough that the coarse mosaic's pixels are larger than the
screen's, the tiles of the coarsest level sharp enough at that zoom that meet the view are
added to that browser's own scene, and those that left the view are removed. So a browser is
sent the coarse map and the few tiles it looks at, not the whole map at full resolution.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from groundviz.drawing import display_levels, gray_to_rgb, level_bounds
from groundviz.mosaic import Mosaic
from groundviz.viewer.scene import MapFrame, add_map_image

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import ClientHandle, ImageHandle

Tile = tuple[int, int, int]  # (level, first row, first column) in that level's mosaic px


@dataclass(frozen=True)
class View:
    """What a camera looking down sees of the map: ``lo``, ``hi`` (2,) map px corners and the
    screen px per map px."""

    lo: np.ndarray
    hi: np.ndarray
    screen_per_map: float


def camera_view(position, look_at, fov: float, aspect: float, image_height: int, frame: MapFrame) -> View:
    """The map rectangle a top-down camera sees (its height above the map, its vertical ``fov`` in
    radians, its ``aspect`` width / height) and the screen's resolution there."""
    height = max(2.0 * abs(float(position[2])) * math.tan(float(fov) / 2), 1e-9)  # world units seen top to bottom
    width = height * float(aspect)
    centre = frame.map_point((float(look_at[0]), float(look_at[1]), 1.0), (0.0, 0.0, -1.0))
    half = np.array([width, height]) / frame.scale / 2
    return View(centre - half, centre + half, float(image_height) / (height / frame.scale))


def wanted_tiles(levels: list[Mosaic], view: View, budget: int) -> list[Tile]:
    """The tiles to show for ``view``: none while the coarse level (``levels[0]``) is sharp enough;
    else those meeting the view of the coarsest finer level whose pixels are at most the screen's,
    or of the finest level that keeps to ``budget`` tiles."""
    if len(levels) < 2 or levels[0].scale >= view.screen_per_map:
        return []
    chosen: list[Tile] = []
    for level in range(1, len(levels)):
        tiles = _meeting(levels[level], level, view)
        if len(tiles) > budget:
            break
        chosen = tiles
        if levels[level].scale >= view.screen_per_map:
            break
    return chosen


def _meeting(mosaic: Mosaic, level: int, view: View) -> list[Tile]:
    """The tiles of ``mosaic`` whose extent meets the view rectangle, row-major."""
    h, w = mosaic.image.shape[:2]
    lo = np.floor((view.lo - mosaic.origin) * mosaic.scale / mosaic.tile).astype(int)
    hi = np.floor((view.hi - mosaic.origin) * mosaic.scale / mosaic.tile).astype(int)
    cols = range(max(lo[0], 0), min(hi[0], (w - 1) // mosaic.tile) + 1)
    rows = range(max(lo[1], 0), min(hi[1], (h - 1) // mosaic.tile) + 1)
    return [(level, r * mosaic.tile, c * mosaic.tile) for r in rows for c in cols]


class DetailTiles:
    """Each browser's detail tiles: ``update(client)`` on every camera move adds the wanted ones
    to its scene and removes the others.

    Args:
        coarse: the mosaic the viewer sends whole (its scale decides when detail is needed, its
            gray levels how tiles look).
        levels: called once, when detail is first needed: every level, ``coarse``'s first (the
            finer mosaics are built or read from the cache then).
        frame: the map's world frame. on_click: called with a click on a tile (as on the map).
        budget: at most this many tiles a browser.
    """

    def __init__(self, coarse: Mosaic, levels: Callable[[], list[Mosaic]], frame: MapFrame, on_click: Callable,
                 budget: int = 16) -> None:
        self.coarse_scale = coarse.scale
        self.bounds = level_bounds(coarse.image)
        self._levels_fn, self._levels = levels, None
        self.frame, self.on_click, self.budget = frame, on_click, budget
        self.shown: dict[int, dict[Tile, ImageHandle]] = {}  # client id -> its tiles
        self.sent = 0  # tiles sent to browsers so far
        self._lock = threading.Lock()

    def levels(self) -> list[Mosaic]:
        if self._levels is None:
            self._levels = self._levels_fn()
        return self._levels

    def update(self, client: ClientHandle) -> list[Tile]:
        """Bring ``client``'s detail tiles in line with its camera; returns the tiles it now has."""
        cam = client.camera
        with self._lock:
            view = camera_view(cam.position, cam.look_at, cam.fov, cam.aspect, cam.image_height or 800, self.frame)
            levels = self.levels() if view.screen_per_map > self.coarse_scale else []
            want = wanted_tiles(levels, view, self.budget) if levels else []
            have = self.shown.setdefault(client.client_id, {})
            for tile in [t for t in have if t not in want]:
                have.pop(tile).remove()
            for tile in want:
                if tile not in have:
                    have[tile] = self._add(client, tile)
            return list(have)

    def _add(self, client: ClientHandle, tile: Tile) -> ImageHandle:
        level, r, c = tile
        m = self.levels()[level]
        image = m.image[r:r + m.tile, c:c + m.tile]
        origin = m.origin + np.array([c, r]) / m.scale
        node = add_map_image(client.scene, self.frame, f"/map/detail/L{level}_{r}_{c}", gray_to_rgb(display_levels(image, self.bounds)[::-1]),
                             m.scale, origin, -0.005 + 0.0005 * level, format="jpeg", jpeg_quality=85)
        node.on_click(self.on_click)
        self.sent += 1
        return node

    def forget(self, client_id: int) -> None:
        """A browser left: its tiles went with its scene."""
        with self._lock:
            self.shown.pop(client_id, None)

    def clear(self) -> None:
        """Forget every browser's tiles (a new texture: the scene is redrawn)."""
        with self._lock:
            for tiles in self.shown.values():
                for node in tiles.values():
                    node.remove()
            self.shown.clear()
