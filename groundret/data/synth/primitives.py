"""Deterministic building blocks of the procedural ground textures.

Everything is a function of *world* coordinates: a ``Patch`` is the axis-aligned block of
map pixels ``[x0, x0 + w) x [y0, y0 + h)`` (pixel ``(j, i)`` of the block is centred on map
pixel ``(x0 + j + 0.5, y0 + i + 0.5)``), and the fields drawn on it are

* multi-octave lattice noise: uniform values on an integer lattice, hashed from
  ``(ix, iy, salt)`` and interpolated with cubic B-splines (separable, evaluated on the
  block's rows and columns only), and
* discrete objects (``blobs``) that live in world cells: each cell hashes
  ``(cell ix, cell iy, salt)`` into its object's parameters and every object stays inside
  its own cell, so a pixel only ever looks at the one cell it lies in, and
* Worley (Voronoi) fields: one hashed feature point per cell, nearest and second-nearest
  searched in the 3x3 neighbouring cells.

The hash is splitmix64 arithmetic on numpy ``uint64`` (wrapping), never Python's ``hash()``,
so the same seed gives the same bytes on every run and machine.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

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
    """The salt of one layer or attribute, derived from its parent's salt."""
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


# ----------------------------------------------------------------------------- oriented smear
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
