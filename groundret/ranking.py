"""Ranking helpers that retrieval and training share: from ranked vectors to ranked references."""
from __future__ import annotations

import numpy as np


def first_distinct(owner: np.ndarray, idx: np.ndarray, dist: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Ranked vectors (Q, m) -> the first k distinct owners per query and their distances.

    ``m >= V k`` guarantees k distinct owners when every reference has V vectors.
    """
    out_i = np.empty((len(idx), k), np.int64)
    out_d = np.empty((len(idx), k), np.float64)
    for q in range(len(idx)):
        refs = owner[idx[q]]
        _, first = np.unique(refs, return_index=True)
        keep = np.sort(first)[:k]
        if len(keep) < k:
            raise ValueError(f"query {q}: only {len(keep)} distinct references among {idx.shape[1]} candidates")
        out_i[q] = refs[keep]
        out_d[q] = dist[q, keep]
    return out_i, out_d
