"""Bag-of-Words retrieval: hierarchical k-means vocabulary, TF-IDF histograms, inverted index.

The baseline of StreetMap (Chen et al.) as tuned by Radhakrishnan et al.:

1. local features of every image, the ``n`` strongest by detector response (``features``);
2. a vocabulary per texture, clustered as FBOW does by hierarchical k-means (branching
   ``B``, depth ``L``, the last level's branching chosen to reach ``vocab_size`` words) from
   the ``vocab_features`` strongest features of up to ``vocab_images`` reference images.
   Binary descriptors are clustered on their unpacked bits (L2 on 0/1 vectors is the
   Hamming distance);
3. TF-IDF weighted word histograms, L2-normalised: ``v_w = tf_w * log(R / df_w)``;
4. scoring by the cosine similarity through an inverted index (word -> references holding
   it: the CSR transpose of the reference histograms), distance = 1 - similarity.

Vocabularies and reference histograms are cached keyed by everything that made them.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Sequence as Seq

import numpy as np
from scipy import sparse

from groundret.cache import cached_arrays, make_key
from groundret.data.dataset import Texture
from groundret.errors import InputError
from groundret.models.local_features import FeatureConf, FeatureSet, check_feature, is_binary, texture_features

BOW_VERSION = 2  # bump when the vocabulary or weighting changes: part of every cache key
QUANTIZE_BLOCK = 1 << 23  # floats in the (chunk, B, D) gathered-centroid temporary


@dataclass(frozen=True)
class BowConf:
    """Everything that defines a BoW retrieval.

    Attributes:
        feature: a name of ``features.FEATURES``.
        keypoints: n, the strongest keypoints per image used in the histograms.
        vocab_size: target number of words (leaves of the tree).
        branching: B, children per node above the last level.
        vocab_images: at most this many reference images (evenly spread) train the vocabulary.
        vocab_features: the strongest features of each of them used for training.
        kmeans_iters, seed: k-means settings.
        downscale: images are resized by this factor before extraction.
    """

    feature: str = "sift"
    keypoints: int = 1000
    vocab_size: int = 10_000
    branching: int = 10
    vocab_images: int = 1000
    vocab_features: int = 1000
    kmeans_iters: int = 12
    seed: int = 0
    downscale: float = 1.0

    def check(self) -> "BowConf":
        check_feature(self.feature)
        for name in ("keypoints", "vocab_size", "vocab_images", "vocab_features", "kmeans_iters"):
            if getattr(self, name) <= 0:
                raise InputError(None, f"BoW {name.replace('_', ' ')} must be positive, got {getattr(self, name)}")
        if self.branching < 2:
            raise InputError(None, f"BoW branching must be at least 2, got {self.branching}")
        if not 0 < self.downscale <= 1:
            raise InputError(None, f"BoW downscale must be in (0, 1], got {self.downscale}")
        return self

    def levels(self) -> list[int]:
        """Branching per level: B, ..., B, b_last with B^(L-1) * b_last >= vocab_size."""
        depth = max(1, math.ceil(math.log(self.vocab_size) / math.log(self.branching) - 1e-9))
        upper = self.branching ** (depth - 1)
        return [self.branching] * (depth - 1) + [max(2, math.ceil(self.vocab_size / upper))]

    def extraction(self) -> FeatureConf:
        """One extraction serves both uses: rows are strongest first, so prefixes are the top n."""
        return FeatureConf(self.feature, max(self.keypoints, self.vocab_features), self.downscale)

    def vocab_key(self) -> dict:
        d = asdict(self)
        d.pop("keypoints")  # the vocabulary does not depend on n
        return d


# ----------------------------------------------------------------------------- descriptors
def as_float(desc: np.ndarray, binary: bool) -> np.ndarray:
    """(N, D) descriptors -> float32 vectors: binary ones unpacked to (N, 8 D) bits."""
    if binary:
        return np.unpackbits(np.ascontiguousarray(desc, dtype=np.uint8), axis=1).astype(np.float32)
    return np.ascontiguousarray(desc, dtype=np.float32)


def strongest(fs: FeatureSet, n: int, images: Seq[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The first (strongest) n descriptors of each chosen image.

    Returns:
        descriptors (N, D) and owner (N,) int64: the position of the image in ``images``.
    """
    images = range(len(fs)) if images is None else images
    rows, owner = [], []
    for j, i in enumerate(images):
        a = int(fs.offsets[i])
        b = min(int(fs.offsets[i + 1]), a + n)
        rows.append(np.arange(a, b))
        owner.append(np.full(b - a, j, np.int64))
    if not rows:
        return fs.descriptors[:0], np.zeros(0, np.int64)
    sel = np.concatenate(rows)
    return fs.descriptors[sel], np.concatenate(owner)


