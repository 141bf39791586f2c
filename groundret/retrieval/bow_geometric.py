"""Improved Bag-of-Words for ground images (after Wilhelm and Napp 2025): soft assignment and
the orientation constraint of a downward camera.

Two additions to ``groundret.retrieval.bow``, both off by default (``GeoConf()`` is plain BoW):

1. **Soft assignment over an approximate nearest-word search.** The vocabulary is the same
   hierarchical k-means tree; a descriptor descends it by a beam search (``beam`` nodes kept per
   level), and of the leaves reached its ``soft`` nearest words share it with Gaussian weights on
   the distance, ``exp(-d^2 / (2 sigma^2))``, normalised to sum 1 (Philbin et al. 2008). sigma is
   ``sigma`` times the median nearest-word distance of the texture's reference descriptors, so
   it scales with the descriptor type and the images. Histograms, IDF and cosine are as plain
   BoW with these fractional counts.
2. **One global rotation.** Between a query and an overlapping reference taken by the same
   downward camera at a fixed height, every true correspondence has the same keypoint angle
   difference. Each word the two images share is a set of tentative correspondences; each
   votes with its share of the TF-IDF cosine (``q_w r_w idf_w^2 / norms``, so that all votes
   together sum to the cosine) for the bin of its angle difference. The peak (two adjacent bins
   of ``angle_bins``, circularly) is the geometrically consistent part of the cosine. The top
   ``candidates`` references by cosine are re-ranked by ``cos + geo_weight * peak``.

The scale constraint (constant scale ratio) needs keypoint sizes, which the cached feature sets
(``FeatureSet.keypoints``: x, y, response, angle) do not hold; it is not applied here.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence as Seq

import numpy as np
from scipy import sparse

from groundret.cache import cached_arrays, make_key
from groundret.data.dataset import Texture
from groundret.errors import InputError
from groundret.models.local_features import FeatureSet, texture_features
from groundret.retrieval.bow import (BOW_VERSION, QUANTIZE_BLOCK, BowConf, Vocabulary, as_float, strongest, tfidf,
                                     texture_vocabulary)

GEO_VERSION = 1


@dataclass(frozen=True)
class GeoConf:
    """The improvements' settings (defaults: plain BoW). ``candidates`` 0: ``3 k``."""

    soft: int = 1
    sigma: float = 1.0
    beam: int = 3
    geo_weight: float = 0.0
    angle_bins: int = 36
    candidates: int = 0

    def check(self) -> "GeoConf":
        if self.soft < 1 or self.beam < 1:
            raise InputError(None, f"BoW soft words and beam must be at least 1, got {self.soft}, {self.beam}")
        if not self.sigma > 0:
            raise InputError(None, f"BoW sigma must be positive, got {self.sigma}")
        if self.geo_weight < 0:
            raise InputError(None, f"BoW geometric weight must be at least 0, got {self.geo_weight}")
        if self.angle_bins < 2 or self.candidates < 0:
            raise InputError(None, "BoW angle bins must be at least 2 and candidates at least 0")
        return self

    @property
    def active(self) -> bool:
        return self.soft > 1 or self.geo_weight > 0


