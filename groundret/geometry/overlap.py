"""Exact footprint overlap (SPEC section 2), vectorised over pairs.

``o(q, r) = area(F_q ∩ F_r) / area(F_q)`` with ``F = T · {(0,0), (W,0), (W,H), (0,H)}``.
Footprints are convex quadrilaterals; their intersection is computed exactly by
Sutherland-Hodgman clipping of padded vertex arrays, for many pairs at once. Pairs whose
circumscribed circles do not touch are pruned with a k-d tree on footprint centres.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

MAX_VERTICES = 8  # a convex quad clipped by four half-planes has at most 8 vertices
CHUNK_PAIRS = 262_144  # bounds the temporary memory of one clipping pass


def image_corners(size: tuple[int, int]) -> np.ndarray:
    """(4, 2) corners (0,0), (W,0), (W,H), (0,H) of a W x H image."""
    w, h = size
    return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])


def footprints(poses: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Map-frame footprints.

    Args:
        poses: (N, 3, 3) image-to-map matrices.
        size: (W, H) of the images in pixels.
    Returns:
        (N, 4, 2) corner coordinates in map pixels.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3, 3)
    corners = np.concatenate([image_corners(size), np.ones((4, 1))], axis=1)  # (4, 3)
    mapped = np.einsum("nij,kj->nki", poses, corners)
    return mapped[..., :2] / mapped[..., 2:3]


def centres(poses: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N, 2) map coordinates of the image centres (W/2, H/2)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3, 3)
    c = np.array([size[0] / 2.0, size[1] / 2.0, 1.0])
    mapped = poses @ c
    return mapped[:, :2] / mapped[:, 2:3]


def signed_area(polys: np.ndarray, counts: np.ndarray | None = None) -> np.ndarray:
    """Shoelace area of (N, M, 2) polygons with ``counts`` valid leading vertices (default M)."""
    n, m = polys.shape[:2]
    if counts is None:
        nxt = np.roll(polys, -1, axis=1)
        return 0.5 * np.sum(polys[..., 0] * nxt[..., 1] - polys[..., 1] * nxt[..., 0], axis=1)
    idx = np.arange(m)[None, :]
    nxt_idx = np.where(idx + 1 < counts[:, None], idx + 1, 0)
    nxt = np.take_along_axis(polys, nxt_idx[..., None], axis=1)
    cross = polys[..., 0] * nxt[..., 1] - polys[..., 1] * nxt[..., 0]
    return 0.5 * np.sum(np.where(idx < counts[:, None], cross, 0.0), axis=1)


def _counter_clockwise(quads: np.ndarray) -> np.ndarray:
    flip = signed_area(quads) < 0
    if np.any(flip):
        quads = quads.copy()
        quads[flip] = quads[flip][:, ::-1]
    return quads


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intersection polygons of pairs of convex quadrilaterals.

    Args:
        subject: (N, 4, 2) quads; clip: (N, 4, 2) quads (any winding).
    Returns:
        vertices (N, 8, 2), counts (N,): the first ``counts[i]`` vertices of row i, CCW,
        form the intersection (count 0 where the quads do not intersect).
    """
    n = subject.shape[0]
    subject = _counter_clockwise(np.asarray(subject, dtype=np.float64))
    clip = _counter_clockwise(np.asarray(clip, dtype=np.float64))
    x, y = subject[..., 0].copy(), subject[..., 1].copy()
    counts = np.full(n, 4, dtype=np.int64)
    rows = np.arange(n)[:, None]
    for e in range(4):
        # After e clips a polygon has at most 4 + e vertices: arrays grow by one column a pass.
        width = x.shape[1]
        idx = np.arange(width)[None, :]
        ax, ay = clip[:, e, 0:1], clip[:, e, 1:2]
        ex, ey = clip[:, (e + 1) % 4, 0:1] - ax, clip[:, (e + 1) % 4, 1:2] - ay
        live = idx < counts[:, None]
        prev_idx = np.where(idx == 0, np.maximum(counts[:, None] - 1, 0), idx - 1)
        px, py = x[rows, prev_idx], y[rows, prev_idx]
        s_cur = ex * (y - ay) - ey * (x - ax)
        s_prev = s_cur[rows, prev_idx]
        in_cur = s_cur >= 0
        crossing = live & (in_cur != (s_prev >= 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(crossing, s_prev / (s_prev - s_cur), 0.0)
        # Per input vertex: slot 2i the crossing point, slot 2i+1 the vertex itself.
        cand_x = np.stack([px + t * (x - px), x], axis=2).reshape(n, 2 * width)
        cand_y = np.stack([py + t * (y - py), y], axis=2).reshape(n, 2 * width)
        keep = np.stack([crossing, live & in_cur], axis=2).reshape(n, 2 * width)
        out_width = width + 1
        pos = np.where(keep, np.minimum(np.cumsum(keep, axis=1) - 1, out_width - 1), out_width)
        x = np.zeros((n, out_width + 1))
        y = np.zeros((n, out_width + 1))
        np.put_along_axis(x, pos, cand_x, axis=1)
        np.put_along_axis(y, pos, cand_y, axis=1)
        x, y = x[:, :out_width], y[:, :out_width]
        counts = np.minimum(keep.sum(axis=1), out_width)
    counts = np.where(counts >= 3, counts, 0)
    return np.stack([x, y], axis=2), counts


def _clipped_edge_integral(p: np.ndarray, q: np.ndarray, keep_same_direction: bool) -> np.ndarray:
    """Green's-theorem contribution of the parts of p's edges that lie inside convex q.

    ``p``, ``q``: (N, 4, 2) CCW quads. Each edge of p is clipped to q's four half-planes
    (Cyrus-Beck); the kept segment adds ``cross(start, end) / 2``. Edges lying exactly on an
    edge of q are kept once: by p when both run the same way (``keep_same_direction``),
    never when they run opposite ways (the shared boundary then has no area).
    Returns (N,) sums.
    """
    p0 = p[:, :, None, :]                       # (N, 4 edges of p, 1, 2)
    d = (np.roll(p, -1, axis=1) - p)[:, :, None, :]
    a = q[:, None, :, :]                        # (N, 1, 4 half-planes of q, 2)
    e = (np.roll(q, -1, axis=1) - q)[:, None, :, :]
    s0 = e[..., 0] * (p0[..., 1] - a[..., 1]) - e[..., 1] * (p0[..., 0] - a[..., 0])
    s1 = s0 + e[..., 0] * d[..., 1] - e[..., 1] * d[..., 0]
    den = s1 - s0
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cross = -s0 / den
    lo = np.where(den > 0, t_cross, 0.0).max(axis=2).clip(0.0, None)
    hi = np.where(den < 0, t_cross, 1.0).min(axis=2).clip(None, 1.0)
    outside = (den == 0) & (s0 < 0)
    collinear = (den == 0) & (s0 == 0)
    if keep_same_direction:
        same = (e[..., 0] * d[..., 0] + e[..., 1] * d[..., 1]) > 0
        outside |= collinear & ~same
    else:
        outside |= collinear
    valid = (hi > lo) & ~outside.any(axis=2)
    d = d[:, :, 0, :]
    start = p + lo[..., None] * d
    end = p + hi[..., None] * d
    cross = start[..., 0] * end[..., 1] - start[..., 1] * end[..., 0]
    return 0.5 * np.where(valid, cross, 0.0).sum(axis=1)


def intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact area of the intersection of pairs of convex quads (N, 4, 2) -> (N,)."""
    a = _counter_clockwise(np.asarray(a, dtype=np.float64))
    b = _counter_clockwise(np.asarray(b, dtype=np.float64))
    origin = a[:, :1, :]  # local coordinates keep the cross products small
    a, b = a - origin, b - origin
    return np.maximum(_clipped_edge_integral(a, b, True) + _clipped_edge_integral(b, a, False), 0.0)


def pair_overlap(query_quads: np.ndarray, reference_quads: np.ndarray) -> np.ndarray:
    """o = area(Fq ∩ Fr) / area(Fq) for (N, 4, 2) query and reference quads -> (N,) in [0, 1]."""
    if len(query_quads) == 0:
        return np.zeros(0)
    own = np.abs(signed_area(np.asarray(query_quads, dtype=np.float64)))
    return np.clip(intersection_area(query_quads, reference_quads) / own, 0.0, 1.0)


def circumradius(quads: np.ndarray) -> np.ndarray:
    centre = quads.mean(axis=1, keepdims=True)
    return np.sqrt(((quads - centre) ** 2).sum(-1)).max(axis=1)


def candidate_pairs(query_quads: np.ndarray, reference_quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (qi, ri) whose circumscribed circles intersect; all others have zero overlap."""
    if len(query_quads) == 0 or len(reference_quads) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    qc, rc = query_quads.mean(axis=1), reference_quads.mean(axis=1)
    qr, rr = circumradius(query_quads), circumradius(reference_quads)
    tree = cKDTree(rc)
    lists = tree.query_ball_point(qc, r=qr + rr.max(), return_sorted=False)
    lengths = np.fromiter((len(l) for l in lists), dtype=np.int64, count=len(lists))
    qi = np.repeat(np.arange(len(query_quads)), lengths)
    ri = np.fromiter((j for l in lists for j in l), dtype=np.int64, count=int(lengths.sum()))
    close = np.hypot(*(qc[qi] - rc[ri]).T) <= qr[qi] + rr[ri]
    qi, ri = qi[close], ri[close]
    # Axis-aligned boxes must overlap too: cheap, and removes most of the remaining misses.
    qlo, qhi = query_quads.min(axis=1), query_quads.max(axis=1)
    rlo, rhi = reference_quads.min(axis=1), reference_quads.max(axis=1)
    boxes = np.all((qlo[qi] <= rhi[ri]) & (rlo[ri] <= qhi[qi]), axis=1)
    return qi[boxes], ri[boxes]


def overlap_matrix(
    query_poses: np.ndarray,
    reference_poses: np.ndarray,
    size: tuple[int, int],
    reference_size: tuple[int, int] | None = None,
) -> sparse.csr_matrix:
    """Exact overlaps of every query with every reference.

    Args:
        query_poses: (Q, 3, 3); reference_poses: (R, 3, 3); size: (W, H) of the images.
    Returns:
        (Q, R) CSR matrix of o(q, r), holding only the pairs with o > 0.
    """
    fq = footprints(query_poses, size)
    fr = footprints(reference_poses, reference_size or size)
    qi, ri = candidate_pairs(fq, fr)
    values = np.empty(len(qi))
    for start in range(0, len(qi), CHUNK_PAIRS):
        sl = slice(start, start + CHUNK_PAIRS)
        values[sl] = pair_overlap(fq[qi[sl]], fr[ri[sl]])
    keep = values > 0
    return sparse.csr_matrix((values[keep], (qi[keep], ri[keep])), shape=(len(fq), len(fr)))


def intersection_polygon(query_pose: np.ndarray, reference_pose: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(V, 2) map-frame intersection polygon of two footprints (V = 0 when disjoint)."""
    fq = footprints(query_pose, size)
    fr = footprints(reference_pose, size)
    verts, counts = clip_convex(fq, fr)
    return verts[0, : counts[0]].copy()


def overlap_shapely(query_poses: np.ndarray, reference_poses: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Slow, literal reference: a shapely double loop -> dense (Q, R) overlaps."""
    from shapely.geometry import Polygon

    fq = [Polygon(p) for p in footprints(query_poses, size)]
    fr = [Polygon(p) for p in footprints(reference_poses, size)]
    out = np.zeros((len(fq), len(fr)))
    for i, q in enumerate(fq):
        for j, r in enumerate(fr):
            out[i, j] = q.intersection(r).area / q.area
    return out
