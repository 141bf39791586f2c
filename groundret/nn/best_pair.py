"""Best-pair search: images as R vectors each, references ranked by their best pair.

A query's distance to a reference is the smallest L2 distance over the R' x R pairs of their
vectors. ``best_pair_search`` finds the k nearest references exactly, in bounded memory, over
float32 arrays, float16 values or product-quantiser codes (``compact.CodedVectors``, decoded a
block at a time). ``rank_by_best_pair`` turns per-vector neighbour lists of any flat index over
the N x R rows into the same answer: a reference whose best pair is missing from its query
vector's list is beaten by ``k * R`` rows of at least k other references (tested against a
literal loop over every pair). ``RegionSearch`` picks one of the two by the index's kind.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from groundret.models.compact import DecodedOnRead
from groundret.nn.index import EXACT_INDEXES, build_stored_index
from groundret.nn.index_base import RERANK_MARGIN
from groundret.ranking import first_distinct

# best_pair_search's bounds: float32 elements of one (query vectors, reference vectors) distance
# block, and of one block of references read (decoded) at a time; queries scored together
PAIR_BLOCK_ELEMENTS = 1 << 23
REFERENCE_BLOCK_ELEMENTS = 1 << 22
QUERY_CHUNK = 16
# product-quantised references are decoded once where all of them fit in this many bytes (the
# demo map: 14 MB), else read a block at a time (the 41,209-reference warehouse floor: 2.6 GB)
DECODED_BUDGET = 1 << 28


def rank_by_best_pair(dist: np.ndarray, idx: np.ndarray, owner: np.ndarray, regions: int,
                      k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-vector neighbour lists -> the k best references per query by their best pair.

    Args:
        dist, idx: (Q * R, m) distances and rows of each query vector's m nearest reference
            vectors, a query's R vectors consecutive.
        owner: (rows,) the reference of each row.
        regions: R.
    Returns:
        (Q, k) reference indices and (Q, k) distances, best first (ties: the earlier query
        vector, then the earlier list position).
    """
    q = len(dist) // regions
    if q == 0:
        return np.zeros((0, k), np.int64), np.zeros((0, k), np.float64)
    dist = np.asarray(dist).reshape(q, -1)
    idx = np.asarray(idx).reshape(q, -1)
    order = np.argsort(dist, axis=1, kind="stable")
    refs_i, refs_d = first_distinct(owner, np.take_along_axis(idx, order, 1), np.take_along_axis(dist, order, 1), k)
    return refs_i, refs_d


