"""Camera, reference map and query paths: where every image of a texture is taken.

Coordinates: the map is in *map pixels* of the camera's own scale (one map pixel = one
image pixel = ``mm_per_px`` mm), origin at the corner of the mapped area. A pose ``T``
(3x3) maps image pixel ``(u, v, 1)`` (``u`` the column, origin at the image's top-left
corner) to map pixels; it is rigid: ``T[:2, :2]`` is a rotation by the image's heading.
How an image under a pose looks is ``capture``'s business.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

FOOTPRINT_W_MM = 200.0


# ----------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class Camera:
    """A downward camera whose image is ``width`` x ``height`` pixels over 200 mm of ground."""

    width: int
    height: int

    @property
    def mm_per_px(self) -> float:
        return FOOTPRINT_W_MM / self.width

    @property
    def footprint_mm(self) -> tuple[float, float]:
        return FOOTPRINT_W_MM, self.height * self.mm_per_px


def pose_matrix(cx: float, cy: float, theta: float, camera: Camera) -> np.ndarray:
    """The pose whose image centre lies at map pixel (cx, cy), heading ``theta`` radians."""
    c, s = math.cos(theta), math.sin(theta)
    w2, h2 = camera.width / 2.0, camera.height / 2.0
    return np.array([[c, -s, cx - (c * w2 - s * h2)],
                     [s, c, cy - (s * w2 + c * h2)],
                     [0.0, 0.0, 1.0]])


def poses_from(centres_px: np.ndarray, thetas: np.ndarray, camera: Camera) -> np.ndarray:
    """Vectorised ``pose_matrix``: (N, 2) centres and (N,) headings -> (N, 3, 3)."""
    c, s = np.cos(thetas), np.sin(thetas)
    w2, h2 = camera.width / 2.0, camera.height / 2.0
    out = np.zeros((len(thetas), 3, 3))
    out[:, 0, 0], out[:, 0, 1] = c, -s
    out[:, 1, 0], out[:, 1, 1] = s, c
    out[:, 0, 2] = centres_px[:, 0] - (c * w2 - s * h2)
    out[:, 1, 2] = centres_px[:, 1] - (s * w2 + c * h2)
    out[:, 2, 2] = 1.0
    return out


# ----------------------------------------------------------------------------- reference map
@dataclass(frozen=True)
class Grid:
    """A lawn-mower grid: ``nx`` images a row, ``ny`` rows, steps in mm."""

    nx: int
    ny: int
    step_x_mm: float
    step_y_mm: float
    size_mm: tuple[float, float]  # the covered rectangle (x, y)

    @property
    def count(self) -> int:
        return self.nx * self.ny

    @property
    def overlap(self) -> float:
        """Overlap of a reference with its row neighbour (area fraction), without jitter."""
        return max(0.0, 1.0 - self.step_x_mm / FOOTPRINT_W_MM)

    @property
    def area_m2(self) -> float:
        return self.size_mm[0] * self.size_mm[1] / 1e6


def _grid_counts(area_m2: float, overlap: float, camera: Camera) -> tuple[float, float]:
    fw, fh = camera.footprint_mm
    # the area is a rectangle of the footprint's aspect, so rows and columns match
    side_x = math.sqrt(area_m2 * 1e6 * fw / fh)
    side_y = math.sqrt(area_m2 * 1e6 * fh / fw)
    sx, sy = fw * (1 - overlap), fh * (1 - overlap)
    return max(0.0, (side_x - fw) / sx) + 1, max(0.0, (side_y - fh) / sy) + 1


def overlap_for_count(area_m2: float, count: int, camera: Camera) -> float:
    """The neighbour overlap at which ``area_m2`` holds about ``count`` references."""
    lo, hi = 0.0, 0.95
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        nx, ny = _grid_counts(area_m2, mid, camera)
        if nx * ny < count:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def make_grid(area_m2: float, overlap: float, camera: Camera) -> Grid:
    fw, fh = camera.footprint_mm
    nx_f, ny_f = _grid_counts(area_m2, overlap, camera)
    nx, ny = max(1, int(round(nx_f))), max(1, int(round(ny_f)))
    sx, sy = fw * (1 - overlap), fh * (1 - overlap)
    return Grid(nx, ny, sx, sy, ((nx - 1) * sx + fw, (ny - 1) * sy + fh))


def reference_poses(grid: Grid, camera: Camera, rng: np.random.Generator, jitter_mm: float = 1.5,
                    jitter_deg: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 3, 3) in lawn-mower order and each one's direction of travel (radians).

    Rows run along x; even rows drive +x with heading 0, odd rows drive back with heading
    180 degrees, as a robot mapping the floor row by row. Small jitter in position and
    heading.
    """
    fw, fh = camera.footprint_mm
    j, i = np.divmod(np.arange(grid.count), grid.nx)
    back = (j % 2) == 1
    i = np.where(back, grid.nx - 1 - i, i)
    cx = fw / 2 + i * grid.step_x_mm
    cy = fh / 2 + j * grid.step_y_mm
    travel = np.where(back, math.pi, 0.0)
    centres = np.stack([cx, cy], 1) + rng.normal(0.0, jitter_mm, (grid.count, 2))
    thetas = travel + np.deg2rad(rng.normal(0.0, jitter_deg, grid.count))
    return poses_from(centres / camera.mm_per_px, thetas, camera), travel


