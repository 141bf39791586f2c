"""One query's pose from its local features (Micro-GPS style, Zhang et al. 2019): ratio-tested
matches against a TextureMap, voting on (x, y, angle) cells, 2-point rigid RANSAC, least squares."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from groundret.geometry import rigid as g2
from groundret.localization.conf import LocalizeConf
from groundret.localization.texture_map import ANGLE_SIGN, Matcher, TextureMap

# Why a query found no pose, each a step a user can act on: the image gives too few keypoints
# (the stage adds their count and the image's contrast), the candidates hold no match, the
# matches agree on no pose, or the pose they agree on has too little support.
REASONS = ("too few keypoints", "no candidates", "too few matches", "no consistent vote", "too few inliers")
# A pose found that the ground truth refutes (the stage adds the errors).
WRONG_POSE = "pose disagrees with the truth"


@dataclass
class QueryOutcome:
    """Result of localizing one query image."""

    pose: np.ndarray | None          # (3, 3) image -> map, or None
    reason: str                      # "" on success, else one of REASONS (the stage may add details)
    candidates: int = 0              # candidate references
    keypoints: int = 0               # query keypoints
    matches: int = 0                 # matches passing the ratio test
    votes: int = 0                   # matches in the winning voting neighbourhood
    inliers: int = 0
    times: dict[str, float] = field(default_factory=dict)   # ms per stage
    ref_inliers: dict[int, int] = field(default_factory=dict)  # reference index -> inlier matches
    ref_matches: dict[int, int] = field(default_factory=dict)  # reference index -> ratio-test matches
    whole_map: bool = False          # a top k's try that fell back to every reference
    deeper: bool = False             # a top k's query that was tried against the retrieval's deeper ranking
    trace: "MatchExplanation | None" = None  # every intermediate of the last try, where asked for


@dataclass
class MatchExplanation:
    """One try's intermediates, for inspection (the viewer): what ``localize_features`` computes
    and throws away.

    keypoints: (n, 2) query keypoints, SPEC image px. For each ratio-tested match m:
    ``query_kp[m]`` its query keypoint, ``query_xy[m]`` the query position it pairs with the map
    point (the keypoint's own, or on a grid of keypoints its sub-cell refinement, ``subcell``),
    ``reference[m]`` its reference index, ``ref_uv[m]`` the
    matched keypoint in that reference's image px, ``map_xy[m]`` in map px, ``voted[m]`` in the
    winning vote's neighbourhood, ``inlier[m]`` a final RANSAC inlier. ``candidates``: the
    references matched against; ``tries`` and ``times_ms``: of the whole query.
    """

    keypoints: np.ndarray
    query_kp: np.ndarray
    query_xy: np.ndarray
    reference: np.ndarray
    ref_uv: np.ndarray
    map_xy: np.ndarray
    voted: np.ndarray
    inlier: np.ndarray
    pose: np.ndarray | None
    reason: str
    candidates: np.ndarray
    tries: int = 1
    times_ms: dict[str, float] = field(default_factory=dict)

    @property
    def matches(self) -> int:
        return len(self.query_kp)

    @property
    def inliers(self) -> int:
        return int(self.inlier.sum())

    def best_references(self, n: int = 2) -> list[int]:
        """The ``n`` references with most inliers (then most matches), best first."""
        if not len(self.reference):
            return []
        refs = np.unique(self.reference)
        inl = np.array([int(np.sum(self.inlier[self.reference == r])) for r in refs])
        cnt = np.array([int(np.sum(self.reference == r)) for r in refs])
        order = np.lexsort((refs, -cnt, -inl))
        return [int(refs[i]) for i in order[:n]]


def explanation(qkps: np.ndarray, q: np.ndarray, src: np.ndarray, r: np.ndarray, voted: np.ndarray,
                inlier: np.ndarray, pose: np.ndarray | None, reason: str, tmap: TextureMap, candidates: np.ndarray,
                poses: np.ndarray) -> MatchExplanation:
    """A try's ``MatchExplanation``; ``src`` (M, 2) the matches' query positions, ``poses``
    (R, 3, 3) the texture's reference poses."""
    refs = tmap.ref_of[r] if len(r) else np.zeros(0, np.int64)
    uv = np.zeros((len(r), 2))
    if len(r):
        inv = np.linalg.inv(poses[refs])
        h = np.concatenate([tmap.xy[r], np.ones((len(r), 1))], axis=1)
        uv = np.einsum("nij,nj->ni", inv, h)[:, :2]
    none = np.zeros(len(q), bool)
    return MatchExplanation(qkps[:, :2].astype(np.float64), q, np.asarray(src, np.float64).reshape(-1, 2), refs, uv,
                            tmap.xy[r] if len(r) else np.zeros((0, 2)),
                            none if voted is None else voted, none if inlier is None else inlier, pose, reason,
                            np.asarray(candidates, np.int64))


def match(qkps: np.ndarray, qdesc: np.ndarray, tmap: TextureMap, matcher: Matcher, rows: np.ndarray | None,
          conf: LocalizeConf) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-tested matches: (query keypoint indices (M,), map rows (M,)).

    ``rows`` maps matcher indices to TextureMap rows (None: the matcher holds every row). Each
    query descriptor's nearest map descriptor is kept where it is nearer, by ``conf.ratio``, than
    the nearest one at another map location (the same point seen in another overlapping
    reference is not a competitor)."""
    dist, idx = matcher.knn(qdesc, conf.knn)
    if idx.shape[1] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if rows is not None:
        idx = np.where(idx >= 0, rows[np.maximum(idx, 0)], -1)
    valid = idx >= 0
    best = idx[:, 0]
    ok = valid[:, 0]
    # Second neighbour: the first one at another map location (the same point seen in
    # another overlapping reference is not a competitor).
    xy = tmap.xy[np.maximum(idx, 0)]
    far = (np.linalg.norm(xy - xy[:, :1], axis=-1) > conf.distinct_px) & valid
    far[:, 0] = False
    has_far = far.any(1)
    first_far = np.argmax(far, axis=1)
    d2 = np.where(has_far, dist[np.arange(len(dist)), first_far], np.inf)
    keep = ok & (dist[:, 0] < conf.ratio * d2)
    q = np.nonzero(keep)[0]
    return q.astype(np.int64), best[keep].astype(np.int64)


def propose(qkps: np.ndarray, q: np.ndarray, r: np.ndarray, tmap: TextureMap, feature: str,
            centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each match's pose proposal: (orientation (M,) rad, image centre in map pixels (M, 2))."""
    theta = tmap.angle[r] - ANGLE_SIGN[feature] * np.radians(qkps[q, 3].astype(np.float64))
    p = qkps[q, :2].astype(np.float64)
    R = g2.rotation(theta)
    c = tmap.xy[r] + np.einsum("mij,mj->mi", R, centre[None, :] - p)
    return theta, c


def vote(theta: np.ndarray, centre_xy: np.ndarray, conf: LocalizeConf) -> tuple[np.ndarray, int]:
    """Vote on a (x, y, angle) grid; return (mask of matches in the winner's 3x3x3 neighbourhood, its votes)."""
    nb = max(3, int(round(360.0 / conf.angle_bin_deg)))
    ix = np.floor(centre_xy[:, 0] / conf.cell_px).astype(np.int64)
    iy = np.floor(centre_xy[:, 1] / conf.cell_px).astype(np.int64)
    ia = np.floor((np.degrees(theta) % 360.0) / (360.0 / nb)).astype(np.int64) % nb
    off = np.array([(dx, dy, da) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for da in (-1, 0, 1)], np.int64)
    # Every match counts for each cell of its neighbourhood: a cell's count is then the
    # number of votes in the cell's own 3x3x3 neighbourhood.
    cx = (ix[:, None] + off[None, :, 0]).ravel()
    cy = (iy[:, None] + off[None, :, 1]).ravel()
    ca = ((ia[:, None] + off[None, :, 2]) % nb).ravel()
    # One int64 key per cell (1-D unique is far faster than unique rows).
    x0, y0 = cx.min(), cy.min()
    ny = int(cy.max() - y0) + 1
    keys = ((cx - x0) * ny + (cy - y0)) * nb + ca
    uniq, counts = np.unique(keys, return_counts=True)
    w = int(np.argmax(counts))
    wkey = int(uniq[w])
    wa = wkey % nb
    wy = (wkey // nb) % ny + y0
    wx = (wkey // nb) // ny + x0
    da = np.abs(ia - wa)
    da = np.minimum(da, nb - da)
    mask = (np.abs(ix - wx) <= 1) & (np.abs(iy - wy) <= 1) & (da <= 1)
    return mask, int(counts[w])


def ransac_rigid(src: np.ndarray, dst: np.ndarray, conf: LocalizeConf, rng: np.random.Generator,
                 confidence: float = 0.9999, chunk: int = 64) -> tuple[np.ndarray | None, np.ndarray]:
    """2-point RANSAC (MSAC score) for ``dst ~ R src + t``; (T (3, 3) or None, inlier mask (M,)).

    Hypotheses are scored ``chunk`` at a time; sampling stops once ``confidence`` says no
    better hypothesis is likely (the usual adaptive bound), at most ``conf.ransac_iters``.
    """
    m = len(src)
    if m < 2:
        return None, np.zeros(m, bool)
    th2 = conf.inlier_px ** 2
    pairs = m * (m - 1) // 2
    if pairs <= conf.ransac_iters:
        all_i, all_j = np.triu_indices(m, 1)
        all_i, all_j = rng.permutation(np.stack([all_i, all_j], 1)).T
    else:
        all_i = rng.integers(0, m, conf.ransac_iters)
        all_j = (all_i + rng.integers(1, m, conf.ransac_iters)) % m
    best_cost, best_T, best_inl = np.inf, None, np.zeros(m, bool)
    needed = len(all_i)
    done = 0
    while done < min(needed, len(all_i)):
        i, j = all_i[done:done + chunk], all_j[done:done + chunk]
        done += len(i)
        R, t = g2.fit_rigid_pairs(np.stack([src[i], src[j]], 1), np.stack([dst[i], dst[j]], 1))
        rx = R[:, 0, 0, None] * src[None, :, 0] + R[:, 0, 1, None] * src[None, :, 1] + t[:, 0, None] - dst[None, :, 0]
        ry = R[:, 1, 0, None] * src[None, :, 0] + R[:, 1, 1, None] * src[None, :, 1] + t[:, 1, None] - dst[None, :, 1]
        r2 = rx * rx + ry * ry
        cost = np.minimum(r2, th2).sum(1)
        # Degenerate pairs (nearly the same point twice) carry no rotation.
        cost[np.linalg.norm(src[j] - src[i], axis=1) <= 2 * conf.inlier_px] = np.inf
        h = int(np.argmin(cost))
        if cost[h] < best_cost:
            best_cost = cost[h]
            best_inl = r2[h] < th2
            best_T = g2.from_rt(R[h], t[h])
            w = best_inl.mean()
            if w >= 1.0:
                break
            if w > 0:
                needed = int(np.ceil(np.log(1 - confidence) / np.log(max(1e-12, 1 - w * w))))
    if best_T is None:
        return None, np.zeros(m, bool)
    return best_T, best_inl


def refine(src: np.ndarray, dst: np.ndarray, T: np.ndarray, conf: LocalizeConf) -> tuple[np.ndarray, np.ndarray]:
    """Least squares on the inliers, re-selecting inliers each round."""
    th2 = conf.inlier_px ** 2
    inl = np.sum((g2.apply(T, src) - dst) ** 2, 1) < th2
    for _ in range(conf.refine_iters):
        if inl.sum() < 2:
            break
        T = g2.fit_rigid(src[inl], dst[inl])
        new = np.sum((g2.apply(T, src) - dst) ** 2, 1) < th2
        if np.array_equal(new, inl):
            break
        inl = new
    return T, inl


def subcell(qkps: np.ndarray, qdesc: np.ndarray, q: np.ndarray, mdesc: np.ndarray) -> np.ndarray:
    """Query positions of grid matches refined between the grid's points.

    A grid keypoint's true match lies up to half a step from it. Along each axis the similarity
    of the map point's descriptor to the query's descriptors at the keypoint and at its two grid
    neighbours is fitted by a parabola, and the position moves to the parabola's peak where it
    is one (and within a step; else, or where a neighbour was not kept, it stays).

    Args:
        qkps: (n, >=2) the query's keypoints, x, y on a regular grid (its spacing read from them).
        qdesc: (n, D) their L2-normalised descriptors.
        q: (M,) each match's query keypoint.
        mdesc: (M, D) each match's map descriptor.
    Returns:
        (M, 2) float64 positions; empty input gives (0, 2).
    """
    pos = np.asarray(qkps[:, :2], np.float64)
    out = pos[q].copy()
    if len(q) == 0:
        return out.reshape(0, 2)
    steps = [np.diff(np.unique(pos[:, a])) for a in (0, 1)]
    if min(len(d) for d in steps) == 0:
        return out
    step = float(min(d.min() for d in steps))
    cell = np.rint((pos - pos.min(0)) / step).astype(np.int64)
    lo = cell.min(0)
    index = np.full(tuple(cell.max(0) - lo + 3), -1, np.int64)  # one cell of margin each side
    gx, gy = (cell - lo + 1).T
    index[gx, gy] = np.arange(len(pos))
    qd, md = np.asarray(qdesc, np.float32), np.asarray(mdesc, np.float32)
    s0 = np.einsum("md,md->m", qd[q], md)
    for axis, (dx, dy) in enumerate(((1, 0), (0, 1))):
        a, b = index[gx[q] - dx, gy[q] - dy], index[gx[q] + dx, gy[q] + dy]
        sa = np.einsum("md,md->m", qd[np.maximum(a, 0)], md)
        sb = np.einsum("md,md->m", qd[np.maximum(b, 0)], md)
        curv = sa - 2.0 * s0 + sb
        peak = (a >= 0) & (b >= 0) & (curv < 0)
        shift = np.where(peak, 0.5 * (sa - sb) / np.where(peak, curv, -1.0), 0.0)
        out[:, axis] += step * np.where(np.abs(shift) <= 1.0, shift, 0.0)
    return out


def localize_features(qkps: np.ndarray, qdesc: np.ndarray, image_size: tuple[int, int], tmap: TextureMap,
                      matcher: Matcher, rows: np.ndarray | None, conf: LocalizeConf,
                      rng: np.random.Generator, candidates: int,
                      trace: tuple[np.ndarray, np.ndarray] | None = None) -> QueryOutcome:
    """Localize one query from its features (n, 4) / (n, D) against ``matcher``'s descriptors.

    ``rows`` maps matcher indices to TextureMap rows (None: the matcher holds every row).
    Timings of matching, voting and RANSAC are filled in (ms); never raises on bad luck.
    ``trace`` (the candidate references (C,), the texture's reference poses (R, 3, 3)): also keep
    every intermediate in ``out.trace`` (a ``MatchExplanation``).
    """
    out = _localize_features(qkps, qdesc, image_size, tmap, matcher, rows, conf, rng, candidates, trace is not None)
    if trace is not None:
        q, src, r, voted, inlier = out.trace
        out.trace = explanation(qkps, q, src, r, voted, inlier, out.pose, out.reason, tmap, trace[0], trace[1])
    return out


def _localize_features(qkps: np.ndarray, qdesc: np.ndarray, image_size: tuple[int, int], tmap: TextureMap,
                       matcher: Matcher, rows: np.ndarray | None, conf: LocalizeConf,
                       rng: np.random.Generator, candidates: int, keep: bool) -> QueryOutcome:
    """``localize_features``; where ``keep``, ``out.trace`` is (q, src, r, voted, inlier) of the try."""
    times: dict[str, float] = {}
    out = QueryOutcome(None, "", candidates=candidates, keypoints=len(qkps), times=times)
    empty = np.zeros(0, np.int64)
    if keep:
        out.trace = (empty, np.zeros((0, 2)), empty, None, None)
    if candidates == 0 or tmap.xy.shape[0] == 0:
        out.reason = "no candidates"
        return out
    if len(qkps) < conf.min_matches:
        out.reason = "too few keypoints"
        return out
    t0 = time.perf_counter()
    q, r = match(qkps, qdesc, tmap, matcher, rows, conf)
    t1 = time.perf_counter()
    times["matching"] = (t1 - t0) * 1e3
    out.matches = len(q)
    src_all = qkps[q, :2].astype(np.float64)
    if conf.feature.on_grid and len(q):
        src_all = subcell(qkps, qdesc, q, tmap.descriptors[r])
    if keep:
        out.trace = (q, src_all, r, None, None)
    refs, counts = np.unique(tmap.ref_of[r], return_counts=True)
    out.ref_matches = dict(zip(refs.tolist(), counts.tolist()))
    if len(q) < conf.min_matches:
        out.reason = "too few matches"
        return out
    centre = np.array([image_size[0] / 2.0, image_size[1] / 2.0])
    theta, c = propose(qkps, q, r, tmap, conf.feature.name, centre)
    mask, votes = vote(theta, c, conf)
    t2 = time.perf_counter()
    times["voting"] = (t2 - t1) * 1e3
    out.votes = int(mask.sum())
    if keep:
        out.trace = (q, src_all, r, mask, None)
    if votes < conf.min_votes:
        out.reason = "no consistent vote"
        return out
    dst_all = tmap.xy[r]
    T, inl = ransac_rigid(src_all[mask], dst_all[mask], conf, rng)
    if T is not None:
        # Final inliers among all ratio-tested matches: voting is coarse, geometry is not.
        T, inl = refine(src_all, dst_all, T, conf)
    times["ransac"] = (time.perf_counter() - t2) * 1e3
    out.inliers = int(inl.sum()) if T is not None else 0
    if keep and T is not None:
        out.trace = (q, src_all, r, mask, inl)
    if T is None or out.inliers < conf.min_inliers:
        out.reason = "too few inliers"
        return out
    out.pose = T
    refs, counts = np.unique(tmap.ref_of[r[inl]], return_counts=True)
    out.ref_inliers = dict(zip(refs.tolist(), counts.tolist()))
    return out
