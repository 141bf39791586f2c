"""The six procedural ground-texture families.

Every family is a deterministic function of *world* coordinates: ``render_patch`` draws
the axis-aligned block of map pixels ``[x0, x0 + w) x [y0, y0 + h)`` (pixel ``(j, i)`` of
the block is centred on map pixel ``(x0 + j + 0.5, y0 + i + 0.5)``) from

* multi-octave lattice noise: uniform values on an integer lattice, hashed from
  ``(ix, iy, salt)`` and interpolated with cubic B-splines (separable, evaluated on the
  block's rows and columns only), and
* discrete objects (grains, pores, tufts, speckle, knots, planks, tiles) that live in world
  cells: each cell hashes ``(cell ix, cell iy, salt)`` into its object's parameters and
  every object stays inside its own cell, so a pixel only ever looks at the one cell it
  lies in (layers of different, incommensurate cell sizes hide the lattice), and
* Worley (Voronoi) fields for packed aggregate (asphalt stones): one hashed feature point
  per cell, nearest and second-nearest searched in the 3x3 neighbouring cells.

Nothing global is held: two blocks that overlap show the same ground in the shared part,
whatever their size, so a map of any area is rendered one camera footprint at a time.
Features are sized in millimetres (``mm_per_px`` converts), so a texture looks the same
physically at every resolution.

The hash is splitmix64 arithmetic on numpy ``uint64`` (wrapping), never Python's ``hash()``,
so the same seed gives the same bytes on every run and machine.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

FAMILIES = ("carpet", "coarse_asphalt", "concrete", "fine_asphalt", "tiles", "wood")

_U = np.uint64
_GOLD = _U(0x9E3779B97F4A7C15)
_M1 = _U(0xBF58476D1CE4E5B9)
_M2 = _U(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = _U(30), _U(27), _U(31), _U(11)


# ----------------------------------------------------------------------------- hashing
def stable_seed(*parts: object) -> int:
    """A 64-bit integer from any printable parts, the same on every run (blake2b)."""
    text = "\x1f".join(str(p) for p in parts).encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "little")


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def _as_u64(a: np.ndarray | int) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype == np.uint64:
        return arr
    return np.ascontiguousarray(arr.astype(np.int64)).view(np.uint64)


def hash_u64(ix: np.ndarray | int, iy: np.ndarray | int, salt: int) -> np.ndarray:
    """splitmix64-style hash of (ix, iy, salt); ix and iy broadcast; returns uint64."""
    with np.errstate(over="ignore"):
        z = _mix(_as_u64(ix) * _GOLD + _U(salt & 0xFFFFFFFFFFFFFFFF))
        return _mix(z ^ (_as_u64(iy) * _M2 + _GOLD))


def hash_unit(ix: np.ndarray | int, iy: np.ndarray | int, salt: int) -> np.ndarray:
    """Uniform float64 in [0, 1) from (ix, iy, salt)."""
    return (hash_u64(ix, iy, salt) >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)


def sub_salt(salt: int, *parts: object) -> int:
    return stable_seed(salt, *parts)


# ----------------------------------------------------------------------------- a block of world
@dataclass
class Patch:
    """A world-aligned block of map pixels at a given scale."""

    x0: int
    y0: int
    w: int
    h: int
    mm_per_px: float

    def __post_init__(self) -> None:
        # centres of the block's columns and rows, in world millimetres
        self.xs = (self.x0 + np.arange(self.w) + 0.5) * self.mm_per_px
        self.ys = (self.y0 + np.arange(self.h) + 0.5) * self.mm_per_px

    def grown(self, margin_px: int) -> "Patch":
        return Patch(self.x0 - margin_px, self.y0 - margin_px, self.w + 2 * margin_px, self.h + 2 * margin_px, self.mm_per_px)

    def full(self, value: float) -> np.ndarray:
        return np.full((self.h, self.w), value, np.float32)


def _bspline_weights(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lattice index of each sample and its 4 cubic B-spline weights (for i-1 .. i+2)."""
    i = np.floor(t)
    f = t - i
    f2, f3 = f * f, f * f * f
    w = np.stack([(1 - f) ** 3, 3 * f3 - 6 * f2 + 4, -3 * f3 + 3 * f2 + 3 * f + 1, f3]) / 6.0
    return i.astype(np.int64), w.astype(np.float32)