# ----------------------------------------------------------------------------- query paths
def _room(pos: tuple[float, float], heading: float, region: tuple[float, float, float, float]) -> float:
    """Distance from ``pos`` along ``heading`` to the region's border."""
    x0, x1, y0, y1 = region
    c, s = math.cos(heading), math.sin(heading)
    tx = (x1 - pos[0]) / c if c > 1e-12 else (x0 - pos[0]) / c if c < -1e-12 else math.inf
    ty = (y1 - pos[1]) / s if s > 1e-12 else (y0 - pos[1]) / s if s < -1e-12 else math.inf
    return max(0.0, min(tx, ty))


def smooth_path(rng: np.random.Generator, region: tuple[float, float, float, float], frames: int, step_mm: float,
                radius_mm: float = 150.0, wander_mm: float = 300.0) -> tuple[np.ndarray, np.ndarray]:
    """A robot-like path: (frames, 2) centres in mm, ``step_mm`` apart along the path, and
    the direction of travel at each (radians).

    A vehicle drives at constant speed with a turn rate that wanders (Ornstein-Uhlenbeck,
    correlation length ``wander_mm``) and never turns tighter than ``radius_mm`` (less on
    small maps). When the border of ``region`` = (xmin, xmax, ymin, ymax) comes within a
    couple of turning radii ahead it turns at the tightest radius towards the side with
    more room until the way ahead is clear. The path is smooth (bounded curvature) and
    stays inside the region.
    """
    x0, x1, y0, y1 = region
    span = min(x1 - x0, y1 - y0)
    r = max(1.0, min(radius_mm, 0.3 * span))
    ds = min(5.0, r / 10.0)
    total = (frames - 1) * step_mm
    n = int(math.ceil(total / ds)) + 2
    sigma = (0.6 / r) * math.sqrt(2.0 / wander_mm)
    noise = rng.standard_normal(n)
    # start well inside (at least two turning radii from the border where the map allows)
    mx, my = min(2 * r, 0.45 * (x1 - x0)), min(2 * r, 0.45 * (y1 - y0))
    x, y = rng.uniform(x0 + mx, x1 - mx), rng.uniform(y0 + my, y1 - my)
    heading = rng.uniform(0.0, 2 * math.pi)
    omega, turning = 0.0, 0
    out = np.empty((n, 3))
    decay = 1.0 - ds / wander_mm
    kick = sigma * math.sqrt(ds)
    for i in range(n):
        out[i] = x, y, heading
        room = _room((x, y), heading, region)
        if turning == 0 and room < 2.2 * r:
            turning = 1 if _room((x, y), heading + 0.8, region) >= _room((x, y), heading - 0.8, region) else -1
        elif turning != 0 and room > 2.8 * r:
            turning, omega = 0, 0.0
        if turning:
            omega = turning / r
        else:
            omega = max(-1.0 / r, min(1.0 / r, omega * decay + kick * noise[i]))
        heading += omega * ds
        x = min(x1, max(x0, x + ds * math.cos(heading)))
        y = min(y1, max(y0, y + ds * math.sin(heading)))
    s = np.arange(frames) * step_mm / ds
    k = np.minimum(np.floor(s).astype(int), n - 2)
    f = (s - k)[:, None]
    pts = out[k] * (1 - f) + out[k + 1] * f
    return pts[:, :2], pts[:, 2]


def query_region(grid: Grid, margin_mm: float = 100.0) -> tuple[float, float, float, float]:
    """Where query centres may lie: the mapped area less a margin (footprints mostly inside)."""
    sx, sy = grid.size_mm
    mx = min(margin_mm, 0.45 * sx)
    my = min(margin_mm, 0.45 * sy)
    return mx, sx - mx, my, sy - my


def query_poses(grid: Grid, camera: Camera, rng: np.random.Generator, frames: int, step_mm: float,
                ) -> tuple[np.ndarray, np.ndarray]:
    """Poses (frames, 3, 3) along a smooth path, and the direction of travel of each.

    The camera's heading is the direction of travel plus a fixed mounting angle (arbitrary,
    drawn per sequence) plus a slow wobble, so headings are arbitrary and change smoothly.
    """
    centres, travel = smooth_path(rng, query_region(grid), frames, step_mm)
    mount = rng.uniform(0, 2 * math.pi)
    s = np.arange(frames) * step_mm
    wobble = math.radians(8.0) * np.sin(2 * math.pi * s / rng.uniform(600, 1500) + rng.uniform(0, 2 * math.pi))
    thetas = travel + mount + wobble
    return poses_from(centres / camera.mm_per_px, thetas, camera), travel
