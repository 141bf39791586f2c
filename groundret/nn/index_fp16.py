"""``brute-fp16``: exact search over a float16 copy of the map (half the memory of ``brute``).

The references are kept as float16 only (R, D): 2 bytes a number. A search converts blocks of
``ROW_BLOCK`` references to float32, scores them against a query block by one matrix product
(``-2 q.r + ||r||^2``, the norms computed once from the float16 values), keeps each block's
best ``k + 8`` and re-ranks the candidates in float64 against the same float16 values
(``index_base.rerank``). So the answer is the exact top-k of the stored float16 vectors; it can
differ from ``brute`` over the float32 originals where two distances are within float16
rounding: measure (``recall_against``), as ``tests/retrieval/test_projection.py`` does.
``exact`` is False for that reason (the exact back-ends agree with each other on float32 input).
The vectors should be centred (a projection's output is): no offset is searched here.
"""
from __future__ import annotations

import numpy as np

from groundret.nn.index_base import QUERY_BLOCK, Index, block_best_m, merge_best_m

ROW_BLOCK = 16384  # references converted to float32 at a time: (16,384 x 4,096) float32 = 256 MiB at most


class BruteF16Index(Index):
    """Exact over the float16 values: (R, D) float16 stored, float32 scoring, float64 re-rank."""

    kind = "brute-fp16"
    exact = False

    def __init__(self, vectors: np.ndarray) -> None:  # noqa: super().__init__ would keep a float32 copy
        vectors = np.ascontiguousarray(np.asarray(vectors, dtype=np.float16))
        if vectors.ndim != 2:
            raise ValueError(f"vectors must be (R, D), got shape {vectors.shape}")
        self.vectors = vectors
        self.norms = np.concatenate([np.einsum("rd,rd->r", b, b) for b in self._blocks()]) if len(vectors) \
            else np.zeros(0, np.float32)

    def _blocks(self):
        rows = max(1, min(ROW_BLOCK, (1 << 26) // max(1, self.vectors.shape[1])))
        for a in range(0, len(self.vectors), rows):
            yield self.vectors[a:a + rows].astype(np.float32)

    def _candidates(self, queries: np.ndarray, m: int) -> np.ndarray:
        """(Q, m) candidate indices, query block by query block (``Index.search`` re-ranks them)."""
        return np.concatenate([self._query_block(queries[a:a + QUERY_BLOCK], m) for a in range(0, len(queries), QUERY_BLOCK)])

    def _query_block(self, q: np.ndarray, m: int) -> np.ndarray:
        """(Q, m) candidate indices of a query block over every reference block."""
        q2 = q * np.float32(-2.0)
        best_d, best_i, a = [], [], 0
        for block in self._blocks():
            d = q2 @ block.T
            d += self.norms[None, a:a + len(block)]
            keep_d, keep_i = block_best_m(d, a, m)
            best_d.append(keep_d)
            best_i.append(keep_i)
            a += len(block)
        return merge_best_m(best_d, best_i, m)
