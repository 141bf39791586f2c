"""The six procedural ground-texture families.

Every family is a deterministic function of *world* coordinates: ``render_patch`` draws
the axis-aligned block of map pixels ``[x0, x0 + w) x [y0, y0 + h)`` from the hashed
noise, cell objects (grains, pores, tufts, speckle, knots, planks, tiles; layers of
different, incommensurate cell sizes hide the lattice) and Worley fields (asphalt stones)
of ``primitives``.

Nothing global is held: two blocks that overlap show the same ground in the shared part,
whatever their size, so a map of any area is rendered one camera footprint at a time.
Features are sized in millimetres (``mm_per_px`` converts), so a texture looks the same
physically at every resolution.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from groundret.data.synth.primitives import (Cells, Patch, blobs, clip01, fbm, hash_unit, lattice_noise, pixel_noise,
                                             smeared_noise, smoothstep, stable_seed, sub_salt, voronoi)

FAMILIES = ("carpet", "coarse_asphalt", "concrete", "fine_asphalt", "tiles", "wood")


# ----------------------------------------------------------------------------- families
# Each family: f(patch, salt) -> float32 image in about [0, 1]. Blurs need a margin, so
# they render a grown patch and crop.
LIGHT = (0.6, -0.8)  # direction the light comes from (x right, y down), for relief shading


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