# sqrt(3) (std of U[-1,1] is 1/sqrt(3)) / 0.479365 (mean sum of squared B-spline weights, per axis)
_NOISE_GAIN = math.sqrt(3.0) / (151.0 / 315.0)


def lattice_noise(p: Patch, sx_mm: float, sy_mm: float | None, salt: int) -> np.ndarray:
    """Smooth noise with lattice spacing (sx, sy) mm, about zero mean and unit std."""
    sy_mm = sx_mm if sy_mm is None else sy_mm
    ix, wx = _bspline_weights(p.xs / sx_mm)
    iy, wy = _bspline_weights(p.ys / sy_mm)
    i0, j0 = int(ix.min()) - 1, int(iy.min()) - 1
    nx, ny = int(ix.max()) + 3 - i0, int(iy.max()) + 3 - j0
    grid = hash_unit(np.arange(i0, i0 + nx)[None, :], np.arange(j0, j0 + ny)[:, None], salt)
    grid = ((grid * 2.0 - 1.0) * _NOISE_GAIN).astype(np.float32)
    rows = iy - j0 - 1
    cols = ix - i0 - 1
    if nx <= 48 and ny <= 48:
        # coarse lattice: two small dense products (B-spline matrices have 4 entries a row)
        my = np.zeros((p.h, ny), np.float32)
        mx = np.zeros((p.w, nx), np.float32)
        for k in range(4):
            my[np.arange(p.h), rows + k] = wy[k]
            mx[np.arange(p.w), cols + k] = wx[k]
        return (my @ grid) @ mx.T
    a = wy[0][:, None] * grid[rows]
    for k in range(1, 4):
        a += wy[k][:, None] * grid[rows + k]
    out = wx[0][None, :] * a[:, cols]
    for k in range(1, 4):
        out += wx[k][None, :] * a[:, cols + k]
    return out


def fbm(p: Patch, base_mm: float, octaves: int, salt: int, gain: float = 0.5, lacunarity: float = 2.0,
        aspect: float = 1.0) -> np.ndarray:
    """Sum of ``octaves`` lattice noises from spacing ``base_mm`` down; unit std overall.

    ``aspect`` > 1 stretches features along x (spacing x = aspect * spacing y).
    """
    total = p.full(0.0)
    norm = 0.0
    amp, spacing = 1.0, base_mm
    for k in range(octaves):
        if spacing < 0.5 * p.mm_per_px:  # finer than the pixels: nothing left to see
            break
        total += amp * lattice_noise(p, spacing * aspect, spacing, sub_salt(salt, "oct", k))
        norm += amp * amp
        amp *= gain
        spacing /= lacunarity
    return total / np.float32(math.sqrt(norm) if norm else 1.0)


def pixel_noise(p: Patch, salt: int) -> np.ndarray:
    """Independent uniform [-1, 1) per map pixel (fixed to the ground, not the sensor)."""
    xs = np.arange(p.x0, p.x0 + p.w)[None, :]
    ys = np.arange(p.y0, p.y0 + p.h)[:, None]
    return (hash_unit(xs, ys, salt) * 2.0 - 1.0).astype(np.float32)


