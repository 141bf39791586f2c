"""Nearest-neighbour indexes over embeddings: k-d tree, exact brute force, faiss.

``build_index(kind, vectors) -> Index``; ``index.search(queries (Q, D), k) -> (dist (Q, k), idx (Q, k))``
with L2 distances (not squared), ascending, ties broken by the smaller reference index.

Exact back-ends (``kdtree``, ``brute``, ``faiss``) give identical top-k: each one selects
``k + margin`` candidates its own way, then all re-rank the candidates by the same float64
distance ``||q - r||`` and the same (distance, index) order. A true top-k member is lost only
if it falls behind ``margin`` other candidates through float32 rounding in the first stage.

``faiss-hnsw`` (HNSW graph) and ``faiss-ivf`` (inverted lists over k-means cells, ``nprobe``
cells scanned per query) are approximate: measure their recall against ``brute`` (see
``recall_against``) before trusting them.

Maps past one machine: ``ShardedIndex`` holds several indexes over consecutive slices of the
references (each may live elsewhere: only ``search`` results cross the boundary) and merges
their top-k by the same (distance, index) order, so over exact shards it returns exactly
the global top-k (``merge_topk``).
"""
from __future__ import annotations

import numpy as np

RERANK_MARGIN = 8
# Bounds the temporary (chunk, R) float32 distance block of the brute-force search.
BRUTE_BLOCK_ELEMENTS = 1 << 24
# Queries per GEMM of the brute-force search (a batch of 64 is one GEMM).
QUERY_BLOCK = 256


class Index:
    """Base class: holds the vectors (R, D) float32 for the exact re-rank."""

    kind = "base"
    exact = True

    def __init__(self, vectors: np.ndarray) -> None:
        vectors = np.ascontiguousarray(np.asarray(vectors, dtype=np.float32))
        if vectors.ndim != 2:
            raise ValueError(f"vectors must be (R, D), got shape {vectors.shape}")
        self.vectors = vectors

    def __len__(self) -> int:
        return self.vectors.shape[0]

    @property
    def dim(self) -> int:
        return self.vectors.shape[1]

    def _candidates(self, queries: np.ndarray, m: int) -> np.ndarray:
        """(Q, m) candidate indices (any order, may contain -1 for none)."""
        raise NotImplementedError

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest references of each query.

        Args:
            queries: (Q, D) float. k: number of neighbours (capped at the number of references).
        Returns:
            dist (Q, k) float64 L2 distances, ascending; idx (Q, k) int64.
        """
        queries = np.ascontiguousarray(np.asarray(queries, dtype=np.float32))
        if queries.ndim != 2 or (len(queries) and queries.shape[1] != self.dim):
            raise ValueError(f"queries must be (Q, {self.dim}), got shape {queries.shape}")
        k = min(int(k), len(self))
        if k <= 0 or len(queries) == 0:
            return np.zeros((len(queries), max(k, 0))), np.zeros((len(queries), max(k, 0)), np.int64)
        m = min(len(self), k + RERANK_MARGIN)
        cand = self._candidates(queries, m)
        return rerank(self.vectors, queries, cand, k)


def rerank(vectors: np.ndarray, queries: np.ndarray, cand: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact float64 distances of the candidates, sorted by (distance, index), cut to k.

    ``cand`` (Q, m) may hold -1 (no candidate); those sort last.
    """
    q_count, m = cand.shape
    d = np.empty((q_count, m))
    safe = np.where(cand >= 0, cand, 0)
    # One query at a time through an (m, D) float64 buffer that stays in cache: ~3x faster than
    # one (Q, m, D) temporary, and bitwise the same sums (same reduction per row).
    buf = np.empty((m, vectors.shape[1]))
    for i in range(q_count):
        np.subtract(vectors[safe[i]], queries[i], out=buf, dtype=np.float64)
        d[i] = np.einsum("md,md->m", buf, buf)
    np.sqrt(d, out=d)
    d[cand < 0] = np.inf
    key_idx = np.where(cand >= 0, cand, np.iinfo(np.int64).max)
    order = np.lexsort((key_idx, d), axis=1)[:, :k]
    d_sorted = np.take_along_axis(d, order, axis=1)
    i_sorted = np.take_along_axis(key_idx, order, axis=1)
    return d_sorted, np.where(np.isfinite(d_sorted), i_sorted, -1)


