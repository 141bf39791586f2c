"""Nearest-neighbour indexes over embeddings: k-d tree, exact brute force, faiss.

``build_index(kind, vectors) -> Index``; ``index.search(queries (Q, D), k) -> (dist (Q, k), idx (Q, k))``
with L2 distances (not squared), ascending, ties broken by the smaller reference index.

Exact back-ends (``kdtree``, ``brute``, ``brute-bf16``, ``faiss``) give identical top-k: each
one selects ``k + margin`` candidates its own way, then all re-rank the candidates by the same
float64 distance ``||q - r||`` and the same (distance, index) order. A true top-k member is lost
only if it falls behind ``margin`` other candidates through float32 rounding in the first stage
(``brute-bf16`` proves its bfloat16 screen lost nothing, see ``knn.BF16Screen``).

``brute-fp16`` (``index_fp16``) keeps the map as float16 only: exact over those rounded values
(``build_stored_index`` picks it for a compact model's float16 storage).
``faiss-hnsw`` (HNSW graph) and ``faiss-ivf`` (inverted lists over k-means cells, ``nprobe``
cells scanned per query) are approximate: measure their recall against ``brute`` (see
``recall_against``) before trusting them.

Modules: ``index_base`` (the ``Index`` base class, the re-rank, ``brute`` and ``brute-bf16``),
``knn`` (the exact k nearest rows in torch and the bfloat16 screen, which localization's
descriptor matching uses too), ``index_backends`` (``kdtree`` and the faiss indexes), ``best_pair`` (images
as several vectors each), ``vector_db`` (a map in Milvus, for maps past one process), and this
one, the registry.
"""
from __future__ import annotations

import numpy as np

from groundret.nn.index_backends import FaissFlatIndex, FaissHNSWIndex, FaissIVFIndex, KDTreeIndex
from groundret.nn.index_base import BruteBF16Index, BruteIndex, Index
from groundret.nn.index_fp16 import BruteF16Index

INDEXES: dict[str, type[Index]] = {
    "kdtree": KDTreeIndex,
    "brute": BruteIndex,
    "brute-bf16": BruteBF16Index,
    "faiss": FaissFlatIndex,
    "faiss-hnsw": FaissHNSWIndex,
    "faiss-ivf": FaissIVFIndex,
}
EXACT_INDEXES = tuple(k for k, v in INDEXES.items() if v.exact)
# Indexes over a lower-precision copy of the map (not exact against float32 input, so not in INDEXES)
STORAGE_INDEXES: dict[str, type[Index]] = {"brute-fp16": BruteF16Index}


def build_index(kind: str, vectors: np.ndarray, **options) -> Index:
    """An index of ``vectors`` (R, D) of one of the kinds in ``INDEXES``."""
    if kind in STORAGE_INDEXES:
        return STORAGE_INDEXES[kind](vectors, **options)
    if kind not in INDEXES:
        raise ValueError(f"unknown index {kind!r} (known: {', '.join(INDEXES)})")
    return INDEXES[kind](vectors, **options)


def build_stored_index(kind: str, vectors: np.ndarray, storage: str = "float32") -> Index:
    """An index of reference vectors kept at ``storage`` precision: "float16" keeps float16
    values (``brute`` becomes ``brute-fp16``; another kind gets those values as float32), any
    other storage (float32, product-quantiser reconstructions) the vectors as they are."""
    if storage == "float16":
        vectors = np.asarray(vectors, np.float16)
        if kind == "brute":
            return build_index("brute-fp16", vectors)
        vectors = vectors.astype(np.float32)
    return build_index(kind, vectors)


def recall_against(approx_idx: np.ndarray, exact_idx: np.ndarray) -> float:
    """Fraction of the exact top-k found by an approximate search: (Q, k), (Q, k) -> [0, 1]."""
    if exact_idx.size == 0:
        return 1.0
    hits = sum(len(np.intersect1d(a, e)) for a, e in zip(approx_idx, exact_idx))
    return hits / exact_idx.size
