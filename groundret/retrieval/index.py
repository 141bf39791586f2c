"""Nearest-neighbour indexes over embeddings: k-d tree, exact brute force, faiss.

``build_index(kind, vectors) -> Index``; ``index.search(queries (Q, D), k) -> (dist (Q, k), idx (Q, k))``
with L2 distances (not squared), ascending, ties broken by the smaller reference index.

Exact back-ends (``kdtree``, ``brute``, ``brute-bf16``, ``faiss``) give identical top-k: each
one selects ``k + margin`` candidates its own way, then all re-rank the candidates by the same
float64 distance ``||q - r||`` and the same (distance, index) order. A true top-k member is lost
only if it falls behind ``margin`` other candidates through float32 rounding in the first stage
(``brute-bf16`` proves its bfloat16 screen lost nothing, see ``BruteBF16Index``).

``faiss-hnsw`` (HNSW graph) and ``faiss-ivf`` (inverted lists over k-means cells, ``nprobe``
cells scanned per query) are approximate: measure their recall against ``brute`` (see
``recall_against``) before trusting them.

Maps past one machine: ``ShardedIndex`` holds several indexes over consecutive slices of the
references (each may live elsewhere: only ``search`` results cross the boundary) and merges
their top-k by the same (distance, index) order, so over exact shards it returns exactly
the global top-k (``merge_topk``).
"""
from __future__ import annotations

from typing import Any

import numpy as np