class BruteIndex(Index):
    """Exact: ``||q||^2 - 2 q.r + ||r||^2`` by a float32 matrix product, then argpartition."""

    kind = "brute"

    def __init__(self, vectors: np.ndarray) -> None:
        super().__init__(vectors)
        norms = np.einsum("rd,rd->r", self.vectors, self.vectors)
        mean = self.vectors.mean(axis=0, dtype=np.float64)
        offset2 = float(mean @ mean)
        spread2 = float(norms.mean(dtype=np.float64)) - offset2
        # Vectors far from the origin (untrained embeddings) make ||r||^2 - 2 q.r cancel in
        # float32; distances do not change under a shift, so search a centred copy then.
        if offset2 > 0.25 * max(spread2, 0.0):
            self.offset: np.ndarray | None = mean.astype(np.float32)
            self.search_vectors = self.vectors - self.offset
            norms = np.einsum("rd,rd->r", self.search_vectors, self.search_vectors)
        else:
            self.offset = None
            self.search_vectors = self.vectors
        self.norms = norms

    def _candidates(self, queries: np.ndarray, m: int) -> np.ndarray:
        n = len(self)
        if m >= n:
            return np.broadcast_to(np.arange(n), (len(queries), n)).copy()
        if self.offset is not None:
            queries = queries - self.offset
        out = np.empty((len(queries), m), np.int64)
        for start in range(0, len(queries), QUERY_BLOCK):
            out[start:start + QUERY_BLOCK] = self._block_candidates(queries[start:start + QUERY_BLOCK], m)
        return out

    def _block_candidates(self, q: np.ndarray, m: int) -> np.ndarray:
        """(Q, m) candidates of a query block: blocks of references so that the (Q, block)
        distance temporary stays under BRUTE_BLOCK_ELEMENTS, each block's best m kept."""
        n = len(self)
        # ||q||^2 is constant per row and left out; -2 q is exact in float32 (a power of two),
        # so the product gives -2 q.r with one pass fewer over the distance block.
        q2 = q * np.float32(-2.0)
        step = max(m, BRUTE_BLOCK_ELEMENTS // len(q))
        best_d, best_i = [], []
        for a in range(0, n, step):
            block = self.search_vectors[a:a + step]
            if len(q) == 1:
                d = (block @ q2[0])[None, :]  # matrix-vector: one pass over the map
            else:
                d = q2 @ block.T  # BLAS GEMM over the query batch
            d += self.norms[None, a:a + step]
            if d.shape[1] > m:
                part = np.argpartition(d, m - 1, axis=1)[:, :m]
                best_d.append(np.take_along_axis(d, part, axis=1))
                best_i.append(part + a)
            else:
                best_d.append(d)
                best_i.append(np.broadcast_to(np.arange(a, a + d.shape[1]), d.shape))
        if len(best_d) == 1:
            return best_i[0]
        d, i = np.concatenate(best_d, axis=1), np.concatenate(best_i, axis=1)
        part = np.argpartition(d, m - 1, axis=1)[:, :m]
        return np.take_along_axis(i, part, axis=1)


class KDTreeIndex(Index):
    """scikit-learn's k-d tree (the paper's choice); exact, slow in high dimensions."""

    kind = "kdtree"

    def __init__(self, vectors: np.ndarray, leaf_size: int = 40) -> None:
        super().__init__(vectors)
        from sklearn.neighbors import KDTree

        self.tree = KDTree(self.vectors.astype(np.float64), leaf_size=leaf_size)

    def _candidates(self, queries: np.ndarray, m: int) -> np.ndarray:
        return self.tree.query(queries.astype(np.float64), k=m, return_distance=False).astype(np.int64)


class FaissFlatIndex(Index):
    """faiss ``IndexFlatL2``: exact."""

    kind = "faiss"

    def __init__(self, vectors: np.ndarray) -> None:
        super().__init__(vectors)
        import faiss

        self.index = faiss.IndexFlatL2(self.dim)
        self.index.add(self.vectors)

    def _candidates(self, queries: np.ndarray, m: int) -> np.ndarray:
        _, idx = self.index.search(queries, m)
        return idx.astype(np.int64)


class FaissIVFIndex(Index):
    """faiss ``IndexIVFFlat``: approximate; k-means cells, ``nprobe`` of ``nlist`` scanned per query.

    ``nlist`` defaults to ~sqrt(R); the quantizer trains (10 k-means iterations) on at most
    ``64 * nlist`` evenly spread references, so training costs O(R^1.5 D) at the default and
    adding O(R^1.5 D) too (each reference against every cell centre).
    """

    kind = "faiss-ivf"
    exact = False

    def __init__(self, vectors: np.ndarray, nlist: int | None = None, nprobe: int = 32, seed: int = 0) -> None:
        super().__init__(vectors)
        import faiss

        n = len(self)
        nlist = int(nlist or max(1, round(np.sqrt(n))))
        nlist = max(1, min(nlist, n // 39 if n >= 39 else 1))  # faiss wants >= 39 training points per cell
        self.quantizer = faiss.IndexFlatL2(self.dim)
        self.index = faiss.IndexIVFFlat(self.quantizer, self.dim, nlist, faiss.METRIC_L2)
        if n:
            step = max(1, n // (64 * nlist))
            self.index.cp.seed = seed
            self.index.cp.niter = 10
            self.index.train(self.vectors[::step])
            self.index.add(self.vectors)
        self.index.nprobe = min(int(nprobe), nlist)

    @property
    def nprobe(self) -> int:
        return int(self.index.nprobe)

    @nprobe.setter
    def nprobe(self, value: int) -> None:
        self.index.nprobe = max(1, min(int(value), self.index.nlist))

    def _candidates(self, queries: np.ndarray, m: int) -> np.ndarray:
        _, idx = self.index.search(queries, m)
        return idx.astype(np.int64)


class FaissHNSWIndex(Index):
    """faiss ``IndexHNSWFlat``: approximate, for maps too big for a linear scan per query."""

    kind = "faiss-hnsw"
    exact = False

    def __init__(self, vectors: np.ndarray, neighbours: int = 32, ef_construction: int = 80, ef_search: int = 256) -> None:
        super().__init__(vectors)
        import faiss

        self.index = faiss.IndexHNSWFlat(self.dim, neighbours)
        self.index.hnsw.efConstruction = ef_construction
        self.index.add(self.vectors)
        self.index.hnsw.efSearch = ef_search

    def _candidates(self, queries: np.ndarray, m: int) -> np.ndarray:
        self.index.hnsw.efSearch = max(self.index.hnsw.efSearch, m)
        _, idx = self.index.search(queries, m)
        return idx.astype(np.int64)


INDEXES: dict[str, type[Index]] = {
    "kdtree": KDTreeIndex,
    "brute": BruteIndex,
    "faiss": FaissFlatIndex,
    "faiss-hnsw": FaissHNSWIndex,
    "faiss-ivf": FaissIVFIndex,
}
EXACT_INDEXES = tuple(k for k, v in INDEXES.items() if v.exact)


def build_index(kind: str, vectors: np.ndarray, **options) -> Index:
    """An index of ``vectors`` (R, D) of one of the kinds in ``INDEXES``."""
    if kind not in INDEXES:
        raise ValueError(f"unknown index {kind!r} (known: {', '.join(INDEXES)})")
    return INDEXES[kind](vectors, **options)


def recall_against(approx_idx: np.ndarray, exact_idx: np.ndarray) -> float:
    """Fraction of the exact top-k found by an approximate search: (Q, k), (Q, k) -> [0, 1]."""
    if exact_idx.size == 0:
        return 1.0
    hits = sum(len(np.intersect1d(a, e)) for a, e in zip(approx_idx, exact_idx))
    return hits / exact_idx.size


def merge_topk(parts: list[tuple[np.ndarray, np.ndarray]], offsets: list[int] | np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Merge per-shard results into one top-k by (distance, global index).

    Args:
        parts: per shard, (dist (Q, k_s), idx (Q, k_s)) with shard-local indices (-1: none).
        offsets: per shard, the global index of its first reference.
        k: neighbours to keep.
    Returns:
        dist (Q, k') float64, idx (Q, k') int64 global indices, k' = min(k, sum k_s).
    """
    if not parts:
        raise ValueError("merge_topk needs at least one shard result")
    dist = np.concatenate([d for d, _ in parts], axis=1)
    idx = np.concatenate([np.where(i >= 0, i + int(off), -1) for (_, i), off in zip(parts, offsets)], axis=1)
    k = min(int(k), dist.shape[1])
    key = np.where(idx >= 0, idx, np.iinfo(np.int64).max)
    order = np.lexsort((key, dist), axis=1)[:, :k]
    return np.take_along_axis(dist, order, axis=1), np.take_along_axis(idx, order, axis=1)


class ShardedIndex:
    """An index made of shards over consecutive slices of the references.

    Each shard answers its own top-k; ``merge_topk`` keeps the global top-k. Over exact
    shards the result equals one exact index over all references (same distances, same
    (distance, index) order): the merge loses nothing because every global top-k member
    is in its own shard's top-k. Shards may be any ``Index`` (or anything with ``search``
    and ``len``), e.g. one per machine or per memory-mapped file on disk.
    """

    exact: bool

    def __init__(self, shards: list) -> None:
        if not shards:
            raise ValueError("a sharded index needs at least one shard")
        self.shards = list(shards)
        sizes = [len(s) for s in self.shards]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._len = int(sum(sizes))
        self.exact = all(getattr(s, "exact", False) for s in self.shards)

    def __len__(self) -> int:
        return self._len

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """As ``Index.search``: dist (Q, k) float64 ascending, idx (Q, k) int64 global indices."""
        return merge_topk([s.search(queries, k) for s in self.shards], self.offsets, min(int(k), len(self)))


def build_sharded(kind: str, vectors: np.ndarray, shards: int, **options) -> ShardedIndex:
    """``shards`` indexes of one kind over consecutive, near-equal slices of ``vectors`` (R, D).

    ``vectors`` may be a memory map (``np.load(path, mmap_mode="r")``): each shard reads only
    its own slice.
    """
    n = len(vectors)
    shards = max(1, min(int(shards), max(1, n)))
    bounds = np.linspace(0, n, shards + 1).round().astype(int)
    return ShardedIndex([build_index(kind, vectors[a:b], **options) for a, b in zip(bounds[:-1], bounds[1:])])