# ----------------------------------------------------------------------------- vocabulary
@dataclass
class Vocabulary:
    """A hierarchical k-means tree.

    Attributes:
        children: per level l, (nodes_l, B_l) int64 ids of the child nodes at level l+1 (-1: none);
            level 0 has the single root.
        centroids: per level l+1, (nodes_{l+1}, D) float32 centroids.
        binary: whether descriptors are unpacked bits.
    The words are the nodes of the last level: ``size = len(centroids[-1])``.
    """

    children: list[np.ndarray]
    centroids: list[np.ndarray]
    binary: bool

    @property
    def size(self) -> int:
        return len(self.centroids[-1])

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {"binary": np.array(self.binary), "depth": np.array(len(self.children))}
        for l, (ch, ce) in enumerate(zip(self.children, self.centroids)):
            out[f"children{l}"] = ch
            out[f"centroids{l}"] = ce
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "Vocabulary":
        depth = int(arrays["depth"])
        return cls([arrays[f"children{l}"] for l in range(depth)], [arrays[f"centroids{l}"] for l in range(depth)],
                   bool(arrays["binary"]))

    def quantize(self, desc: np.ndarray) -> np.ndarray:
        """(N, D) raw descriptors -> (N,) int64 word ids (descending the tree greedily)."""
        n = len(desc)
        words = np.zeros(n, np.int64)
        norms = [np.einsum("bd,bd->b", ce, ce) for ce in self.centroids]
        width = max(ch.shape[1] for ch in self.children)
        dim = self.centroids[0].shape[1]
        chunk = max(1, QUANTIZE_BLOCK // (width * dim))
        for start in range(0, n, chunk):
            x = as_float(desc[start:start + chunk], self.binary)
            node = np.zeros(len(x), np.int64)
            rows = np.arange(len(x))
            for ch, ce, cn in zip(self.children, self.centroids, norms):
                kids = ch[node]  # (n, B)
                valid = kids >= 0
                safe = np.where(valid, kids, 0)
                # ||x - c||^2 minus the constant ||x||^2
                d2 = cn[safe] - 2 * np.matmul(ce[safe], x[:, :, None])[..., 0]
                d2[~valid] = np.inf
                node = kids[rows, np.argmin(d2, axis=1)]
            words[start:start + len(x)] = node
        return words


def _sq_dists(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(n, k) squared L2 distances, without the constant ||x||^2 (argmin is unchanged)."""
    return (c * c).sum(1)[None, :] - 2.0 * (x @ c.T)


def _kmeans(x: np.ndarray, k: int, iters: int, seed: int) -> np.ndarray:
    """(k', D) centroids of x by k-means++ seeding and Lloyd iterations (k' <= k).

    Plain numpy on purpose: a vocabulary tree runs thousands of small clusterings, where an
    OpenMP library's thread start-up (and spinning on a shared machine) costs more than the work.
    """
    uniq = np.unique(x, axis=0) if len(x) <= 4 * k else x
    if len(uniq) <= k:
        return np.ascontiguousarray(uniq, dtype=np.float32)
    rng = np.random.default_rng(seed)
    sample = x if len(x) <= 256 * k else x[rng.choice(len(x), 256 * k, replace=False)]
    sample = np.ascontiguousarray(sample, dtype=np.float32)
    xx = np.einsum("nd,nd->n", sample, sample)
    centres = [sample[rng.integers(len(sample))]]
    closest = np.maximum(xx + _sq_dists(sample, centres[0][None])[:, 0], 0)
    for _ in range(1, k):  # k-means++: draw proportionally to the squared distance
        total = closest.sum()
        pick = rng.integers(len(sample)) if total <= 0 else rng.choice(len(sample), p=closest / total)
        centres.append(sample[pick])
        closest = np.minimum(closest, np.maximum(xx + _sq_dists(sample, sample[pick][None])[:, 0], 0))
    c = np.stack(centres)
    for _ in range(iters):
        lab = np.argmin(_sq_dists(sample, c), axis=1)
        onehot = np.zeros((len(sample), k), np.float32)
        onehot[np.arange(len(sample)), lab] = 1.0
        sums = onehot.T @ sample  # per-cluster sums through BLAS (np.add.at is slow)
        counts = np.bincount(lab, minlength=k)[:, None]
        new = np.where(counts > 0, sums / np.maximum(counts, 1), c)
        if np.allclose(new, c):
            break
        c = new.astype(np.float32)
    return np.ascontiguousarray(c, dtype=np.float32)


def _assign(x: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    return np.argmin(_sq_dists(x, centroids), axis=1)


def train_vocabulary(desc: np.ndarray, conf: BowConf) -> Vocabulary:
    """Hierarchical k-means of (N, D) raw descriptors, level by level (breadth first)."""
    binary = is_binary(conf.feature)
    x = as_float(desc, binary)
    if len(x) == 0:
        raise InputError(None, f"no {conf.feature} features found in the reference images: cannot build a vocabulary")
    branching = conf.levels()
    members = [np.arange(len(x))]  # points of each node of the current level
    children, centroids = [], []
    for level, b in enumerate(branching):
        ch = np.full((len(members), b), -1, np.int64)
        level_centroids, next_members = [], []
        for node, idx in enumerate(members):
            cent = _kmeans(x[idx], b, conf.kmeans_iters, conf.seed + level)
            lab = _assign(x[idx], cent) if len(cent) > 1 else np.zeros(len(idx), np.int64)
            used = 0
            for j in range(len(cent)):
                mine = idx[lab == j]
                if not len(mine):
                    continue  # an empty cluster never becomes a word
                ch[node, used] = len(level_centroids)
                used += 1
                level_centroids.append(cent[j])
                next_members.append(mine)
        children.append(ch)
        centroids.append(np.stack(level_centroids).astype(np.float32))
        members = next_members
    return Vocabulary(children, centroids, binary)


def vocabulary_images(n_refs: int, limit: int) -> np.ndarray:
    """Up to ``limit`` reference indices spread evenly over the map list."""
    if n_refs <= limit:
        return np.arange(n_refs)
    return np.unique(np.linspace(0, n_refs - 1, limit).round().astype(np.int64))


def texture_vocabulary(texture: Texture, conf: BowConf, ref_features: FeatureSet | None = None) -> Vocabulary:
    """The cached vocabulary of a texture's reference images."""
    import cv2

    conf = conf.check()
    key = make_key(kind="bow-vocabulary", version=BOW_VERSION, texture=texture.map_fingerprint(),
                   refs=list(texture.database.paths), conf=conf.vocab_key(), opencv=cv2.__version__)

    def compute() -> dict[str, np.ndarray]:
        fs = ref_features if ref_features is not None else texture_features(texture, None, conf.extraction())
        desc, _ = strongest(fs, conf.vocab_features, vocabulary_images(len(fs), conf.vocab_images))
        return train_vocabulary(desc, conf).to_arrays()

    return Vocabulary.from_arrays(cached_arrays("bow-vocabulary", key, compute))


# ----------------------------------------------------------------------------- histograms
def word_counts(vocab: Vocabulary, fs: FeatureSet, n: int) -> sparse.csr_matrix:
    """(M, W) word counts of the n strongest features of each image of ``fs``."""
    desc, owner = strongest(fs, n)
    words = vocab.quantize(desc)
    counts = sparse.csr_matrix((np.ones(len(words), np.float64), (owner, words)), shape=(len(fs), vocab.size))
    counts.sum_duplicates()
    return counts


def tfidf(counts: sparse.csr_matrix, idf: np.ndarray) -> sparse.csr_matrix:
    """L2-normalised TF-IDF rows: tf = count / words in the image, times idf."""
    counts = counts.tocsr().astype(np.float64)
    totals = np.asarray(counts.sum(axis=1)).ravel()
    tf = sparse.diags(1.0 / np.maximum(totals, 1.0)) @ counts
    v = (tf @ sparse.diags(idf)).tocsr()
    norms = np.sqrt(np.asarray(v.multiply(v).sum(axis=1)).ravel())
    v = (sparse.diags(1.0 / np.where(norms > 0, norms, 1.0)) @ v).tocsr()
    v.eliminate_zeros()
    return v


@dataclass
class BowIndex:
    """Reference TF-IDF vectors of one texture and their inverted index.

    Attributes:
        vocab: the vocabulary; idf: (W,) float64; refs: (R, W) CSR L2-normalised rows;
        inverted: (W, R) CSR: word -> the references that hold it, with their weights.
    """

    vocab: Vocabulary
    idf: np.ndarray
    refs: sparse.csr_matrix
    inverted: sparse.csr_matrix
    conf: BowConf

    def vectors(self, fs: FeatureSet) -> sparse.csr_matrix:
        """(M, W) TF-IDF rows of images (features with at least ``conf.keypoints`` per image)."""
        return tfidf(word_counts(self.vocab, fs, self.conf.keypoints), self.idf)

    def search(self, queries: sparse.csr_matrix, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k references by cosine similarity, ties by smaller index.

        Returns:
            dist (Q, k) float64 = 1 - similarity, ascending; idx (Q, k) int64 (as ``Index.search``).
        """
        n_ref = self.refs.shape[0]
        k = min(int(k), n_ref)
        q = queries.shape[0]
        if q == 0 or k <= 0:
            return np.zeros((q, max(k, 0))), np.zeros((q, max(k, 0)), np.int64)
        idx = np.empty((q, k), np.int64)
        dist = np.empty((q, k))
        block = max(1, (1 << 22) // max(n_ref, 1))  # bounds the dense (block, R) score array
        for start in range(0, q, block):
            scores = (queries[start:start + block] @ self.inverted).toarray()  # the inverted index lookup
            # Sort by (-score, index): lexsort's last key is primary.
            if k < n_ref:
                part = np.argpartition(-scores, k - 1, axis=1)[:, :k]
                # argpartition may cut ties arbitrarily at the boundary: widen to all tied values.
                kth = np.take_along_axis(scores, part, axis=1).min(axis=1)
                for i in range(len(scores)):
                    cand = np.flatnonzero(scores[i] >= kth[i])
                    order = np.lexsort((cand, -scores[i, cand]))[:k]
                    idx[start + i] = cand[order]
            else:
                for i in range(len(scores)):
                    idx[start + i] = np.lexsort((np.arange(n_ref), -scores[i]))[:k]
            dist[start:start + len(scores)] = 1.0 - np.take_along_axis(scores, idx[start:start + len(scores)], axis=1)
        return np.maximum(dist, 0.0), idx


def build_index(texture: Texture, conf: BowConf) -> BowIndex:
    """Vocabulary + reference histograms of a texture (both cached)."""
    import cv2

    conf = conf.check()
    fs = texture_features(texture, None, conf.extraction())
    vocab = texture_vocabulary(texture, conf, fs)
    key = make_key(kind="bow-references", version=BOW_VERSION, texture=texture.map_fingerprint(),
                   refs=list(texture.database.paths), conf=asdict(conf), opencv=cv2.__version__)

    def compute() -> dict[str, np.ndarray]:
        counts = word_counts(vocab, fs, conf.keypoints)
        df = np.bincount(counts.indices, minlength=vocab.size)
        idf = np.where(df > 0, np.log(max(counts.shape[0], 1) / np.maximum(df, 1)), 0.0)
        v = tfidf(counts, idf)
        return {"idf": idf, "data": v.data, "indices": v.indices, "indptr": v.indptr, "shape": np.array(v.shape)}

    a = cached_arrays("bow-references", key, compute)
    refs = sparse.csr_matrix((a["data"], a["indices"], a["indptr"]), shape=tuple(int(s) for s in a["shape"]))
    return BowIndex(vocab, a["idf"], refs, refs.T.tocsr(), conf)


def retrieve(texture: Texture, query_paths: Seq[str], k: int, conf: BowConf, index: BowIndex | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Top-k references of the images ``query_paths`` of ``texture`` (query features cached):
    (dist (Q, k), idx (Q, k)) as ``BowIndex.search``."""
    index = index or build_index(texture, conf)
    # Same extraction as the references (strongest first): one cache serves every n.
    fs = texture_features(texture, list(query_paths), conf.extraction())
    return index.search(index.vectors(fs), k)


def time_queries(texture: Texture, query_paths: Seq[str], k: int, conf: BowConf, index: BowIndex | None = None) -> dict:
    """Per-image timings in ms, uncached: feature extraction, and the BoW query given the
    features (quantization, TF-IDF, inverted-index scoring and top-k)."""
    from groundret.models.local_features import Extractor

    index = index or build_index(texture, conf)
    extractor = Extractor(replace(conf.extraction(), max_keypoints=conf.keypoints))
    t_extract, t_query = [], []
    for rel in query_paths:
        image = texture.load_image(rel)
        t0 = time.perf_counter()
        kp, desc = extractor(image)
        t1 = time.perf_counter()
        fs = FeatureSet(kp, desc, np.array([0, len(kp)], np.int64))
        index.search(index.vectors(fs), k)
        t2 = time.perf_counter()
        t_extract.append(t1 - t0)
        t_query.append(t2 - t1)
    mean = lambda v: 1000.0 * float(np.mean(v)) if v else float("nan")  # noqa: E731
    return {"images": len(t_extract), "extraction_ms": mean(t_extract), "query_ms": mean(t_query),
            "vocabulary_words": index.vocab.size, "references": int(index.refs.shape[0])}
