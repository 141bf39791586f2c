"""The "torch" nearest-neighbour back end: float32 products and top-k selections in torch.

Made once per texture over the map's descriptors (their float32 rows and squared norms kept),
it searches all of them or a subset (a top-k's references: gathered into a kept buffer, so a
query pays neither a copy into a fresh array nor the norms again):

1. ``||q - r||^2 = ||q||^2 - 2 q.r + ||r||^2`` ranks the rows, as a BLAS search ranks them,
   for blocks of at most ``BLOCK_ELEMENTS`` (query x row) values, so a map of millions of rows
   costs time, not memory; each block's k smallest, then the k smallest of those;
2. the k found get their exact distances (float32 sums for OpenCV's whole-number SIFT, exact
   for them; float64 otherwise), each query's sorted by (distance, index), as faiss flat's
   are in ``Matcher``.

Score blocks and gathered rows go into buffers kept from search to search: a fresh block of a
few MB costs page faults every query, which at a top 11's size is as much as the arithmetic.
"""
from __future__ import annotations

import numpy as np

from groundret.nn.descriptor_search import (MapRows, _float32_exact, kept_workspace, pair_distances,
                                                      whole_number_distances)

# Score blocks of at most this many (query x row) float32 values (64 MB).
BLOCK_ELEMENTS = 1 << 24


class TorchSearch(MapRows):
    """k nearest rows by a float32 product and top-k, re-ranked by exact distances.

    Args:
        descriptors: (N, D) float rows of the map (kept by reference where already float32).
    """

    def __init__(self, descriptors: np.ndarray) -> None:
        super().__init__(descriptors)
        self.norms = (self._data_t * self._data_t).sum(dim=1)                 # (N,)

    def knn(self, query: np.ndarray, k: int, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest rows of each query descriptor.

        Args:
            query: (n, D) float. k: neighbours (capped at the rows searched).
            rows: (R,) int64 map rows to search (None: all). Returned indices count into ``rows``.
        Returns:
            dist (n, k) float64 L2 ascending (ties by index), idx (n, k) int64.
        """
        import torch

        n_rows, k, q = self._sized(query, k, rows)
        n = len(q)
        if k == 0 or n == 0:
            return np.zeros((n, 0)), np.zeros((n, 0), np.int64)
        qt = torch.from_numpy(q)
        with kept_workspace(self._kept, self._kept_lock) as work:
            if rows is None:
                sub, norms = self._data_t, self.norms
            else:
                rows = np.asarray(rows, np.int64)
                take = torch.from_numpy(rows)
                sub = torch.index_select(self._data_t, 0, take, out=work.get("subset", (n_rows, self.data.shape[1]),
                                                                                  torch.float32))
                norms = torch.index_select(self.norms, 0, take, out=work.get("norms", (n_rows,), torch.float32))
            step = min(n_rows, max(k, BLOCK_ELEMENTS // n))
            buffer = work.get("scores", (n * step,), torch.float32)
            values, found = [], []
            for start in range(0, n_rows, step):
                block = sub[start:start + step]
                d2 = torch.addmm(norms[None, start:start + step], qt, block.T, beta=1.0, alpha=-2.0,
                                 out=buffer[:n * len(block)].view(n, len(block)))
                v, i = torch.topk(d2, min(k, len(block)), dim=1, largest=False, sorted=False)
                values.append(v)
                found.append(i + start if start else i)
            if len(found) > 1:  # each block's k best, then the k best of those
                v, pick = torch.topk(torch.cat(values, 1), k, dim=1, largest=False, sorted=False)
                idx = torch.gather(torch.cat(found, 1), 1, pick).numpy()
            else:
                idx = found[0].numpy()
            pair_query = np.repeat(np.arange(n), k)
            pos = idx.reshape(-1)
            data_rows = pos if rows is None else rows[pos]
            if _float32_exact(self.integer_range, q):
                dist = whole_number_distances(self._data_t, q, data_rows, pair_query, work)
            else:
                dist = pair_distances(q, pair_query, self.data, data_rows)
        dist = dist.reshape(n, k)
        order = np.lexsort((idx, dist), axis=1)
        return np.take_along_axis(dist, order, axis=1), np.take_along_axis(idx, order, axis=1).astype(np.int64)