class Cells:
    """World cells of size (cx, cy) mm shifted by (ox, oy) mm, as the block sees them.

    ``rand(k)`` is the k-th uniform attribute of every cell touching the block (a small
    (rows, cols) grid); ``expand`` spreads a per-cell grid to the block's pixels; ``lx, ly``
    are the pixel positions inside their cell in mm (1-D, column-wise and row-wise).
    """

    def __init__(self, p: Patch, cx: float, cy: float, salt: int, ox: float = 0.0, oy: float = 0.0) -> None:
        tx = (p.xs - ox) / cx
        ty = (p.ys - oy) / cy
        ci = np.floor(tx).astype(np.int64)
        cj = np.floor(ty).astype(np.int64)
        self.i0, self.j0 = int(ci.min()), int(cj.min())
        self.ci, self.cj = ci - self.i0, cj - self.j0
        self.nx, self.ny = int(ci.max()) - self.i0 + 1, int(cj.max()) - self.j0 + 1
        self.lx = ((tx - ci) * cx).astype(np.float32)
        self.ly = ((ty - cj) * cy).astype(np.float32)
        self.cx, self.cy, self.salt = cx, cy, salt
        self._gi = np.arange(self.i0, self.i0 + self.nx)[None, :]
        self._gj = np.arange(self.j0, self.j0 + self.ny)[:, None]

    def rand(self, k: int) -> np.ndarray:
        return hash_unit(self._gi, self._gj, sub_salt(self.salt, k)).astype(np.float32)

    def expand(self, grid: np.ndarray) -> np.ndarray:
        return grid[self.cj][:, self.ci]


def blobs(p: Patch, cell_mm: float, salt: int, presence: float, r_min: float, r_max: float,
          elong: tuple[float, float] = (1.0, 1.6), angle: tuple[float, float] | None = None,
          offset: tuple[float, float] = (0.0, 0.0), cell_y_mm: float | None = None,
          edge_px: float = 1.0) -> "Blobs":
    """One layer of elliptic objects, at most one per cell and inside it.

    Returns coverage in [0, 1], profile (1 at the centre falling to 0 at the rim), the
    object's own random number in [0, 1) per pixel, and the pixel's offset from the
    object's centre in units of its long semi-axis (for shading).
    ``angle``: (mean, spread) in radians of the long axis; None for uniform.
    """
    cy_mm = cell_mm if cell_y_mm is None else cell_y_mm
    c = Cells(p, cell_mm, cy_mm, salt, *offset)
    u_present, u_r, u_e, u_a, u_x, u_y, u_v = (c.rand(k) for k in range(7))
    b = r_min + (r_max - r_min) * u_r                      # short semi-axis, mm
    a = b * (elong[0] + (elong[1] - elong[0]) * u_e)       # long semi-axis, mm
    lim = 0.5 * min(cell_mm, cy_mm)
    a = np.minimum(a, lim * 0.98)
    b = np.minimum(b, a)
    if angle is None:
        th = u_a * np.float32(math.pi)
    else:
        th = np.float32(angle[0]) + np.float32(angle[1]) * (u_a * 2 - 1)
    # centre anywhere that keeps the ellipse's bounding box inside the cell
    cos, sin = np.cos(th), np.sin(th)
    ex = np.sqrt((a * cos) ** 2 + (b * sin) ** 2)
    ey = np.sqrt((a * sin) ** 2 + (b * cos) ** 2)
    mx = ex + (cell_mm - 2 * ex) * u_x
    my = ey + (cy_mm - 2 * ey) * u_y
    # quadratic form of the ellipse, absent objects get an empty one
    ia2, ib2 = 1.0 / (a * a), 1.0 / (b * b)
    qa = cos * cos * ia2 + sin * sin * ib2
    qb = 2 * cos * sin * (ia2 - ib2)
    qc = sin * sin * ia2 + cos * cos * ib2
    absent = u_present >= presence
    qa = np.where(absent, np.float32(1e6), qa).astype(np.float32)
    dx = c.lx[None, :] - c.expand(mx)
    dy = c.ly[:, None] - c.expand(my)
    d2 = c.expand(qa) * (dx * dx)
    d2 += c.expand(qb.astype(np.float32)) * (dx * dy)
    d2 += c.expand(qc.astype(np.float32)) * (dy * dy)
    d = np.sqrt(d2)
    # coverage with an anti-aliased rim: from 1 to 0 over one pixel centred on the outline
    inv_soft = c.expand((b / (edge_px * p.mm_per_px)).astype(np.float32))
    cover = clip01((1.0 - d) * inv_soft + 0.5)
    profile = np.maximum(1.0 - d2, 0.0, out=d2)
    ia = c.expand((1.0 / a).astype(np.float32))
    return Blobs(cover, profile, c.expand(u_v), dx * ia, dy * ia)


@dataclass
class Blobs:
    cover: np.ndarray
    prof: np.ndarray
    u: np.ndarray
    dx: np.ndarray
    dy: np.ndarray


