"""The exact core shared by every nearest-neighbour index: the ``Index`` base class, the
float64 re-rank, the float32 brute-force search (``brute``) and its bfloat16 twin
(``brute-bf16``, the screen of ``groundret.nn.knn``).

Each index selects ``k + RERANK_MARGIN`` candidates its own way (``Index._candidates``);
``rerank`` then orders them all by the same float64 distance ``||q - r||`` and the same
(distance, index) order, which is why the exact back-ends give identical top-k.
"""
from __future__ import annotations

import numpy as np

from groundret.nn.knn import BF16Screen

RERANK_MARGIN = 8
# Candidates re-ranked per pass: 64 x 1,000 float64 (512 KiB) stays in a core's L2 cache.
RERANK_ROWS = 64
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
    # One query at a time through a (RERANK_ROWS, D) float64 buffer that stays in cache: ~3x
    # faster than one (Q, m, D) temporary, and bitwise the same sums (same reduction per row).
    step = min(m, RERANK_ROWS)
    buf = np.empty((step, vectors.shape[1]))
    for i in range(q_count):
        for a in range(0, m, step):
            rows = buf[:min(m, a + step) - a]
            np.subtract(vectors[safe[i, a:a + step]], queries[i], out=rows, dtype=np.float64)
            d[i, a:a + step] = np.einsum("md,md->m", rows, rows)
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
        """(Q, >= m) candidates by query blocks, -1 padded where a block keeps fewer than the
        widest (``brute`` keeps m per block)."""
        n = len(self)
        if m >= n:
            return np.broadcast_to(np.arange(n), (len(queries), n)).copy()
        if self.offset is not None:
            queries = queries - self.offset
        blocks = [self._block_candidates(queries[a:a + QUERY_BLOCK], m) for a in range(0, len(queries), QUERY_BLOCK)]
        if len(blocks) == 1:
            return blocks[0]
        widest = max(b.shape[1] for b in blocks)
        return np.concatenate([np.pad(b, ((0, 0), (0, widest - b.shape[1])), constant_values=-1) for b in blocks])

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
            keep_d, keep_i = block_best_m(d, a, m)
            best_d.append(keep_d)
            best_i.append(keep_i)
        return merge_best_m(best_d, best_i, m)


class BruteBF16Index(BruteIndex):
    """Exact, with the (centred) map streamed in bfloat16: ``knn.BF16Screen``, whose error bound
    proves which references can be among the nearest, finds each query's exact k + margin
    nearest; they are re-ranked like every other index's, so it returns what ``brute`` returns.

    The bfloat16 copy is half the bytes of float32 and runs on the CPU's bfloat16 matrix units
    (AVX512-BF16 / AMX) where there are some. Blocks of fewer than ``MIN_BATCH`` queries go
    straight to float32: a single query is bound by memory bandwidth, where float32 already runs
    at the floor and torch's bfloat16 matrix-vector product is slower.
    """

    kind = "brute-bf16"
    MIN_BATCH = 16

    def __init__(self, vectors: np.ndarray) -> None:
        super().__init__(vectors)
        self.screen = BF16Screen(self.search_vectors)

    def _block_candidates(self, q: np.ndarray, m: int) -> np.ndarray:
        if len(q) < self.MIN_BATCH:
            return super()._block_candidates(q, m)
        return self.screen.knn(q, m)[1]


def block_best_m(d: np.ndarray, offset: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The m smallest of each row of a (Q, n) distance block whose columns start at reference
    ``offset``: (distances (Q, <= m), reference indices (Q, <= m)), in no order."""
    if d.shape[1] > m:
        part = np.argpartition(d, m - 1, axis=1)[:, :m]
        return np.take_along_axis(d, part, axis=1), part + offset
    return d, np.broadcast_to(np.arange(offset, offset + d.shape[1]), d.shape)


def merge_best_m(best_d: list[np.ndarray], best_i: list[np.ndarray], m: int) -> np.ndarray:
    """(Q, <= m) indices of the m smallest over the blocks' kept ``block_best_m`` results."""
    if len(best_d) == 1:
        return best_i[0]
    d, i = np.concatenate(best_d, axis=1), np.concatenate(best_i, axis=1)
    if d.shape[1] <= m:
        return i
    part = np.argpartition(d, m - 1, axis=1)[:, :m]
    return np.take_along_axis(i, part, axis=1)
