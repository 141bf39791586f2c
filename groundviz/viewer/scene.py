"""The map in Viser's 3-D scene: its world frame, footprint lines, map images, click picking and cameras.

World frame: map pixel (x, y) -> ((x - cx) s, -(y - cy) s, z), so that with +y up on screen
the map looks as its images do (y down).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np

from groundviz.data import TextureView
from groundviz.drawing import srgb_to_linear

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import CameraHandle, ImageHandle, LineSegmentsHandle, SceneApi


@dataclass(frozen=True)
class MapFrame:
    """Map px <-> world units: ``centre`` (2,) map px sits at the world origin, ``scale`` world units per map px."""

    centre: np.ndarray = field(default_factory=lambda: np.zeros(2))
    scale: float = 1.0

    @classmethod
    def around(cls, quads: np.ndarray, world_size: float) -> MapFrame:
        """The frame that centres the footprints ``quads`` and gives their longest side ``world_size`` units."""
        lo, hi = quads.reshape(-1, 2).min(0), quads.reshape(-1, 2).max(0)
        return cls((lo + hi) / 2, world_size / float(max(hi - lo)))

    def world(self, xy: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Map px (..., 2) -> world (..., 3)."""
        c, s = self.centre, self.scale
        xy = np.asarray(xy, dtype=np.float64)
        return np.concatenate([(xy[..., :1] - c[0]) * s, -(xy[..., 1:2] - c[1]) * s, np.full(xy.shape[:-1] + (1,), z)], axis=-1)

    def map_point(self, origin: Sequence[float], direction: Sequence[float]) -> np.ndarray | None:
        """Map px where a click ray meets the map plane z = 0."""
        o, d = np.asarray(origin, float), np.asarray(direction, float)
        if abs(d[2]) < 1e-12:
            return None
        t = -o[2] / d[2]
        p = o + t * d
        c, s = self.centre, self.scale
        return np.array([p[0] / s + c[0], -p[1] / s + c[1]])

    def segments(self, quads: np.ndarray, z: float) -> np.ndarray:
        """(N, 4, 2) footprints -> (4N, 2, 3) line segments."""
        quads = np.asarray(quads).reshape(-1, 4, 2)
        a = self.world(quads, z)
        b = np.roll(a, -1, axis=1)
        return np.stack([a, b], axis=2).reshape(-1, 2, 3)


def reference_at(tv: TextureView, xy: np.ndarray) -> int | None:
    """The reference whose footprint holds map point ``xy`` and whose centre is nearest."""
    fp = tv.ref_footprints
    edges = np.roll(fp, -1, axis=1) - fp
    rel = xy[None, None, :] - fp
    cross = edges[..., 0] * rel[..., 1] - edges[..., 1] * rel[..., 0]
    inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
    if not inside.any():
        return None
    idx = np.flatnonzero(inside)
    return int(idx[np.argmin(np.hypot(*(tv.ref_centres[idx] - xy).T))])


def add_footprint_lines(scene: SceneApi, frame: MapFrame, name: str, quads: np.ndarray, colors: Sequence[int] | np.ndarray, z: float,
                        width: float = 2.0, visible: bool = True) -> LineSegmentsHandle:
    """Footprints (N, 4, 2 map px) as one line-segments node; ``colors`` one RGB or one per footprint."""
    quads = np.asarray(quads).reshape(-1, 4, 2)
    if len(quads) == 0:
        quads = np.zeros((1, 4, 2)) + frame.centre  # a degenerate placeholder keeps the node
        visible = False
    seg = frame.segments(quads, z)
    colors = srgb_to_linear(colors)
    if colors.ndim == 2:  # one colour per footprint
        colors = np.repeat(colors, 4, axis=0)[:, None, :].repeat(2, axis=1)
    return scene.add_line_segments(name, seg, colors if colors.ndim == 3 else tuple(int(c) for c in colors),
                                   thickness=width, thickness_units="screen", visible=visible)


def add_polygon_outline(scene: SceneApi, frame: MapFrame, name: str, polygon: np.ndarray, color: tuple[int, int, int], z: float,
                        width: float, visible: bool) -> LineSegmentsHandle:
    """A closed polygon (V, 2 map px) as line segments, its colour sent as given."""
    a = frame.world(polygon, z)
    return scene.add_line_segments(name, np.stack([a, np.roll(a, -1, axis=0)], axis=1), color,
                                   thickness=width, thickness_units="screen", visible=visible)


def add_map_image(scene: SceneApi, frame: MapFrame, name: str, image: np.ndarray, scale: float, origin: np.ndarray, z: float,
                  **kwargs) -> ImageHandle:
    """An image whose pixel (0, 0) lies at map px ``origin``, ``scale`` image px per map px, flat at height ``z``."""
    h, w = image.shape[:2]
    centre = origin + np.array([w, h]) / scale / 2
    s = frame.scale
    return scene.add_image(name, image, w / scale * s, h / scale * s, position=tuple(frame.world(centre, z)), **kwargs)


def _aim(camera: CameraHandle, x: float, y: float, dist: float) -> None:
    camera.up_direction = (0.0, 1.0, 0.0)
    camera.position = (x, y, dist)
    camera.look_at = (x, y, 0.0)


def _distance(camera: CameraHandle, visible: float) -> float:
    """How far above the map the camera sees ``visible`` world units top to bottom."""
    return visible / 2 / math.tan(float(getattr(camera, "fov", 1.32)) / 2)


def place_overview(camera: CameraHandle, frame: MapFrame, quads: np.ndarray) -> None:
    """Top-down, the footprints ``quads`` filling the view left of the control panel."""
    lo, hi = quads.reshape(-1, 2).min(0), quads.reshape(-1, 2).max(0)
    w, h = (hi - lo) * frame.scale
    visible = max(h / 0.88, w / 1.08)  # world units seen top to bottom (wide windows, panel on the right)
    shift = 0.17 * visible  # the panel covers the right of the window: move the map left
    _aim(camera, shift, 0.0, float(_distance(camera, visible)))


def place_focus(camera: CameraHandle, frame: MapFrame, xy: np.ndarray, span_px: float) -> None:
    """The camera over map point ``xy``, ``span_px`` map px seen top to bottom."""
    visible = span_px * frame.scale
    x, y, _ = frame.world(np.asarray(xy, dtype=np.float64))
    shift = 0.17 * visible
    _aim(camera, float(x + shift), float(y), float(_distance(camera, visible)))