RERANK_MARGIN = 8
# Candidates re-ranked per pass: 64 x 1,000 float64 (512 KiB) stays in a core's L2 cache.
RERANK_ROWS = 64
# Bounds the temporary (chunk, R) float32 distance block of the brute-force search.
BRUTE_BLOCK_ELEMENTS = 1 << 24
# The bfloat16 screen's (Q, block) score block: small enough to stay in cache between the
# product and the comparison that follows it (2x faster than 2^24 at 10^6 references).
SCREEN_BLOCK_ELEMENTS = 1 << 21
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
        widest (``brute`` keeps m per block; ``brute-bf16`` a varying number)."""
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


# bfloat16 keeps 8 significant bits: rounding to nearest is off by at most 2^-9 relative.
BF16_UNIT = 2.0 ** -9
FP32_UNIT = 2.0 ** -24


class BruteBF16Index(BruteIndex):
    """Exact, with the map streamed in bfloat16: a screen whose error is bounded, then a proof.

    The bfloat16 copy of the (centred) map is half the bytes of float32 and runs on the
    CPU's bfloat16 matrix units (AVX512-BF16 / AMX) where there are some. Scores are
    ``q . r - ||r||^2 / 2`` (largest = nearest), computed per query block as one bfloat16
    product with a last column carrying ``-(||r||^2 / 2 - c)`` (c: its mean, so the column
    stays small). Then, per query:

    1. the ``m' = 4 (k + margin)`` best screen values ``s_j``;
    2. a bound ``E`` on ``|s_j - (score_j + c)|`` from the rounding of q, of the map, of the
       float32 accumulation over D + 1 terms and of the bfloat16 result (``2^-8 |s_j|``);
    3. ``T`` = the (k + margin)-th best lower bound ``s_j - E`` among the m'; if every
       reference outside the m' has an upper bound under ``T`` (``s_(m') + E < T``) it
       cannot be in the top-(k + margin): the candidates are those of the m' whose upper
       bound reaches ``T``, and they are re-ranked exactly like every other index's;
    4. otherwise (rare; near-ties in bfloat16) the query is searched again in float32.

    Blocks of fewer than ``MIN_BATCH`` queries go straight to float32: a single query is bound
    by memory bandwidth, where float32 already runs at the floor and torch's bfloat16
    matrix-vector product is slower. So it returns what ``brute`` returns (``fallbacks``
    counts the queries of step 4). The
    bound assumes float32 accumulation of the bfloat16 products, which is checked on a test
    product when the index is built (``ValueError`` if this torch build rounds worse).
    """

    kind = "brute-bf16"
    SCREEN_FACTOR = 4
    MIN_BATCH = 16

    def __init__(self, vectors: np.ndarray) -> None:
        import torch

        super().__init__(vectors)
        _check_bf16_accumulation(self.dim)
        sv = self.search_vectors
        n, dim = sv.shape
        half_norm2 = self.norms.astype(np.float64) / 2.0  # float32 sums: within D u of exact
        self.centre = float(half_norm2.mean()) if n else 0.0
        # The augmented map [r, -(h - c), 0...] in bfloat16, made in chunks (no float64 copy);
        # rows padded to a multiple of 32 values: the bfloat16 GEMM is ~2x faster aligned.
        self.width = -(-(dim + 1) // 32) * 32
        self.low = torch.zeros((n, self.width), dtype=torch.bfloat16)
        row_err, low_norm, col_err = np.zeros(n, np.float32), np.zeros(n, np.float32), np.zeros(n)
        for a in range(0, n, 65536):
            block = torch.from_numpy(sv[a:a + 65536])
            self.low[a:a + 65536, :dim] = block
            col = -(half_norm2[a:a + 65536] - self.centre)
            self.low[a:a + 65536, dim] = torch.from_numpy(col.astype(np.float32))
            low = self.low[a:a + 65536, :dim].float()
            low_norm[a:a + 65536] = low.norm(dim=1).numpy()
            row_err[a:a + 65536] = (block - low).norm(dim=1).numpy()  # r - r' is exact in float32
            col_err[a:a + 65536] = np.abs(self.low[a:a + 65536, dim].double().numpy() - col)
        inflate = 1.0 + 2 * (dim + 1) * FP32_UNIT  # float32 norms over D terms are within D u of exact
        max_h = float(half_norm2.max(initial=0.0))
        # Per row (the candidates' own bounds) and the maxima (the bound on all others).
        self.row_norm = np.sqrt(self.norms.astype(np.float64)) * inflate
        self.row_err = row_err.astype(np.float64) * inflate
        self.max_row_norm = float(self.row_norm.max(initial=0.0))
        self.max_row_err = float(self.row_err.max(initial=0.0))
        self.max_low_norm = float(low_norm.max(initial=0.0)) * inflate
        self.max_col = float(np.abs(self.low[:, dim].double().numpy()).max(initial=0.0)) if n else 0.0
        # ||r||^2 / 2 itself: float32 sum over D terms, rounded to float32, and the column's rounding.
        self.fixed_err = (dim + 2) * FP32_UNIT * max_h * inflate + float(col_err.max(initial=0.0))
        self.fallbacks = 0

    def _screen(self, q: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The ``width`` best screen values per query: values (Q, w), indices (Q, w), and the
        error terms: ``alpha = ||q - q'||``, ``gamma = ||q'||`` (Q,), the rest (Q,)."""
        import torch

        n, dim = len(self), self.dim
        qt = torch.zeros((len(q), self.width), dtype=torch.bfloat16)
        qt[:, :dim] = torch.from_numpy(np.ascontiguousarray(q))
        qt[:, dim] = 1.0
        step = max(width, SCREEN_BLOCK_ELEMENTS // len(q))
        best: tuple | None = None
        for a in range(0, n, step):
            best = _keep_best(qt @ self.low[a:a + step].T, a, width, best)
        v, i = best
        qlow = qt[:, :dim].double().numpy()
        alpha = np.linalg.norm(q.astype(np.float64) - qlow, axis=1)  # ||q - q'||
        gamma = np.linalg.norm(qlow, axis=1)                         # ||q'||
        rest = (1.01 * (dim + 1) * FP32_UNIT * (gamma * self.max_low_norm + self.max_col)  # float32 sums
                + self.fixed_err)
        return v.double().numpy(), i.numpy().astype(np.int64), alpha, gamma, rest

    def _block_candidates(self, q: np.ndarray, m: int) -> np.ndarray:
        n = len(self)
        width = min(n, self.SCREEN_FACTOR * m)
        if width >= n:
            return super()._block_candidates(q, m)
        if len(q) < self.MIN_BATCH:
            # bfloat16 products only pay in batches (a matrix-vector product runs at the float32
            # memory floor already, and torch's bfloat16 one is slower): float32 then.
            return super()._block_candidates(q, m)
        s, idx, alpha, gamma, rest = self._screen(q, width)
        # |q.r - q'.r'| <= ||q - q'|| ||r|| + ||q'|| ||r - r'|| (the inputs' rounding), per row here
        err = (2 * BF16_UNIT * np.abs(s) + alpha[:, None] * self.row_norm[idx] + gamma[:, None] * self.row_err[idx]
               + rest[:, None])
        lower, upper = s - err, s + err
        t_low = -np.partition(-lower, m - 1, axis=1)[:, m - 1]  # <= the m-th best true score
        s_last = s.min(axis=1)                                   # every reference left out is below
        outside = (s_last + 2 * BF16_UNIT * np.abs(s_last) + alpha * self.max_row_norm + gamma * self.max_row_err
                   + rest)
        sure = outside < t_low
        keep = (upper >= t_low[:, None]) & sure[:, None]
        widest = max(m, int(keep.sum(axis=1).max(initial=0)))
        # The kept candidates first, -1 after them (their order does not matter to rerank).
        order = np.argsort(~keep, axis=1, kind="stable")[:, :widest]
        out = np.where(np.take_along_axis(keep, order, axis=1), np.take_along_axis(idx, order, axis=1), -1)
        if not sure.all():
            self.fallbacks += int((~sure).sum())
            out[~sure, :m] = super()._block_candidates(q[~sure], m)
        return out


def _keep_best(scores: "Any", offset: int, width: int, best: tuple | None) -> tuple:
    """Merge a (Q, n) block of scores (columns ``offset``..) into the running ``width`` best.

    A full top-k costs ~4 ns per score; once ``width`` values are known, only scores above
    the running ``width``-th best can enter, so the rest of the block is a comparison and the
    few survivors are merged (the threshold only rises, so nothing dropped can come back).
    Returns (values (Q, width), indices (Q, width) int64).
    """
    import torch

    if best is None:
        first = min(scores.shape[1], max(8 * width, 16384))
        v, i = torch.topk(scores[:, :first], min(width, first), dim=1, sorted=False)
        best = (v, i + offset)
        scores, offset = scores[:, first:], offset + first
    v, i = best
    if scores.shape[1] == 0:
        return best
    if v.shape[1] < width:  # fewer than width so far: a plain top-k of everything
        allv = torch.cat([v, scores], 1)
        alli = torch.cat([i, torch.arange(offset, offset + scores.shape[1]).expand(len(v), -1)], 1)
        v, pos = torch.topk(allv, min(width, allv.shape[1]), dim=1, sorted=False)
        return v, torch.gather(alli, 1, pos)
    thr = v.min(dim=1).values[:, None]
    if scores.dtype == torch.bfloat16 and bool((thr > 0).all()):
        # Positive bfloat16 values order like their bit patterns read as int16, and every
        # negative one reads as a negative int16: one integer comparison, 2x faster.
        above = scores.view(torch.int16) > thr.view(torch.int16)
    else:
        above = scores > thr
    rows, cols = above.nonzero(as_tuple=True)
    if len(rows) == 0:
        return best
    counts = torch.bincount(rows, minlength=len(v))
    pos = torch.arange(len(rows)) - (torch.cumsum(counts, 0) - counts)[rows]  # rank within its row
    extra_v = torch.full((len(v), int(counts.max())), float("-inf"), dtype=scores.dtype)
    extra_i = torch.full(extra_v.shape, -1, dtype=torch.int64)
    extra_v[rows, pos] = scores[rows, cols]
    extra_i[rows, pos] = cols + offset
    allv, alli = torch.cat([v, extra_v], 1), torch.cat([i, extra_i], 1)
    v, pos = torch.topk(allv, width, dim=1, sorted=False)
    return v, torch.gather(alli, 1, pos)


def _check_bf16_accumulation(dim: int) -> None:
    """Fail loudly if bfloat16 products here do not accumulate in float32 (the bound's premise)."""
    import torch

    rng = np.random.default_rng(0)
    a = rng.standard_normal((4, max(dim, 1))).astype(np.float32)
    b = rng.standard_normal((300, max(dim, 1))).astype(np.float32)
    at, bt = torch.from_numpy(a).to(torch.bfloat16), torch.from_numpy(b).to(torch.bfloat16)
    exact = at.double() @ bt.double().T
    for got in ((at @ bt.T).double(), (bt @ at[0]).double()[None, :]):
        ref = exact[: got.shape[0]]
        allowed = 2 * BF16_UNIT * ref.abs() + 1.01 * dim * FP32_UNIT * (at.double().norm(dim=1)[: got.shape[0], None] * bt.double().norm(dim=1)[None, :])
        if bool(((got - ref).abs() > allowed).any()):
            raise ValueError("this torch build's bfloat16 matrix product loses more than float32 accumulation; use index 'brute'")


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
    "brute-bf16": BruteBF16Index,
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