# ----------------------------------------------------------------------------- soft assignment
def nearest_words(vocab: Vocabulary, desc: np.ndarray, m: int, beam: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``m`` nearest words of each descriptor among the leaves a beam search reaches.

    At each level the ``beam`` nearest nodes are kept and their children scored; at the last
    level the ``max(m, beam)`` nearest leaves are kept. ``beam = m = 1`` is ``vocab.quantize``.

    Returns:
        words (N, m) int64 (-1 where fewer were reached) and their squared distances (N, m) float64.
    """
    n = len(desc)
    width = max(ch.shape[1] for ch in vocab.children)
    keep = max(m, beam)
    words = np.full((n, m), -1, np.int64)
    dists = np.full((n, m), np.inf)
    if n == 0:
        return words, dists
    dim = vocab.centroids[0].shape[1]
    chunk = max(1, QUANTIZE_BLOCK // (keep * width * dim))
    for start in range(0, n, chunk):
        x = as_float(desc[start:start + chunk], vocab.binary).astype(np.float64)
        xx = np.einsum("nd,nd->n", x, x)
        nodes = np.zeros((len(x), 1), np.int64)  # the beam: node ids, -1 for none
        for level, (ch, ce) in enumerate(zip(vocab.children, vocab.centroids)):
            kids = np.where(nodes[:, :, None] >= 0, ch[np.maximum(nodes, 0)], -1).reshape(len(x), -1)
            valid = kids >= 0
            c = ce[np.maximum(kids, 0)].astype(np.float64)  # (n, beam * B, D)
            d2 = np.maximum(xx[:, None] + np.einsum("nkd,nkd->nk", c, c) - 2 * np.einsum("nkd,nd->nk", c, x), 0.0)
            d2[~valid] = np.inf
            width_here = keep if level == len(vocab.children) - 1 else beam
            order = np.argsort(d2, axis=1, kind="stable")[:, :width_here]
            nodes = np.where(np.isfinite(np.take_along_axis(d2, order, 1)), np.take_along_axis(kids, order, 1), -1)
            last_d2 = np.take_along_axis(d2, order, 1)
        got = min(m, nodes.shape[1])
        words[start:start + len(x), :got] = nodes[:, :got]
        dists[start:start + len(x), :got] = last_d2[:, :got]
    return words, dists


def soft_weights(d2: np.ndarray, sigma2: float) -> np.ndarray:
    """(N, m) Gaussian weights on the distances, each row normalised to sum 1 (inf: weight 0)."""
    if d2.size == 0:
        return np.zeros(d2.shape)
    best = np.min(d2, axis=1, keepdims=True)
    w = np.where(np.isfinite(d2), np.exp(-(d2 - np.where(np.isfinite(best), best, 0.0)) / (2.0 * sigma2)), 0.0)
    total = w.sum(axis=1, keepdims=True)
    return w / np.where(total > 0, total, 1.0)


@dataclass
class Entries:
    """Word occurrences of many images: image i owns rows offsets[i]:offsets[i+1], sorted by word.

    ``weight`` is each occurrence's soft weight, and after ``scale`` its share of the cosine."""

    word: np.ndarray
    angle: np.ndarray
    weight: np.ndarray
    offsets: np.ndarray


def assign(vocab: Vocabulary, fs: FeatureSet, n: int, geo: GeoConf, sigma2: float) -> tuple[sparse.csr_matrix, Entries]:
    """Soft word counts (M, W) of the n strongest features of each image, and their entries."""
    desc, owner = strongest(fs, n)
    angles = _strongest_angles(fs, n)
    words, d2 = nearest_words(vocab, desc, geo.soft, geo.beam)
    w = soft_weights(d2, sigma2)
    keep = (words >= 0) & (w > 0)
    own = np.broadcast_to(owner[:, None], words.shape)[keep]
    wd, wt = words[keep], w[keep]
    ang = np.broadcast_to(angles[:, None], words.shape)[keep]
    order = np.lexsort((wd, own))
    counts = sparse.csr_matrix((wt, (own, wd)), shape=(len(fs), vocab.size))
    counts.sum_duplicates()
    offsets = np.concatenate([[0], np.cumsum(np.bincount(own, minlength=len(fs)))]).astype(np.int64)
    return counts, Entries(wd[order], ang[order].astype(np.float64), wt[order], offsets)


def _strongest_angles(fs: FeatureSet, n: int) -> np.ndarray:
    rows = [np.arange(int(fs.offsets[i]), min(int(fs.offsets[i + 1]), int(fs.offsets[i]) + n)) for i in range(len(fs))]
    sel = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    return fs.keypoints[sel, 3].astype(np.float64) if len(sel) else np.zeros(0)


def scale_entries(entries: Entries, counts: sparse.csr_matrix, idf: np.ndarray) -> Entries:
    """Weights -> shares of the cosine: ``w idf_w / (total_i * ||tf-idf_i||)`` per occurrence."""
    counts = counts.tocsr()
    totals = np.asarray(counts.sum(axis=1)).ravel()
    tf = sparse.diags(1.0 / np.maximum(totals, 1e-12)) @ counts
    v = tf @ sparse.diags(idf)
    norms = np.sqrt(np.asarray(v.multiply(v).sum(axis=1)).ravel())
    owner = np.repeat(np.arange(len(entries.offsets) - 1), np.diff(entries.offsets))
    denom = totals[owner] * norms[owner]
    scaled = np.where(denom > 0, entries.weight * idf[entries.word] / np.where(denom > 0, denom, 1.0), 0.0)
    return Entries(entries.word, entries.angle, scaled, entries.offsets)


# ----------------------------------------------------------------------------- the angle vote
def angle_votes(q: Entries, qi: int, refs: Entries, cands: np.ndarray, bins: int, words: int) -> np.ndarray:
    """(len(cands), bins) vote histograms of query ``qi`` against reference ``cands``: every
    pair of occurrences of a shared word votes its weight product for the bin of
    ``(angle_ref - angle_query) mod 360``."""
    out = np.zeros((len(cands), bins))
    a, b = int(q.offsets[qi]), int(q.offsets[qi + 1])
    if a == b or not len(cands):
        return out
    starts, ends = refs.offsets[cands], refs.offsets[cands + 1]
    lens = ends - starts
    pos = np.repeat(starts - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens) + np.arange(int(lens.sum()))
    local = np.repeat(np.arange(len(cands), dtype=np.int64), lens)
    keys = local * words + refs.word[pos]  # sorted: each reference's rows are sorted by word
    qkeys = np.arange(len(cands), dtype=np.int64)[:, None] * words + q.word[a:b][None, :]
    lo = np.searchsorted(keys, qkeys.ravel(), "left")
    hi = np.searchsorted(keys, qkeys.ravel(), "right")
    cnt = hi - lo
    total = int(cnt.sum())
    if total == 0:
        return out
    qrow = np.repeat(np.tile(np.arange(a, b), len(cands)), cnt)
    kpos = np.repeat(lo - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt) + np.arange(total)
    rrow = pos[kpos]
    diff = np.mod(refs.angle[rrow] - q.angle[qrow], 360.0)
    b_idx = np.minimum((diff * bins / 360.0).astype(np.int64), bins - 1)
    flat = np.bincount(local[kpos] * bins + b_idx, weights=q.weight[qrow] * refs.weight[rrow], minlength=len(cands) * bins)
    return flat.reshape(len(cands), bins)


def peak(hist: np.ndarray) -> np.ndarray:
    """(C,) the largest sum of two circularly adjacent bins of each histogram."""
    if hist.size == 0:
        return np.zeros(len(hist))
    return (hist + np.roll(hist, -1, axis=1)).max(axis=1)


# ----------------------------------------------------------------------------- index and search
@dataclass
class GeoIndex:
    vocab: Vocabulary
    idf: np.ndarray
    refs: sparse.csr_matrix
    inverted: sparse.csr_matrix
    entries: Entries
    sigma2: float
    conf: BowConf
    geo: GeoConf

    def prepare(self, fs: FeatureSet) -> tuple[sparse.csr_matrix, Entries]:
        counts, entries = assign(self.vocab, fs, self.conf.keypoints, self.geo, self.sigma2)
        return tfidf(counts, self.idf), scale_entries(entries, counts, self.idf)

    def search(self, fs: FeatureSet, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k references of every image of ``fs``: (dist (Q, k), idx (Q, k)) as ``BowIndex.search``;
        dist = 1 - (cos + g peak) / (1 + g)."""
        n_ref = self.refs.shape[0]
        k = min(int(k), n_ref)
        nq = len(fs)
        if nq == 0 or k <= 0:
            return np.zeros((nq, max(k, 0))), np.zeros((nq, max(k, 0)), np.int64)
        vq, eq = self.prepare(fs)
        g = float(self.geo.geo_weight)
        n_cand = n_ref if not g else min(n_ref, max(k, self.geo.candidates or 3 * k))
        idx = np.empty((nq, k), np.int64)
        dist = np.empty((nq, k))
        for i in range(nq):
            cos = (vq[i] @ self.inverted).toarray().ravel()
            order = np.lexsort((np.arange(n_ref), -cos))
            cands = order[:n_cand]
            score = cos[cands].copy()
            if g:
                score += g * peak(angle_votes(eq, i, self.entries, cands, self.geo.angle_bins, self.vocab.size))
            best = np.lexsort((cands, -score))[:k]
            idx[i] = cands[best]
            dist[i] = 1.0 - score[best] / (1.0 + g)
        return np.clip(dist, 0.0, None), idx


def build_geo_index(texture: Texture, conf: BowConf, geo: GeoConf) -> GeoIndex:
    """The soft-assigned reference histograms and word entries of a texture (cached)."""
    import cv2

    conf, geo = conf.check(), geo.check()
    fs = texture_features(texture, None, conf.extraction())
    vocab = texture_vocabulary(texture, conf, fs)
    soft_key = {"soft": geo.soft, "sigma": geo.sigma, "beam": geo.beam}
    key = make_key(kind="bow-geo-references", version=[BOW_VERSION, GEO_VERSION], texture=texture.map_fingerprint(),
                   refs=list(texture.database.paths), conf=asdict(conf), soft=soft_key, opencv=cv2.__version__)

    def compute() -> dict[str, np.ndarray]:
        desc, _ = strongest(fs, conf.keypoints)
        _, d2 = nearest_words(vocab, desc[::max(1, len(desc) // 20000)], 1, 1)
        finite = d2[np.isfinite(d2)]
        sigma2 = float(geo.sigma ** 2 * max(np.median(finite) if finite.size else 1.0, 1e-12))
        counts, entries = assign(vocab, fs, conf.keypoints, geo, sigma2)
        df = np.bincount(counts.indices, minlength=vocab.size)
        idf = np.where(df > 0, np.log(max(counts.shape[0], 1) / np.maximum(df, 1)), 0.0)
        v = tfidf(counts, idf)
        e = scale_entries(entries, counts, idf)
        return {"idf": idf, "data": v.data, "indices": v.indices, "indptr": v.indptr, "shape": np.array(v.shape),
                "sigma2": np.array(sigma2), "word": e.word, "angle": e.angle, "weight": e.weight, "offsets": e.offsets}

    a = cached_arrays("bow-geo-references", key, compute)
    refs = sparse.csr_matrix((a["data"], a["indices"], a["indptr"]), shape=tuple(int(s) for s in a["shape"]))
    entries = Entries(a["word"], a["angle"], a["weight"], a["offsets"])
    return GeoIndex(vocab, a["idf"], refs, refs.T.tocsr(), entries, float(a["sigma2"]), conf, geo)


def retrieve(texture: Texture, query_paths: Seq[str], k: int, conf: BowConf, geo: GeoConf,
             index: GeoIndex | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Top-k references of ``query_paths`` of ``texture`` with the improvements of ``geo``."""
    index = index or build_geo_index(texture, conf, geo)
    return index.search(texture_features(texture, list(query_paths), conf.extraction()), k)