@dataclass
class Voronoi:
    """Worley (cellular) field: nearest and second-nearest feature point of every pixel."""

    f1: np.ndarray      # distance to the nearest feature point, mm
    f2: np.ndarray      # distance to the second nearest, mm
    u: np.ndarray       # the nearest point's own random number in [0, 1)
    v: np.ndarray       # a second random number of the nearest point
    dx: np.ndarray      # pixel minus nearest point, mm
    dy: np.ndarray


def voronoi(p: Patch, cell_mm: float, salt: int) -> Voronoi:
    """One feature point per world cell (uniform in the cell); 3x3 neighbourhood search."""
    c = Cells(p, cell_mm, cell_mm, salt)
    # attribute grids with a one-cell border so that neighbours exist
    gi = np.arange(c.i0 - 1, c.i0 + c.nx + 1)[None, :]
    gj = np.arange(c.j0 - 1, c.j0 + c.ny + 1)[:, None]
    px = (hash_unit(gi, gj, sub_salt(salt, "px")) * cell_mm).astype(np.float32)
    py = (hash_unit(gi, gj, sub_salt(salt, "py")) * cell_mm).astype(np.float32)
    pu = hash_unit(gi, gj, sub_salt(salt, "pu")).astype(np.float32)
    pv = hash_unit(gi, gj, sub_salt(salt, "pv")).astype(np.float32)
    shape = (p.h, p.w)
    d1 = np.full(shape, np.inf, np.float32)   # squared distances
    d2 = np.full(shape, np.inf, np.float32)
    bx = np.zeros(shape, np.float32)
    by = np.zeros(shape, np.float32)
    stride = px.shape[1]
    best = np.zeros(shape, np.float32)        # flat grid offset of the nearest neighbour cell
    for oj in (-1, 0, 1):
        rows = c.cj + 1 + oj
        for oi in (-1, 0, 1):
            cols = c.ci + 1 + oi
            dx = c.lx[None, :] - (px[rows][:, cols] + np.float32(oi * cell_mm))
            dy = c.ly[:, None] - (py[rows][:, cols] + np.float32(oj * cell_mm))
            d = dx * dx + dy * dy
            nearer = (d < d1).view(np.int8)
            np.minimum(d2, np.maximum(d, d1), out=d2)
            np.minimum(d1, d, out=d1)
            # branch-free selection (np.where is slow on large arrays)
            best += (np.float32(oj * stride + oi) - best) * nearer
            bx += (dx - bx) * nearer
            by += (dy - by) * nearer
    flat = ((c.cj + 1) * stride)[:, None] + (c.ci + 1)[None, :] + best.astype(np.int64)
    u, v = pu.ravel().take(flat), pv.ravel().take(flat)
    f1, f2 = np.sqrt(d1), np.sqrt(d2)
    return Voronoi(f1, f2, u, v, bx, by)


def clip01(x: np.ndarray) -> np.ndarray:
    """Clip to [0, 1] in place (faster than np.clip)."""
    np.maximum(x, 0.0, out=x)
    return np.minimum(x, 1.0, out=x)


def smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = clip01((x - e0) * (1.0 / (e1 - e0)))
    return t * t * (3 - 2 * t)


# ----------------------------------------------------------------------------- families
# Each family: f(patch, salt) -> float32 image in about [0, 1]. Blurs need a margin, so
# they render a grown patch and crop.
LIGHT = (0.6, -0.8)  # direction the light comes from (x right, y down), for relief shading


def oriented_kernel(sigma_long_px: float, sigma_short_px: float, angle: float) -> np.ndarray:
    """Normalised anisotropic Gaussian kernel, long axis at ``angle`` (radians, x to y)."""
    r = int(math.ceil(3.0 * max(sigma_long_px, sigma_short_px, 0.5)))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float64)
    a = xx * math.cos(angle) + yy * math.sin(angle)
    b = -xx * math.sin(angle) + yy * math.cos(angle)
    k = np.exp(-0.5 * ((a / max(sigma_long_px, 0.3)) ** 2 + (b / max(sigma_short_px, 0.3)) ** 2))
    return (k / k.sum()).astype(np.float32)


