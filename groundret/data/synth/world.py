"""Camera, reference map, query paths, capture conditions and the image pipeline.

Coordinates: the map is in *map pixels* of the camera's own scale (one map pixel = one
image pixel = ``mm_per_px`` mm), origin at the corner of the mapped area. A pose ``T``
(3x3) maps image pixel ``(u, v, 1)`` (``u`` the column, origin at the image's top-left
corner) to map pixels; it is rigid: ``T[:2, :2]`` is a rotation by the image's heading.

Rendering one image: the axis-aligned bounding box of its footprint (plus a margin) is
rendered from the world function (``textures.render_patch``), warped into the camera with
the pose, then the capture condition, vignetting and sensor noise are applied in image
space and the result is quantised to 8 bits. Nothing depends on any other image, so
images render in any order, in parallel, and overlapping images show the same ground.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from groundret.data.synth.textures import render_patch

FOOTPRINT_W_MM = 200.0
CONDITIONS = ("normal", "otherday", "night", "occlusion", "blur")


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


def mixed_conditions(rng: np.random.Generator, frames: int) -> list[str]:
    """Conditions for a training sequence: runs of 8-24 frames, each run one condition."""
    out: list[str] = []
    probs = np.array([0.3, 0.175, 0.175, 0.175, 0.175])
    while len(out) < frames:
        cond = CONDITIONS[int(rng.choice(len(CONDITIONS), p=probs))]
        out.extend([cond] * int(rng.integers(8, 25)))
    return out[:frames]


# ----------------------------------------------------------------------------- image pipeline
def render_view(family: str, salt: int, pose: np.ndarray, width: int, height: int, mm_per_px: float) -> np.ndarray:
    """The ground under a pose as the camera sees it, float32 in [0, 1], before any effect."""
    import cv2

    pose = np.asarray(pose, dtype=np.float64)
    corners = pose[:2, :2] @ np.array([[0, width, width, 0], [0, 0, height, height]], float) + pose[:2, 2:3]
    margin = 3
    x0 = int(math.floor(corners[0].min())) - margin
    y0 = int(math.floor(corners[1].min())) - margin
    x1 = int(math.ceil(corners[0].max())) + margin
    y1 = int(math.ceil(corners[1].max())) + margin
    patch = render_patch(family, salt, x0, y0, x1 - x0, y1 - y0, mm_per_px)
    # image pixel (c, r) is centred on (c + .5, r + .5); patch pixel (j, i) on map (x0 + j + .5, y0 + i + .5)
    a = pose[:2, :2]
    t = a @ np.array([0.5, 0.5]) + pose[:2, 2] - np.array([x0 + 0.5, y0 + 0.5])
    m = np.concatenate([a, t[:, None]], 1)
    return cv2.warpAffine(patch, m, (width, height), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def _low_frequency(rng: np.random.Generator, width: int, height: int, cells: int = 4) -> np.ndarray:
    """A smooth random field over the image, about unit std."""
    import cv2

    g = rng.standard_normal((cells, cells + 1)).astype(np.float32)
    return cv2.resize(g, (width, height), interpolation=cv2.INTER_CUBIC)


def _radius2(width: int, height: int, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    """Squared distance from (cx, cy) (in half-diagonals, from the centre), 1 at the corners."""
    half = math.hypot(width, height) / 2
    u = (np.arange(width, dtype=np.float32) + 0.5 - width / 2) / half - cx
    v = (np.arange(height, dtype=np.float32) + 0.5 - height / 2) / half - cy
    return u[None, :] ** 2 + v[:, None] ** 2


def motion_kernel(length_px: float, angle: float) -> np.ndarray:
    """A normalised line kernel of ``length_px`` along ``angle`` (image x to y, radians)."""
    import cv2

    r = int(math.ceil(length_px / 2)) + 1
    size = 2 * r + 1
    k = np.zeros((size, size), np.uint8)
    dx, dy = 0.5 * length_px * math.cos(angle), 0.5 * length_px * math.sin(angle)
    sc = 16
    p0 = (int(round((r - dx) * sc)), int(round((r - dy) * sc)))
    p1 = (int(round((r + dx) * sc)), int(round((r + dy) * sc)))
    cv2.line(k, p0, p1, 255, 1, cv2.LINE_AA, 4)
    k = k.astype(np.float32)
    return k / max(float(k.sum()), 1e-6)


def _leaf(img: np.ndarray, rng: np.random.Generator, mm_per_px: float) -> None:
    import cv2

    h, w = img.shape
    length = rng.uniform(35, 90) / mm_per_px
    width = length * rng.uniform(0.3, 0.5)
    t = np.linspace(0, 1, 40)
    half = 0.5 * width * np.sin(np.pi * t) ** 0.8 * (1 + 0.06 * np.sin(9 * np.pi * t + rng.uniform(0, 6)))
    xs = (t - 0.5) * length
    outline = np.concatenate([np.stack([xs, half], 1), np.stack([xs[::-1], -half[::-1]], 1)])
    ang = rng.uniform(0, 2 * math.pi)
    rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    centre = np.array([rng.uniform(0, w), rng.uniform(0, h)])
    pts = outline @ rot.T + centre
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round(pts * 16).astype(np.int32)], 255, cv2.LINE_AA, 4)
    m = mask.astype(np.float32) / 255
    # shadow under the leaf, then the leaf with a lighter midrib and side veins
    shadow = cv2.GaussianBlur(np.roll(m, (3, 3), (0, 1)), (0, 0), 3)
    img *= 1 - 0.35 * shadow
    tone = rng.uniform(0.15, 0.75)
    leaf = np.full((h, w), tone, np.float32) * (1 + 0.08 * _low_frequency(rng, w, h, 6))
    veins = np.zeros((h, w), np.uint8)
    a0, a1 = pts[0], pts[len(t) - 1]
    cv2.line(veins, tuple(int(v * 16) for v in a0), tuple(int(v * 16) for v in a1), 255, 1, cv2.LINE_AA, 4)
    for k in range(3, 37, 5):
        base = np.array([xs[k], 0.0])
        tip_up = np.array([xs[min(k + 4, 39)], half[min(k + 4, 39)] * 0.8])
        tip_dn = np.array([xs[min(k + 4, 39)], -half[min(k + 4, 39)] * 0.8])
        for tip in (tip_up, tip_dn):
            p0 = base @ rot.T + centre
            p1 = tip @ rot.T + centre
            cv2.line(veins, tuple(int(v * 16) for v in p0), tuple(int(v * 16) for v in p1), 160, 1, cv2.LINE_AA, 4)
    leaf += (0.12 if tone < 0.45 else -0.12) * veins.astype(np.float32) / 255
    img += (leaf - img) * m


def _dirt(img: np.ndarray, rng: np.random.Generator, mm_per_px: float) -> None:
    import cv2

    h, w = img.shape
    mask = np.zeros((h, w), np.uint8)
    cx, cy = rng.uniform(0, w), rng.uniform(0, h)
    spread = rng.uniform(15, 45) / mm_per_px
    for _ in range(int(rng.integers(20, 80))):
        x, y = rng.normal(cx, spread), rng.normal(cy, spread * 0.7)
        r = max(0.6, rng.gamma(1.5, 1.2 / mm_per_px))
        cv2.ellipse(mask, (int(x * 16), int(y * 16)), (int(r * 16), int(r * rng.uniform(0.5, 1) * 16)),
                    rng.uniform(0, 180), 0, 360, int(rng.integers(120, 256)), -1, cv2.LINE_AA, 4)
    smear = np.exp(-((np.arange(w)[None, :] - cx) ** 2 + (np.arange(h)[:, None] - cy) ** 2) / (2 * (1.3 * spread) ** 2))
    m = np.clip(mask.astype(np.float32) / 255 + 0.5 * smear.astype(np.float32) * (0.5 + 0.5 * _low_frequency(rng, w, h, 8)), 0, 1)
    dark = rng.uniform() < 0.75
    tone = rng.uniform(0.05, 0.25) if dark else rng.uniform(0.6, 0.85)
    img += (tone - img) * m * rng.uniform(0.6, 0.95)


def _water(img: np.ndarray, rng: np.random.Generator, mm_per_px: float) -> None:
    import cv2

    h, w = img.shape
    field = _low_frequency(rng, w, h, 3) + 0.35 * _low_frequency(rng, w, h, 7)
    level = rng.uniform(0.5, 1.4)
    m = np.clip((field - level) * 3.0, 0.0, 1.0)
    m = cv2.GaussianBlur(m, (0, 0), 1.5)
    wet = img * rng.uniform(0.5, 0.75)
    wet = wet.mean() + (wet - wet.mean()) * 0.7
    glare = np.exp(-_radius2(w, h, rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4)) / rng.uniform(0.02, 0.08))
    wet = wet + rng.uniform(0.1, 0.35) * glare.astype(np.float32)
    img += (wet - img) * m
    # the puddle's rim catches the light
    rim = np.clip(1 - np.abs(m - 0.5) * 4, 0, 1)
    img += 0.06 * rim


def apply_condition(img: np.ndarray, condition: str, rng: np.random.Generator, mm_per_px: float) -> tuple[np.ndarray, float]:
    """Lighting and occluders of a capture condition (not blur; see ``capture``).

    Returns the image and the sensor-noise multiplier.
    """
    h, w = img.shape
    if condition == "otherday":
        gain = rng.uniform(0.88, 1.12)
        contrast = rng.uniform(0.85, 1.15)
        gamma = rng.uniform(0.9, 1.1)
        field = 1 + 0.07 * _low_frequency(rng, w, h, 3)
        mean = float(img.mean())
        img = ((img - mean) * contrast + mean) * gain * field
        return np.clip(img, 0, 1) ** gamma, 1.0
    if condition == "night":
        gamma = rng.uniform(1.3, 1.7)
        gain = rng.uniform(0.65, 0.9)
        r2 = _radius2(w, h, rng.uniform(-0.12, 0.12), rng.uniform(-0.12, 0.12))
        r0 = rng.uniform(0.55, 0.8)
        vignette = 1.0 / (1.0 + r2 / (r0 * r0)) ** 2
        img = np.clip(img, 0, 1) ** gamma * gain * vignette * 1.6
        return img, 3.0
    if condition == "occlusion":
        img = img.copy()
        kinds = ["leaf", "dirt", "water"]
        picks = rng.choice(3, size=int(rng.integers(1, 4)), replace=True)
        for k in picks:
            kind = kinds[int(k)]
            if kind == "leaf":
                for _ in range(int(rng.integers(1, 4))):
                    _leaf(img, rng, mm_per_px)
            elif kind == "dirt":
                _dirt(img, rng, mm_per_px)
            else:
                _water(img, rng, mm_per_px)
        return img, 1.0
    return img, 1.0


def capture(family: str, salt: int, pose: np.ndarray, width: int, height: int, condition: str, seed: int,
            travel_in_image: float = 0.0) -> np.ndarray:
    """One 8-bit gray image: world, condition, vignetting, sensor noise, quantisation.

    ``travel_in_image``: the direction of motion in image coordinates (radians), for blur.
    Deterministic in its arguments.
    """
    import cv2

    rng = np.random.default_rng(seed)
    mm_per_px = FOOTPRINT_W_MM / width
    if condition == "blur":
        length = rng.uniform(0.01, 0.03) * width
        k = motion_kernel(length, travel_in_image)
        pad = k.shape[0] // 2 + 1
        shift = np.array([[1.0, 0.0, -pad], [0.0, 1.0, -pad], [0.0, 0.0, 1.0]])
        big = render_view(family, salt, np.asarray(pose) @ shift, width + 2 * pad, height + 2 * pad, mm_per_px)
        img = cv2.filter2D(big, -1, k, borderType=cv2.BORDER_REFLECT)[pad:pad + height, pad:pad + width]
        noise_mult = 1.0
    else:
        img = render_view(family, salt, pose, width, height, mm_per_px)
        img, noise_mult = apply_condition(img, condition, rng, mm_per_px)
    # the camera: mild vignetting, shot + read noise
    img = np.clip(img, 0, 1) * (1.0 - 0.12 * _radius2(width, height))
    dn = img * 255.0
    sigma = np.sqrt(1.2 ** 2 + 0.02 * dn) * noise_mult
    dn = dn + sigma * rng.standard_normal(dn.shape, dtype=np.float32)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)
