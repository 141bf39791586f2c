"""Sharded search for maps past one machine: ``ShardedIndex`` holds several indexes over
consecutive slices of the references (each may live elsewhere: only ``search`` results cross
the boundary) and merges their top-k by the same (distance, index) order, so over exact shards
it returns exactly the global top-k (``merge_topk``)."""
from __future__ import annotations

import numpy as np

from groundret.nn.index import build_index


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