def smeared_noise(p: Patch, salt: int, long_mm: float, short_mm: float, angle: float) -> np.ndarray:
    """Per-map-pixel noise smeared by an oriented Gaussian; unit std."""
    import cv2

    k = oriented_kernel(long_mm / p.mm_per_px, short_mm / p.mm_per_px, angle)
    m = k.shape[0] // 2 + 1
    g = p.grown(m)
    out = cv2.filter2D(pixel_noise(g, salt), -1, k, borderType=cv2.BORDER_REFLECT)
    gain = 1.0 / (math.sqrt(1.0 / 3.0) * math.sqrt(float((k.astype(np.float64) ** 2).sum())))
    return np.ascontiguousarray(out[m:m + p.h, m:m + p.w]) * np.float32(gain)


def _carpet(p: Patch, s: int) -> np.ndarray:
    """Loop-pile carpet: rows of tufts (heathered yarn), fibres leaning one way, dark gaps."""
    pitch_y, pitch_x = 3.0, 2.6
    row = np.floor(p.ys / pitch_y).astype(np.int64)
    ly = (p.ys / pitch_y - row).astype(np.float32)[:, None]             # 0..1 across the row
    row_shift = hash_unit(0, row, sub_salt(s, "rowshift")) * pitch_x    # per-row stagger, mm
    tx = (p.xs[None, :] + row_shift[:, None]) / pitch_x
    col = np.floor(tx).astype(np.int64)
    lx = (tx - col).astype(np.float32)
    # per-tuft random numbers: hash the small (row, column) grid, then look pixels up
    c0 = int(col.min())
    ncol = int(col.max()) - c0 + 1
    gcol = np.arange(c0, c0 + ncol)[None, :]
    flat = np.arange(len(row))[:, None] * ncol + (col - c0)
    u1 = hash_unit(gcol, row[:, None], sub_salt(s, "tuft")).astype(np.float32).ravel().take(flat)
    u2 = hash_unit(gcol, row[:, None], sub_salt(s, "tuft2")).astype(np.float32).ravel().take(flat)
    # heathered yarn: a strand keeps its colour over a few consecutive tufts of a row
    run = hash_unit(gcol // 3, row[:, None], sub_salt(s, "strand")).astype(np.float32).ravel().take(flat)
    value = 0.46 + 0.12 * (u2 - 0.5)
    value = value + (run < 0.14) * (0.22 + 0.12 * u2) - ((run > 0.88) * 0.18)
    # a tuft is a loop leaning to +x: its centre shifts with the row position, its size
    # varies from tuft to tuft; it stays inside its cell (no seams between cells)
    size = 0.30 + 0.12 * u2
    cxl = 0.5 + (0.5 - size) * (0.6 * (ly - 0.5) + 0.8 * (u1 - 0.5))
    cyl = 0.5 + (0.45 - size) * (u1 - 0.5)
    bump = np.clip(1.0 - ((lx - cxl) / size) ** 2 - ((ly - cyl) / (size + 0.05)) ** 2, 0.0, 1.0)
    img = value * (0.45 + 0.55 * np.sqrt(bump))
    # fibres: fine streaks leaning diagonally, plus a coarser fuzz
    img = img * (1.0 + 0.30 * smeared_noise(p, sub_salt(s, "fibre"), 1.2, 0.2, 0.6)
                 + 0.15 * smeared_noise(p, sub_salt(s, "fuzz"), 0.7, 0.6, 0.0))
    # wear, dirt and shading, low frequency
    img *= 1.0 + 0.10 * fbm(p, 120.0, 3, sub_salt(s, "wear"))
    img += 0.03 * fbm(p, 14.0, 2, sub_salt(s, "dirt"))
    return img


def _aggregate(p: Patch, s: int, cell: float, gap: tuple[float, float], binder: float, presence: float,
               bright: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Packed angular stones (Voronoi cells shrunk by a per-stone gap) in binder.

    Returns (value, stone coverage)."""
    vo = voronoi(p, cell, sub_salt(s, "agg"))
    edge = 0.5 * (vo.f2 - vo.f1)                      # distance to the cell border, mm
    g = gap[0] + (gap[1] - gap[0]) * vo.v              # each stone its own gap to the binder
    soft = 0.6 * p.mm_per_px
    cover = smoothstep(g - soft, g + soft, edge) * (vo.u < presence)
    # relief: stones are domes; the side facing the light is brighter, rims darker
    height = smoothstep(g, g + 0.35 * cell, edge)
    r = np.maximum(vo.f1 + edge, 1e-3)
    slope = (vo.dx * LIGHT[0] + vo.dy * LIGHT[1]) / r
    tone = bright[0] + (bright[1] - bright[0]) * (vo.u / max(presence, 1e-6)) ** 1.3
    stone = tone * (0.75 + 0.25 * height) * (1.0 - 0.3 * slope * (1 - height))
    value = binder + (stone - binder) * cover
    return value, cover


def _coarse_asphalt(p: Patch, s: int) -> np.ndarray:
    """Coarse asphalt: large angular stones in dark binder, fine sand between, pits."""
    value, covered = _aggregate(p, s, cell=7.0, gap=(0.25, 1.2), binder=0.13, presence=0.92, bright=(0.25, 0.75))
    sand = blobs(p, 1.3, sub_salt(s, "sand"), presence=0.6, r_min=0.2, r_max=0.5)
    value = value + (0.16 + 0.3 * sand.u - value) * sand.cover * (1 - covered)
    value *= 1.0 + 0.25 * lattice_noise(p, 1.2, None, sub_salt(s, "stone_tex")) * covered
    pit = blobs(p, 10.0, sub_salt(s, "pit"), presence=0.2, r_min=0.7, r_max=2.2, elong=(1.0, 2.0))
    value = value * (1.0 - 0.85 * pit.cover * (0.5 + 0.5 * pit.prof))
    value += 0.04 * pixel_noise(p, sub_salt(s, "grit"))
    value *= 1.0 + 0.12 * fbm(p, 150.0, 3, sub_salt(s, "tone"))
    return value * 1.15


def _fine_asphalt(p: Patch, s: int) -> np.ndarray:
    """Fine asphalt: small grains densely packed, binder and tiny voids."""
    value, covered = _aggregate(p, s, cell=2.3, gap=(0.12, 0.5), binder=0.2, presence=0.92, bright=(0.28, 0.72))
    void = blobs(p, 4.0, sub_salt(s, "void"), presence=0.25, r_min=0.3, r_max=0.9)
    value = value * (1.0 - 0.7 * void.cover)
    value += 0.05 * pixel_noise(p, sub_salt(s, "grit"))
    value *= 1.0 + 0.10 * fbm(p, 140.0, 3, sub_salt(s, "tone"))
    value += 0.03 * fbm(p, 20.0, 2, sub_salt(s, "patch"))
    return value * 1.3


def _concrete(p: Patch, s: int) -> np.ndarray:
    """Smooth concrete: low-contrast mottling, sand, sparse pores and broad stains."""
    value = 0.56 + 0.035 * fbm(p, 80.0, 5, sub_salt(s, "mottle"), gain=0.55)
    value += 0.018 * fbm(p, 2.5, 2, sub_salt(s, "sand"))
    value += 0.02 * pixel_noise(p, sub_salt(s, "grit"))
    # stains: soft large blotches where a low-frequency field is high
    stain = smoothstep(0.8, 1.8, fbm(p, 90.0, 3, sub_salt(s, "stain")))
    value -= 0.08 * stain * (0.7 + 0.3 * lattice_noise(p, 6.0, None, sub_salt(s, "stain_tex")))
    spot = blobs(p, 60.0, sub_salt(s, "spot"), presence=0.3, r_min=6.0, r_max=22.0, elong=(1.0, 2.0), edge_px=6.0)
    value += 0.05 * (spot.u - 0.6) * spot.cover
    # aggregate that shows through: faint lighter flecks
    fleck = blobs(p, 1.9, sub_salt(s, "fleck"), presence=0.7, r_min=0.2, r_max=0.6, elong=(1.0, 1.8))
    value += np.where(fleck.u < 0.55, 0.10, -0.08) * (0.4 + 0.6 * fleck.u) * fleck.cover
    grain = blobs(p, 6.0, sub_salt(s, "grain"), presence=0.7, r_min=0.9, r_max=2.4, elong=(1.0, 1.8), edge_px=1.5)
    value += np.where(grain.u < 0.5, 0.08, -0.07) * (0.5 + 0.5 * grain.u) * grain.cover
    # pores: small dark holes, two sizes
    for k, (cell, pr, r0, r1) in enumerate(((4.5, 0.3, 0.3, 0.8), (11.0, 0.4, 0.6, 1.8))):
        pore = blobs(p, cell, sub_salt(s, "pore", k), presence=pr, r_min=r0, r_max=r1, elong=(1.0, 1.5))
        value = value * (1.0 - (0.4 + 0.35 * pore.u) * pore.cover * (0.6 + 0.4 * pore.prof))
    return value


def _tiles(p: Patch, s: int) -> np.ndarray:
    """Square tiles with grout; each tile has its own tone, cloudiness and speckle."""
    pitch, grout = 120.0, 3.0
    cx = Cells(p, pitch, pitch, sub_salt(s, "tile"))
    tone = cx.expand(0.52 + 0.10 * (cx.rand(0) - 0.5))
    cloud_amp = cx.expand(0.015 + 0.035 * cx.rand(1))
    value = tone + cloud_amp * fbm(p, 25.0, 3, sub_salt(s, "cloud"))
    # speckle (terrazzo-like chips), dark and light, several sizes
    # (cell sizes are incommensurate and sparse so that no lattice shows)
    for k, (cell, pr, r0, r1, amp) in enumerate(((2.3, 0.45, 0.25, 0.7, -0.2), (3.7, 0.3, 0.25, 0.8, 0.16),
                                                  (8.3, 0.35, 0.6, 2.2, -0.15))):
        sp = blobs(p, cell, sub_salt(s, "speck", k), presence=pr, r_min=r0, r_max=r1, elong=(1.0, 2.2),
                   offset=(0.37 * k * cell, 0.61 * k * cell))
        value = value + amp * (0.4 + 0.6 * sp.u) * sp.cover
    value += 0.025 * pixel_noise(p, sub_salt(s, "grit"))
    # grout: distance to the nearest grid line, a little wavy; a bevel darkens tile edges
    dx = np.minimum(cx.lx, pitch - cx.lx)[None, :]
    dy = np.minimum(cx.ly, pitch - cx.ly)[:, None]
    dist = np.minimum(dx, dy) + 0.4 * lattice_noise(p, 15.0, None, sub_salt(s, "wave"))
    half = grout / 2
    in_grout = smoothstep(half + 0.5 * p.mm_per_px, half - 0.5 * p.mm_per_px, dist)
    bevel = smoothstep(half + 2.0, half, dist) * (1 - in_grout)
    grout_v = 0.30 + 0.05 * fbm(p, 3.0, 2, sub_salt(s, "grout")) + 0.04 * pixel_noise(p, sub_salt(s, "gg"))
    value = value * (1 - 0.12 * bevel)
    value = value + (grout_v - value) * in_grout
    value *= 1.0 + 0.06 * fbm(p, 300.0, 2, sub_salt(s, "light"))
    return value


def _wood(p: Patch, s: int) -> np.ndarray:
    """Wooden planks along x: staggered seams, grain lines, pores and knots."""
    width = 110.0
    row = np.floor(p.ys / width).astype(np.int64)
    ly = (p.ys - row * width).astype(np.float32)                        # mm across the plank
    length = 600.0 + 900.0 * hash_unit(0, row, sub_salt(s, "len"))       # per-row plank length
    shift = hash_unit(1, row, sub_salt(s, "shift")) * length
    tx = (p.xs[None, :] + shift[:, None]) / length[:, None]
    seg = np.floor(tx).astype(np.int64)
    lx = ((tx - seg) * length[:, None]).astype(np.float32)               # mm along the plank
    # per-plank random numbers: hash the small (pixel row, plank) grid, then look up
    s0 = int(seg.min())
    nseg = int(seg.max()) - s0 + 1
    gseg = np.arange(s0, s0 + nseg)[None, :]
    flat = np.arange(len(row))[:, None] * nseg + (seg - s0)
    u_tone, u_per, u_ph = (hash_unit(gseg, row[:, None], sub_salt(s, key)).astype(np.float32).ravel().take(flat)
                           for key in ("ptone", "pper", "pph"))
    period = 2.5 + 4.0 * u_per
    # the grain field: distance across the plank, bent by a slow warp and around knots
    warp = 14.0 * fbm(p, 220.0, 3, sub_salt(s, "warp"), aspect=3.0)
    knot = blobs(p, 240.0, sub_salt(s, "knot"), presence=0.35, r_min=10.0, r_max=24.0, elong=(1.3, 2.0),
                 angle=(0.0, 0.25), cell_y_mm=width, edge_px=4.0)
    core = smoothstep(0.55, 0.65, knot.prof)
    # grain lines part around a knot (pushed away from its centre line)
    field = ly[:, None] + warp + 9.0 * knot.dy * knot.prof * knot.prof * np.minimum(knot.cover * 2, 1.0)
    phase = field / period + u_ph * 10.0
    ring = 0.5 + 0.5 * np.cos(2 * np.pi * phase)
    grain = ring ** 4  # thin dark latewood lines
    earlywood = 0.5 + 0.5 * np.cos(2 * np.pi * (field / (period * 5.3) + u_ph))  # broad light/dark bands
    streak = fbm(p, 40.0, 3, sub_salt(s, "streak"), aspect=12.0)
    value = 0.52 + 0.10 * (u_tone - 0.5) + 0.03 * streak - 0.16 * grain - 0.05 * earlywood
    value += 0.025 * lattice_noise(p, 12.0, 0.5, sub_salt(s, "fine"))
    # pores: short dark dashes along the grain
    pore = blobs(p, 3.0, sub_salt(s, "pore"), presence=0.15, r_min=0.18, r_max=0.3, elong=(3.0, 4.0),
                 angle=(0.0, 0.08), cell_y_mm=1.2)
    value = value * (1 - 0.25 * pore.cover)
    ring_r = np.sqrt(np.maximum(1.0 - knot.prof, 0.0)) + 0.06 * lattice_noise(p, 3.0, None, sub_salt(s, "kring"))
    knot_rings = 0.5 + 0.5 * np.cos(2 * np.pi * 3.5 * ring_r)
    value = value * (1 - core * (0.35 + 0.2 * knot_rings)) - 0.04 * knot.cover * (1 - core)
    value += 0.015 * pixel_noise(p, sub_salt(s, "grit"))
    # seams: along the row boundaries and at the plank ends
    d_row = np.minimum(ly, width - ly)[:, None]
    d_end = np.minimum(lx, length[:, None].astype(np.float32) - lx)
    d = np.minimum(d_row, d_end)
    seam = smoothstep(0.5 + p.mm_per_px, 0.3, d)
    value = value * (1 - 0.6 * seam)
    value *= 1.0 + 0.05 * fbm(p, 400.0, 2, sub_salt(s, "light"))
    return value


_RENDERERS: dict[str, Callable[[Patch, int], np.ndarray]] = {
    "carpet": _carpet,
    "coarse_asphalt": _coarse_asphalt,
    "concrete": _concrete,
    "fine_asphalt": _fine_asphalt,
    "tiles": _tiles,
    "wood": _wood,
}


def texture_salt(seed: int, family: str) -> int:
    """The world seed of one texture, stable in (seed, family name)."""
    return stable_seed("groundret.synth", int(seed), family)


def render_patch(family: str, salt: int, x0: int, y0: int, w: int, h: int, mm_per_px: float) -> np.ndarray:
    """The world block of map pixels [x0, x0+w) x [y0, y0+h) of a family, float32 in [0, 1]."""
    if family not in _RENDERERS:
        raise KeyError(family)
    out = _RENDERERS[family](Patch(int(x0), int(y0), int(w), int(h), float(mm_per_px)), int(salt))
    return clip01(out.astype(np.float32, copy=False))
