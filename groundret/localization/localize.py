"""Stage: initial localization by local-feature matching against candidate references.

For each query image (Micro-GPS style, Zhang et al. 2019):

1. features: local features of the query (SIFT by default; any ``groundret.models.local_features`` type);
2. matching: every query descriptor's nearest neighbours among the candidate references'
   descriptors (the top-k retrieved references, or all references of the texture), whose
   keypoints are placed in map pixels through the reference poses. Ratio test against the
   nearest neighbour that lies at a *different map location* (more than ``distinct_px``
   away): overlapping references see the same ground point several times, and a plain
   ratio test would reject exactly those matches;
3. voting: each match proposes a full query pose (rotation = the reference keypoint's angle
   in the map frame minus the query keypoint's angle; translation puts the query keypoint on
   the matched map point) and votes for the cell of the image centre on a grid of
   ``cell_px`` map pixels x ``angle_bin_deg`` degrees; the cell with most votes in its
   3x3x3 neighbourhood wins and only matches in that neighbourhood go on;
4. RANSAC: 2-point rigid (rotation + translation, no scale) hypotheses, MSAC scoring with an
   inlier threshold of ``inlier_px`` map pixels, then least squares on the inliers (iterated).

Outputs (SPEC section 4): ``DIR/localization.json`` and ``DIR/poses.tsv``; besides them
``DIR/details.tsv`` (per-query counts, failure reason, stage timings and the 3x3 pose) and,
with ``rerank``, ``DIR/reranked.tsv``: the candidates of each query re-ordered by their
inlier count (a RETRIEVALS.tsv that ``groundret evaluate`` scores as its own row).

poses.tsv: ``x_px, y_px`` is the image centre ``(W/2, H/2)`` mapped by the estimated pose,
``theta_deg = atan2(T[1,0], T[0,0])``. Without ground truth, ``success`` means "a pose was
found" and the error columns are empty.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
import zlib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from groundret.geometry import rigid as g2
from groundret.data.dataset import ImageSequence, Texture, load_dataset, parse_name_list, resolve_sequences
from groundret.errors import InputError
from groundret.models.local_features import FeatureConf, check_feature, is_binary
from groundret.io import atomic_write, atomic_write_json
from groundret.formats import Retrievals, check_against_dataset, read_retrievals, write_retrievals

DEFAULT_K = 100
SUCCESS_MM = 4.8
SUCCESS_DEG = 1.5
STAGES = ("features", "matching", "voting", "ransac", "total")
MATCHERS = ("bf", "flann")

# Sign of a feature's keypoint angle in the y-down image frame: +1 when the angle a means
# the direction (cos a, sin a) in (u, v) pixels (OpenCV SIFT and ORB: measured with rotated
# images, see tests). Descriptor-only types take their angle from the SIFT detector.
ANGLE_SIGN: dict[str, float] = {"sift": 1.0, "orb": 1.0, "akaze": 1.0, "brisk": 1.0, "latch": 1.0, "brief": 1.0}

# Where a feature's keypoint (x, y) = (0, 0) lies in SPEC pixels (origin at the top-left
# *corner*): OpenCV reports pixel-centre coordinates, and SIFT's 2x upsampled base octave
# shifts them by a further -0.25 (measured with Gaussian blobs at known sub-pixel positions).
KEYPOINT_OFFSET: dict[str, float] = {"sift": 0.25, "latch": 0.25, "brief": 0.25, "orb": 0.5, "akaze": 0.5, "brisk": 0.5}

# Float descriptors up to this many rows (a top-k's references) are matched by one torch
# product + top-k; more (all references) by faiss's flat index.
SMALL_MAP_ROWS = 60_000

REASONS = ("no query features", "no candidates", "too few matches", "no vote winner", "too few inliers")


@dataclass(frozen=True)
class LocalizeConf:
    """Parameters of matching, voting and RANSAC (pixels are map pixels)."""

    feature: FeatureConf = FeatureConf()
    matcher: str = "bf"          # bf: exact (faiss flat L2 / Hamming); flann: cv2 kd-tree (float) or LSH (binary)
    ratio: float = 0.8           # Lowe ratio against the nearest neighbour at another map location
    knn: int = 8                 # neighbours searched per query descriptor
    distinct_px: float = 6.0     # neighbours closer than this on the map are the same ground point
    cell_px: float = 40.0        # voting cell of the image centre, map pixels
    angle_bin_deg: float = 20.0  # voting bin of the orientation
    min_matches: int = 8
    min_votes: int = 6
    ransac_iters: int = 1000
    inlier_px: float = 4.0
    min_inliers: int = 10
    refine_iters: int = 3
    seed: int = 0
    flann_trees: int = 4
    flann_checks: int = 128

    def check(self) -> "LocalizeConf":
        check_feature(self.feature.name)
        if self.matcher not in MATCHERS:
            raise InputError(None, f"unknown matcher {self.matcher!r} (known: {', '.join(MATCHERS)})")
        if not 0 < self.ratio <= 1:
            raise InputError(None, f"--ratio must be in (0, 1], got {self.ratio}")
        if self.feature.max_keypoints <= 0:
            raise InputError(None, f"--keypoints must be a positive integer, got {self.feature.max_keypoints}")
        for name in ("cell_px", "angle_bin_deg", "inlier_px"):
            if not getattr(self, name) > 0:
                raise InputError(None, f"{name} must be positive, got {getattr(self, name)}")
        if self.knn < 2:
            raise InputError(None, f"knn must be at least 2, got {self.knn}")
        return self

    def describe(self) -> dict:
        d = asdict(self)
        d["feature"] = self.feature.key()
        return d


def make_conf(conf: dict) -> LocalizeConf:
    """A LocalizeConf from a stage conf dict: LocalizeConf field names, plus ``feature``
    (a name, a dict of FeatureConf fields, or a FeatureConf) and ``keypoints`` (max keypoints)."""
    feat = conf.get("feature", FeatureConf())
    if isinstance(feat, str):
        feat = FeatureConf(name=feat)
    elif isinstance(feat, dict):
        feat = FeatureConf(**feat)
    if conf.get("keypoints") is not None:
        feat = replace(feat, max_keypoints=int(conf["keypoints"]))
    names = {f.name for f in fields(LocalizeConf)} - {"feature"}
    return LocalizeConf(feature=feat, **{k: conf[k] for k in names if conf.get(k) is not None}).check()


# ----------------------------------------------------------------------------- the map
def to_spec_pixels(keypoints: np.ndarray, feature: FeatureConf) -> np.ndarray:
    """Keypoints (n, 4) from ``features.Extractor`` with x, y moved to SPEC pixel coordinates."""
    out = np.array(keypoints, dtype=np.float32, copy=True)
    out[:, :2] += KEYPOINT_OFFSET.get(feature.name, 0.5) / feature.downscale
    return out


@dataclass
class TextureMap:
    """Reference features of one texture placed in map pixels.

    Attributes:
        xy: (N, 2) float64 map positions of all reference keypoints.
        angle: (N,) float64 keypoint orientation in the map frame, radians.
        descriptors: (N, D) float32 or uint8.
        offsets: (R + 1,) reference r owns rows offsets[r]:offsets[r+1].
        ref_of: (N,) int64 reference index of each row.
    """

    xy: np.ndarray
    angle: np.ndarray
    descriptors: np.ndarray
    offsets: np.ndarray
    ref_of: np.ndarray

    @classmethod
    def build(cls, texture: Texture, conf: LocalizeConf) -> "TextureMap":
        from groundret.models.local_features import texture_features

        fs = texture_features(texture, conf=conf.feature)
        return cls.from_features(to_spec_pixels(fs.keypoints, conf.feature), fs.descriptors, fs.offsets, texture.database.poses, conf.feature.name)

    @classmethod
    def from_features(cls, keypoints: np.ndarray, descriptors: np.ndarray, offsets: np.ndarray,
                      poses: np.ndarray, feature: str = "sift") -> "TextureMap":
        """keypoints (N, 4) x, y (SPEC pixels, see ``to_spec_pixels``), response, angle-deg; poses (R, 3, 3)."""
        counts = np.diff(offsets)
        ref_of = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
        T = poses[ref_of] if len(ref_of) else np.zeros((0, 3, 3))
        uv = keypoints[:, :2].astype(np.float64)
        xy = np.einsum("nij,nj->ni", T[:, :2, :2], uv) + T[:, :2, 2]
        a = np.radians(keypoints[:, 3].astype(np.float64))
        d = np.stack([np.cos(a), ANGLE_SIGN[feature] * np.sin(a)], -1)
        dm = np.einsum("nij,nj->ni", T[:, :2, :2], d)
        angle = np.arctan2(dm[:, 1], dm[:, 0])
        return cls(xy, angle, np.ascontiguousarray(descriptors), np.asarray(offsets, np.int64), ref_of)

    def rows(self, refs: np.ndarray) -> np.ndarray:
        """Row indices of the features of references ``refs`` (R',) int."""
        if len(refs) == 0:
            return np.zeros(0, np.int64)
        return np.concatenate([np.arange(self.offsets[r], self.offsets[r + 1]) for r in refs])


def exact_l2_neighbours(query: np.ndarray, data: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Float64 L2 distances of found neighbours, each row sorted by (distance, index).

    ``||q||^2 - 2 q.r + ||r||^2`` in float32 (how a BLAS search ranks) is off by ~0.1 % for
    close SIFT pairs (norms ~512): the ratio test gets the true distances.
    Args: query (n, D), data (N, D), idx (n, k) int64 (-1: none). Returns (dist (n, k), idx (n, k)).
    """
    safe = np.maximum(idx, 0)
    diff = data[safe].astype(np.float64) - query[:, None, :].astype(np.float64)
    dist = np.sqrt(np.einsum("nkd,nkd->nk", diff, diff))
    dist[idx < 0] = np.inf
    order = np.lexsort((np.where(idx < 0, np.iinfo(np.int64).max, idx), dist), axis=1)
    return np.take_along_axis(dist, order, axis=1), np.take_along_axis(idx, order, axis=1)


class Matcher:
    """k-nearest-neighbour search over a fixed set of descriptors (built once)."""

    def __init__(self, descriptors: np.ndarray, conf: LocalizeConf) -> None:
        self.binary = descriptors.dtype == np.uint8
        self.n = len(descriptors)
        self.conf = conf
        self.small = None
        if self.n == 0:
            return
        if conf.matcher == "bf" and not self.binary and self.n <= SMALL_MAP_ROWS:
            # A few references' descriptors (a top-k): one BLAS product and a top-k selection
            # in torch beat faiss's per-search set-up by ~2x at this size (benchmarks: localize).
            import torch

            self.data = np.ascontiguousarray(descriptors, dtype=np.float32)
            self.small = torch.from_numpy(self.data)
            self.small_norms = (self.small * self.small).sum(dim=1)
            return
        if conf.matcher == "bf":
            import faiss

            if self.binary:
                self.index = faiss.IndexBinaryFlat(descriptors.shape[1] * 8)
            else:
                self.index = faiss.IndexFlatL2(descriptors.shape[1])
            self.data = np.ascontiguousarray(descriptors)
            self.index.add(self.data)
        else:
            import cv2

            params = (dict(algorithm=6, table_number=6, key_size=12, multi_probe_level=1) if self.binary
                      else dict(algorithm=1, trees=conf.flann_trees))
            self.data = np.ascontiguousarray(descriptors, dtype=np.uint8 if self.binary else np.float32)  # no copy if already so
            self.index = cv2.flann_Index(self.data, params)

    def knn(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances (n, k) float64 — L2 or Hamming, not squared —, indices (n, k) int64, -1 = none)."""
        k = min(k, self.n)
        if self.n == 0 or len(query) == 0 or k == 0:
            return np.zeros((len(query), 0)), np.zeros((len(query), 0), np.int64)
        if self.small is not None:
            import torch

            q = torch.from_numpy(np.ascontiguousarray(query, dtype=np.float32))
            # ||q - r||^2 = ||q||^2 - 2 q.r + ||r||^2, as faiss's flat L2 search computes it
            d2 = torch.addmm(self.small_norms[None, :], q, self.small.T, beta=1.0, alpha=-2.0)
            _, idx = torch.topk(d2, k, dim=1, largest=False, sorted=False)
            return exact_l2_neighbours(query, self.data, idx.numpy().astype(np.int64))
        if self.conf.matcher == "bf":
            dist, idx = self.index.search(np.ascontiguousarray(query), k)
            if not self.binary:
                return exact_l2_neighbours(query, self.data, idx.astype(np.int64))
            return dist.astype(np.float64), idx.astype(np.int64)
        idx, dist = self.index.knnSearch(np.ascontiguousarray(query, dtype=np.uint8 if self.binary else np.float32), k,
                                         params=dict(checks=self.conf.flann_checks))
        dist = dist.astype(np.float64)
        if not self.binary:
            dist = np.sqrt(np.maximum(dist, 0.0))  # cv2 FLANN L2 returns squared distances
        return dist, idx.astype(np.int64)


# ----------------------------------------------------------------------------- one query
@dataclass
class QueryOutcome:
    """Result of localizing one query image."""

    pose: np.ndarray | None          # (3, 3) image -> map, or None
    reason: str                      # "" on success, else one of REASONS
    candidates: int = 0              # candidate references
    matches: int = 0                 # matches passing the ratio test
    votes: int = 0                   # matches in the winning voting neighbourhood
    inliers: int = 0
    times: dict[str, float] = field(default_factory=dict)   # ms per stage
    ref_inliers: dict[int, int] = field(default_factory=dict)  # reference index -> inlier matches
    ref_matches: dict[int, int] = field(default_factory=dict)  # reference index -> ratio-test matches


def match(qkps: np.ndarray, qdesc: np.ndarray, tmap: TextureMap, matcher: Matcher, rows: np.ndarray | None,
          conf: LocalizeConf) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-tested matches: (query keypoint indices (M,), map rows (M,))."""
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


def localize_features(qkps: np.ndarray, qdesc: np.ndarray, image_size: tuple[int, int], tmap: TextureMap,
                      matcher: Matcher, rows: np.ndarray | None, conf: LocalizeConf,
                      rng: np.random.Generator, candidates: int) -> QueryOutcome:
    """Localize one query from its features (n, 4) / (n, D) against ``matcher``'s descriptors.

    ``rows`` maps matcher indices to TextureMap rows (None: the matcher holds every row).
    Timings of matching, voting and RANSAC are filled in (ms); never raises on bad luck.
    """
    times: dict[str, float] = {}
    out = QueryOutcome(None, "", candidates=candidates, times=times)
    if candidates == 0 or tmap.xy.shape[0] == 0:
        out.reason = "no candidates"
        return out
    if len(qkps) == 0:
        out.reason = "no query features"
        return out
    t0 = time.perf_counter()
    q, r = match(qkps, qdesc, tmap, matcher, rows, conf)
    t1 = time.perf_counter()
    times["matching"] = (t1 - t0) * 1e3
    out.matches = len(q)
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
    if votes < conf.min_votes:
        out.reason = "no vote winner"
        return out
    src_all = qkps[q, :2].astype(np.float64)
    dst_all = tmap.xy[r]
    T, inl = ransac_rigid(src_all[mask], dst_all[mask], conf, rng)
    if T is not None:
        # Final inliers among all ratio-tested matches: voting is coarse, geometry is not.
        T, inl = refine(src_all, dst_all, T, conf)
    times["ransac"] = (time.perf_counter() - t2) * 1e3
    out.inliers = int(inl.sum()) if T is not None else 0
    if T is None or out.inliers < conf.min_inliers:
        out.reason = "too few inliers"
        return out
    out.pose = T
    refs, counts = np.unique(tmap.ref_of[r[inl]], return_counts=True)
    out.ref_inliers = dict(zip(refs.tolist(), counts.tolist()))
    return out


# ----------------------------------------------------------------------------- the stage
@dataclass
class Job:
    """The queries of one (texture, sequence) and, in retrievals mode, their candidates."""

    texture: Texture
    sequence: ImageSequence
    queries: list[str]
    candidates: list[list[int]] | None  # per query reference indices (best first); None = all


def _plan(conf: dict, data: Path, retrievals: Path | None) -> tuple[list[Job], Retrievals | None, int | None]:
    mode = conf.get("mode", "retrievals" if retrievals is not None else "all")
    if mode not in ("all", "retrievals"):
        raise InputError(None, f"mode must be 'all' or 'retrievals', got {mode!r}")
    k = conf.get("k", DEFAULT_K)
    k = None if k is None else int(k)
    if k is not None and k <= 0:
        raise InputError(None, f"--k must be a positive integer, got {k}")
    textures = conf.get("textures")
    sequence = conf.get("sequence")
    limit = conf.get("max_queries")
    if limit is not None and int(limit) <= 0:
        raise InputError(None, f"--max-queries must be a positive integer, got {limit}")
    limit = None if limit is None else int(limit)
    jobs: list[Job] = []
    if mode == "all":
        dataset = load_dataset(data, textures)
        for tex in dataset.textures.values():
            seqs = resolve_sequences(tex, sequence)
            if not seqs:
                print(f"groundret: warning: texture {tex.name} has no evaluation sequence; skipped", file=sys.stderr)
            for seq in seqs:
                jobs.append(Job(tex, seq, list(seq.paths)[:limit], None))
        return jobs, None, k
    if retrievals is None:
        raise InputError(None, "mode 'retrievals' needs a RETRIEVALS.tsv (--retrievals FILE)")
    ret = read_retrievals(retrievals)
    dataset = load_dataset(data, None)
    check_against_dataset(ret, dataset)
    if textures is not None:
        missing = [t for t in textures if t not in ret.textures()]
        if missing:
            raise InputError(retrievals, f"has no rows for texture {missing[0]!r}")
    if k is None:
        k = ret.k
    short: set[str] = set()
    for (tname, sname), block in ret.blocks.items():
        if textures is not None and tname not in textures:
            continue
        if sequence is not None and sname != sequence:
            continue
        tex = dataset.textures[tname]
        index = {p: i for i, p in enumerate(tex.database.paths)}
        cands = []
        queries = list(block)[:limit]
        for query in queries:
            res = block[query]
            if len(res.references) < k:
                short.add(tname)
            cands.append([index[r] for r in res.references[:k]])
        jobs.append(Job(tex, tex.sequences[sname], queries, cands))
    if sequence is not None and not jobs:
        raise InputError(retrievals, f"has no rows for sequence {sequence!r}")
    for tname in sorted(short):
        print(f"groundret: warning: {retrievals}: some queries of {tname} have fewer than k = {k} references; using those", file=sys.stderr)
    return jobs, ret, k


def _fmt(v: float | None, digits: int) -> str:
    return "" if v is None else f"{v:.{digits}f}"


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def main(conf: dict, data: Path, out: Path, retrievals: Path | None = None) -> Path:
    """Localize every selected query; write ``out``/localization.json, poses.tsv, details.tsv.

    Args:
        conf: ``mode`` ('all' or 'retrievals'; default: 'retrievals' when ``retrievals`` is
            given), ``k`` (candidates per query from the retrievals file, default 100; in
            'all' mode only the length of reranked.tsv lists), ``feature`` (a feature name,
            a dict of FeatureConf fields or a FeatureConf; default SIFT 1000 keypoints),
            ``keypoints`` (max keypoints, overrides the feature's), ``rerank`` (bool: also
            write reranked.tsv), ``textures`` (list of names or None = all in the input),
            ``sequence`` (name or None = the evaluation sequences / every sequence in the
            retrievals file), and any LocalizeConf field (ratio, matcher, cell_px, ...).
        data: dataset folder (SPEC section 1).
        out: output folder.
        retrievals: RETRIEVALS.tsv for mode 'retrievals'.
    Returns:
        ``out`` (the folder).
    """
    from tqdm import tqdm

    from groundret.models.local_features import Extractor

    lconf = make_conf(conf)
    jobs, ret, k = _plan(conf, Path(data), None if retrievals is None else Path(retrievals))
    mode = "all" if ret is None else "retrievals"
    rerank = bool(conf.get("rerank", False))
    extractor = Extractor(lconf.feature)
    rows_out: list[tuple] = []
    details: list[tuple] = []
    reranked = Retrievals(method=(f"{ret.method}+rerank" if ret is not None else "all+rerank"),
                          meta={"k": k, "data": str(data), "reranked_from": str(retrievals) if ret is not None else "all",
                                "feature": lconf.feature.key()})
    per_texture: dict[str, dict[str, Any]] = {}
    maps: dict[str, tuple[TextureMap, Matcher | None, float]] = {}
    total = sum(len(j.queries) for j in jobs)
    bar = tqdm(total=total, desc="localize", unit="query", disable=not sys.stderr.isatty(), leave=False)
    # One texture's map (and index) in memory at a time: a microgps texture's is gigabytes.
    order = {name: i for i, name in enumerate(dict.fromkeys(j.texture.name for j in jobs))}
    jobs.sort(key=lambda j: order[j.texture.name])
    for job in jobs:
        tex = job.texture
        if tex.name not in maps:
            maps.clear()
            tmap = TextureMap.build(tex, lconf)
            t0 = time.perf_counter()
            matcher = Matcher(tmap.descriptors, lconf) if job.candidates is None else None
            maps[tex.name] = (tmap, matcher, (time.perf_counter() - t0) * 1e3)
        tmap, full_matcher, build_ms = maps[tex.name]
        agg = per_texture.setdefault(tex.name, {"queries": 0, "scored": 0, "localized": 0, "successes": 0,
                                                 "trans": [], "rot": [], "times": {s: [] for s in STAGES},
                                                 "failures": {}, "candidates": [], "index_build_ms": build_ms})
        gt_index = {p: i for i, p in enumerate(job.sequence.paths)}
        for qi, query in enumerate(job.queries):
            # RANSAC seeded per query: a query's result does not depend on what else runs.
            rng = np.random.default_rng([lconf.seed, zlib.crc32(f"{tex.name}/{query}".encode())])
            image = tex.load_image(query)
            t0 = time.perf_counter()
            qkps, qdesc = extractor(image)
            qkps = to_spec_pixels(qkps, lconf.feature)
            t_feat = (time.perf_counter() - t0) * 1e3
            if job.candidates is None:
                refs = np.arange(len(tex.database), dtype=np.int64)
                res = localize_features(qkps, qdesc, tex.image_size, tmap, full_matcher, None, lconf, rng, len(refs))
            else:
                refs = np.asarray(job.candidates[qi], np.int64)
                t1 = time.perf_counter()
                rows = tmap.rows(refs)
                matcher = Matcher(tmap.descriptors[rows], lconf)
                t_build = (time.perf_counter() - t1) * 1e3
                res = localize_features(qkps, qdesc, tex.image_size, tmap, matcher, rows, lconf, rng, len(refs))
                res.times["matching"] = res.times.get("matching", 0.0) + t_build  # gathering + index per query
            res.times["features"] = t_feat
            for s in ("matching", "voting", "ransac"):
                res.times.setdefault(s, 0.0)
            res.times["total"] = sum(res.times[s] for s in ("features", "matching", "voting", "ransac"))
            # scoring
            trans = rot = None
            seq = job.sequence
            success = res.pose is not None
            if seq.has_poses:
                agg["scored"] += 1
                if res.pose is not None:
                    trans, rot = g2.pose_errors(res.pose, seq.poses[gt_index[query]], tex.image_size, tex.mm_per_px)
                    success = trans < SUCCESS_MM and rot < SUCCESS_DEG
                    agg["trans"].append(trans)
                    agg["rot"].append(rot)
            agg["queries"] += 1
            agg["localized"] += res.pose is not None
            agg["successes"] += success
            agg["candidates"].append(res.candidates)
            if res.reason:
                agg["failures"][res.reason] = agg["failures"].get(res.reason, 0) + 1
            for s in STAGES:
                agg["times"][s].append(res.times[s])
            x = y = th = None
            if res.pose is not None:
                cx, cy = g2.apply(res.pose, np.array([[tex.image_size[0] / 2.0, tex.image_size[1] / 2.0]]))[0]
                x, y, th = float(cx), float(cy), g2.angle_deg(res.pose)
            rows_out.append((tex.name, seq.name, query, int(success), _fmt(x, 4), _fmt(y, 4), _fmt(th, 5),
                             _fmt(trans, 5), _fmt(rot, 5)))
            pose_text = "" if res.pose is None else " ".join(f"{v:.10g}" for v in res.pose.reshape(9))
            details.append((tex.name, seq.name, query, "ok" if res.pose is not None else "failed", res.reason,
                            res.candidates, len(qkps), res.matches, res.votes, res.inliers,
                            *(f"{res.times[s]:.3f}" for s in STAGES), pose_text))
            if rerank:
                order = sorted(range(len(refs)), key=lambda i: (-res.ref_inliers.get(int(refs[i]), 0),
                                                                 -res.ref_matches.get(int(refs[i]), 0), i))
                if k is not None:
                    order = order[:k]
                reranked.add(tex.name, seq.name, query, [tex.database.paths[int(refs[i])] for i in order],
                             [1.0 / (1.0 + res.ref_inliers.get(int(refs[i]), 0)) for i in order])
            bar.update(1)
    bar.close()

    report = {"mode": mode, "k": k if mode == "retrievals" else None,
              "retrievals": None if ret is None else {"file": str(retrievals), "method": ret.method},
              "conf": lconf.describe(), "success_mm": SUCCESS_MM, "success_deg": SUCCESS_DEG, "textures": {}}
    for name, agg in per_texture.items():
        n = agg["queries"]
        report["textures"][name] = {
            "queries": n,
            "success_rate": agg["successes"] / n if n else None,
            "median_translation_mm": _median(agg["trans"]),
            "median_rotation_deg": _median(agg["rot"]),
            "time_ms": {s: float(np.mean(v)) if v else None for s, v in agg["times"].items()},
            "time_ms_median": {s: _median(v) for s, v in agg["times"].items()},
            "scored": agg["scored"],
            "localized": agg["localized"],
            "successes": agg["successes"],
            "failures": agg["failures"],
            "candidates_mean": float(np.mean(agg["candidates"])) if agg["candidates"] else 0.0,
            "index_build_ms": agg["index_build_ms"] if mode == "all" else None,
        }
    tex_reports = list(report["textures"].values())
    rates = [t["success_rate"] for t in tex_reports if t["success_rate"] is not None]
    report["mean"] = {
        "success_rate": float(np.mean(rates)) if rates else None,
        "time_ms": {s: (float(np.mean([t["time_ms"][s] for t in tex_reports])) if tex_reports else None) for s in STAGES},
    }
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder")
    with atomic_write(out / "poses.tsv") as handle:
        handle.write("texture\tsequence\tquery\tsuccess\tx_px\ty_px\ttheta_deg\ttranslation_error_mm\trotation_error_deg\n")
        for row in rows_out:
            handle.write("\t".join(str(v) for v in row) + "\n")
    with atomic_write(out / "details.tsv") as handle:
        handle.write("\t".join(("texture", "sequence", "query", "status", "reason", "candidates", "query_keypoints",
                                "matches", "votes", "inliers", *(f"{s}_ms" for s in STAGES), "pose")) + "\n")
        for row in details:
            handle.write("\t".join(str(v) for v in row) + "\n")
    if rerank:
        write_retrievals(out / "reranked.tsv", reranked)
    atomic_write_json(out / "localization.json", report)
    return out


# ----------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = LocalizeConf()
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--retrievals", type=Path, help="RETRIEVALS.tsv: match against each query's top-k references")
    src.add_argument("--all", action="store_true", help="match against all references of the texture")
    parser.add_argument("--k", type=int, default=DEFAULT_K, help="candidates per query from --retrievals (default 100)")
    parser.add_argument("--feature", default=d.feature.name, help=f"local feature type (default {d.feature.name})")
    parser.add_argument("--keypoints", type=int, default=d.feature.max_keypoints, help="strongest keypoints kept per image")
    parser.add_argument("--ratio", type=float, default=d.ratio, help="ratio-test threshold (default 0.8)")
    parser.add_argument("--matcher", choices=MATCHERS, default=d.matcher,
                        help="bf: exact nearest neighbours (faiss); flann: approximate kd-tree / LSH (default bf)")
    parser.add_argument("--cell-px", type=float, default=d.cell_px, help="voting cell size in map pixels")
    parser.add_argument("--inlier-px", type=float, default=d.inlier_px, help="RANSAC inlier threshold in map pixels")
    parser.add_argument("--min-inliers", type=int, default=d.min_inliers, help="fewer inliers is a failure")
    parser.add_argument("--rerank", action="store_true", help="also write DIR/reranked.tsv (candidates by inlier count)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")
    parser.add_argument("--sequence", help="sequence name (default: the evaluation sequences)")
    parser.add_argument("--max-queries", type=int, help="only the first N queries of each sequence (big maps)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")


def run(args: argparse.Namespace) -> int:
    conf = {"mode": "all" if args.all else "retrievals", "k": args.k, "feature": args.feature,
            "keypoints": args.keypoints, "ratio": args.ratio, "matcher": args.matcher, "cell_px": args.cell_px,
            "inlier_px": args.inlier_px, "min_inliers": args.min_inliers, "rerank": args.rerank,
            "textures": parse_name_list(args.textures), "sequence": args.sequence, "max_queries": args.max_queries}
    out = main(conf, args.data, args.out, args.retrievals)
    print(out / "localization.json")
    return 0
