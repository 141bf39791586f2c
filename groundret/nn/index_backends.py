"""Indexes backed by scikit-learn (``kdtree``, exact) and faiss (``faiss`` exact; ``faiss-ivf``
and ``faiss-hnsw`` approximate). Each only proposes candidates; ``Index.search`` re-ranks them."""
from __future__ import annotations

import numpy as np

from groundret.nn.index_base import Index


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
