"""What a browser is sent of a large map follows its camera: the mosaic's finer levels and the
reference footprints.

The coarse mosaic (at most ``ViewerConf.map_side`` px, whatever the map's size) is sent once,
whole. A large map has finer levels (``groundviz.mosaic``): when a browser's camera comes close
enough that the coarse mosaic's pixels are larger than the screen's, the tiles of the coarsest
level sharp enough at that zoom that meet the view are added to that browser's own scene, and
those that left the view are removed (``DetailTiles``). A map with more reference footprints than
a budget sends each browser only the footprints that meet its view, once there are few enough of
them (``ViewFootprints``). So a browser is sent the coarse map and what it looks at, not the
whole map at full resolution with every footprint.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from groundviz.drawing import display_levels, gray_to_rgb, level_bounds
from groundviz.mosaic import Mosaic
from groundviz.viewer.scene import MapFrame, add_footprint_lines, add_map_image

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import ClientHandle, ImageHandle, LineSegmentsHandle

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


def client_view(client: ClientHandle, frame: MapFrame) -> View:
    """The map rectangle ``client``'s camera sees now."""
    cam = client.camera
    return camera_view(cam.position, cam.look_at, cam.fov, cam.aspect, cam.image_height or 800, frame)


def boxes_meeting(lo: np.ndarray, hi: np.ndarray, view_lo: np.ndarray, view_hi: np.ndarray) -> np.ndarray:
    """Indices (ascending) of the axis-aligned boxes ``lo``, ``hi`` (N, 2) that meet the rectangle
    ``view_lo``, ``view_hi`` (2,); touching counts. (0,) for no box."""
    return np.flatnonzero(np.all(lo <= view_hi, axis=1) & np.all(hi >= view_lo, axis=1))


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
        with self._lock:
            view = client_view(client, self.frame)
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


class ViewFootprints:
    """Each browser's reference footprints on a map with more of them than ``budget``:
    ``update(client)`` on every camera move sends the browser the footprints that meet a margin
    around its view, when there are at most ``budget`` of them, and none when there are more (the
    mosaic and the coverage layer show the map then). A move that stays inside what was sent
    sends nothing.

    Args:
        quads: (N, 4, 2) map px, every reference's footprint. frame: the map's world frame.
        budget: at most this many footprints a browser. color, z, width: as the map's own
            footprint layer. margin: the sent region is the view grown by this fraction of its
            size on every side (when that keeps to ``budget``; else the view itself).
    """

    NAME = "/map/references_in_view"

    def __init__(self, quads: np.ndarray, frame: MapFrame, budget: int, color: tuple[int, int, int], z: float, width: float,
                 margin: float = 0.5) -> None:
        self.quads = np.asarray(quads, np.float64).reshape(-1, 4, 2)
        self.lo, self.hi = self.quads.min(axis=1), self.quads.max(axis=1)
        self.frame, self.budget, self.margin = frame, int(budget), float(margin)
        self.style = (color, z, width)
        self.shown: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # client id -> (region lo, hi, indices)
        self._nodes: dict[int, LineSegmentsHandle] = {}
        self.sent = 0  # footprints sent to browsers so far
        self._lock = threading.Lock()

    def update(self, client: ClientHandle) -> np.ndarray:
        """Bring ``client``'s footprints in line with its camera; returns the indices it now has."""
        with self._lock:
            view = client_view(client, self.frame)
            cid = client.client_id
            old = self.shown.get(cid)
            if old is not None and np.all(old[0] <= view.lo) and np.all(view.hi <= old[1]):
                return old[2]
            pad = (view.hi - view.lo) * self.margin
            lo, hi = view.lo - pad, view.hi + pad
            idx = boxes_meeting(self.lo, self.hi, lo, hi)
            if len(idx) > self.budget:
                lo, hi = view.lo, view.hi
                idx = boxes_meeting(self.lo, self.hi, lo, hi)
            if len(idx) > self.budget:
                self._drop(cid)
                return idx[:0]
            color, z, width = self.style
            self._nodes[cid] = add_footprint_lines(client.scene, self.frame, self.NAME, self.quads[idx], color, z, width)
            self.shown[cid] = (lo, hi, idx)
            self.sent += len(idx)
            return idx

    def _drop(self, cid: int) -> None:
        node = self._nodes.pop(cid, None)
        if node is not None:
            node.remove()
        self.shown.pop(cid, None)

    def forget(self, client_id: int) -> None:
        """A browser left: its footprints went with its scene."""
        with self._lock:
            self._nodes.pop(client_id, None)
            self.shown.pop(client_id, None)

    def clear(self) -> None:
        """Remove every browser's footprints (a new texture: the scene is redrawn)."""
        with self._lock:
            for cid in list(self._nodes):
                self._drop(cid)
            self.shown.clear()