def _refs_per_read(regions: int, dim: int) -> int:
    """References read (decoded) at a time: REFERENCE_BLOCK_ELEMENTS float32 numbers at most."""
    return max(1, REFERENCE_BLOCK_ELEMENTS // (regions * dim))


def reference_mean(refs: Any) -> np.ndarray:
    """(D,) float32 mean of all (N, R, D) reference vectors, read a block at a time (as
    ``best_pair_search`` reads them); zeros for an empty map."""
    n, r, dim = refs.shape
    per_read = _refs_per_read(r, dim)
    total = np.zeros(dim, np.float64)
    for a in range(0, n, per_read):
        total += np.asarray(refs[a:a + per_read], np.float32).reshape(-1, dim).sum(axis=0, dtype=np.float64)
    return (total / max(1, n * r)).astype(np.float32)


def best_pair_search(refs: Any, queries: np.ndarray, k: int,
                     mean: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The k references nearest each query by their best pair of vectors, exactly.

    Args:
        refs: (N, R, D) the references' vectors: an array (float32, or float16 values: exact over
            them) or anything indexed like one, as ``compact.CodedVectors`` (product-quantiser
            codes decoded on reading).
        queries: (Q, R', D) the queries' vectors.
        mean: ``reference_mean(refs)`` where the caller keeps it (a search of several batches
            of queries over one map), else computed here.
    Returns:
        (Q, k') reference indices and (Q, k') float64 best-pair L2 distances, best first, ties to
        the lower index; k' = min(k, N).

    ``QUERY_CHUNK`` queries at a time are multiplied in float32 with blocks of whole references
    (read from ``refs`` a block at a time and centred on the references' mean, as ``BruteIndex``),
    which gives every reference's best pair approximately; the k + ``RERANK_MARGIN`` best by it
    are recomputed in float64 over all their pairs. Besides ``refs`` the search holds one block
    of references and one (chunk, N) row of approximations: bounded memory over stored codes.
    """
    n, r, dim = refs.shape
    k = min(int(k), n)
    q_count = len(queries)
    if q_count == 0 or k <= 0:
        return np.zeros((q_count, max(k, 0)), np.int64), np.zeros((q_count, max(k, 0)))
    per_read = _refs_per_read(r, dim)
    mean = reference_mean(refs) if mean is None else mean
    keep = min(n, k + RERANK_MARGIN)
    chunk = min(q_count, QUERY_CHUNK)
    per_block = max(1, min(per_read, PAIR_BLOCK_ELEMENTS // (chunk * queries.shape[1] * r)))
    out_i, out_d = np.empty((q_count, k), np.int64), np.empty((q_count, k))
    for qa in range(0, q_count, chunk):
        qv = np.asarray(queries[qa:qa + chunk], np.float32) - mean        # (c, R', D)
        c, rq = qv.shape[:2]
        qv = qv.reshape(c * rq, dim)
        q_norms = np.einsum("rd,rd->r", qv, qv)[:, None]
        approx = np.empty((c, n), np.float32)
        for a in range(0, n, per_block):
            block = np.asarray(refs[a:a + per_block], np.float32).reshape(-1, dim) - mean
            d = qv @ block.T                                              # (c R', (b - a) R)
            d *= -2.0
            d += np.einsum("rd,rd->r", block, block)[None, :]
            d += q_norms
            approx[:, a:a + len(block) // r] = d.reshape(c, rq, -1, r).min(axis=(1, 3))
        for j in range(c):
            cand = np.arange(n) if keep == n else np.sort(np.argpartition(approx[j], keep - 1)[:keep])
            exact_q = np.asarray(queries[qa + j], np.float64)              # (R', D)
            rows = np.asarray(refs[cand], np.float64).reshape(len(cand) * r, dim)
            sq = (exact_q * exact_q).sum(1)[:, None] + (rows * rows).sum(1)[None, :] - 2.0 * (exact_q @ rows.T)
            best = np.sqrt(np.maximum(sq.reshape(len(exact_q), len(cand), r).min(axis=(0, 2)), 0.0))
            order = np.lexsort((cand, best))[:k]
            out_i[qa + j], out_d[qa + j] = cand[order], best[order]
    return out_i, out_d


class RegionSearch:
    """The best-pair search over references' region vectors, for batch and one-image retrieval.

    ``refs`` (N, R, D), an array or rows decoded on reading (``CodedVectors``, a map's
    ``whitening.WhitenedRows``: decoded here if they fit ``DECODED_BUDGET``, else kept as they are); ``storage`` the vectors' stored precision ("float16": exact over those
    values). An exact index name gets ``best_pair_search``; an approximate one is built over the
    N x R rows and ranked by ``rank_by_best_pair``.
    """

    def __init__(self, refs: Any, index_name: str, storage: str = "float32") -> None:
        self.n, self.regions, dim = refs.shape
        self.index, self.mean = None, None
        if isinstance(refs, DecodedOnRead) and refs.decoded_bytes <= DECODED_BUDGET:  # codes, or rows whitened on reading
            refs = refs[:]
        if index_name in EXACT_INDEXES:
            self.refs = refs.astype(np.float16) if storage == "float16" else refs
        else:
            rows = np.asarray(refs[:], np.float32).reshape(-1, dim)
            self.index = build_stored_index(index_name, np.ascontiguousarray(rows), storage)
            self.owner = np.repeat(np.arange(self.n, dtype=np.int64), self.regions)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, R, D) query vectors -> (Q, k) reference indices and (Q, k) distances, best first."""
        if self.index is None:
            if self.mean is None:  # once per map, not once per batch of queries
                self.mean = reference_mean(self.refs)
            return best_pair_search(self.refs, queries, k, self.mean)
        dist, idx = self.index.search(queries.reshape(-1, queries.shape[-1]), min(self.n * self.regions, k * self.regions))
        return rank_by_best_pair(dist, idx, self.owner, self.regions, k)
