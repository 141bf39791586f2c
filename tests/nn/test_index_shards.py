"""Sharded search: the merged top-k of exact shards is the global exact top-k; IVF index."""
from __future__ import annotations

import numpy as np
import pytest

from groundret.nn.index import build_index, recall_against
from groundret.nn.index_shards import ShardedIndex, build_sharded, merge_topk


from test_index import _literal  # noqa: E402  (the slow, literal reference search)


def _data(n=700, dim=24, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n, dim)).astype(np.float32)
    # Duplicates that land in different shards: ties must still go to the smaller global index.
    base[n - 50:] = base[:50]
    queries = np.concatenate([base[:10] + 0.001, rng.normal(size=(20, dim)).astype(np.float32)])
    return base, queries


@pytest.mark.parametrize("kind", ["brute", "brute-bf16", "faiss", "kdtree"])
@pytest.mark.parametrize("shards", [1, 3, 7])
def test_sharded_top_k_equals_global_exact_top_k(kind, shards):
    refs, queries = _data()
    exp_d, exp_i = build_index("brute", refs).search(queries, 40)
    dist, idx = build_sharded(kind, refs, shards).search(queries, 40)
    assert np.array_equal(idx, exp_i)
    assert np.array_equal(dist, exp_d)  # bitwise: the same float64 re-rank in every shard
    lit_d, lit_i = _literal(refs, queries, 40)
    assert np.array_equal(idx, lit_i) and np.allclose(dist, lit_d, rtol=1e-9)
    # The duplicated vectors: nearest is j, then its copy j + 650 (another shard), in that order.
    assert np.array_equal(idx[:10, :2], np.stack([np.arange(10), np.arange(10) + 650], 1))


def test_uneven_shards_smaller_than_k_and_memory_mapped(tmp_path):
    refs, queries = _data(n=120)
    path = tmp_path / "refs.npy"
    np.save(path, refs)
    mapped = np.load(path, mmap_mode="r")
    index = ShardedIndex([build_index("brute", mapped[a:b]) for a, b in [(0, 5), (5, 90), (90, 100), (100, 120)]])
    assert len(index) == 120 and index.exact
    exp = build_index("brute", refs).search(queries, 30)
    got = index.search(queries, 30)
    assert np.array_equal(got[1], exp[1]) and np.array_equal(got[0], exp[0])
    d_all, i_all = index.search(queries[:2], 500)  # k past the map: every reference once
    assert i_all.shape == (2, 120) and sorted(i_all[0].tolist()) == list(range(120))


def test_merge_topk_orders_by_distance_then_global_index_and_drops_missing():
    parts = [(np.array([[1.0, 2.0, np.inf]]), np.array([[2, 0, -1]])),
             (np.array([[1.0, 1.5]]), np.array([[0, 1]]))]
    dist, idx = merge_topk(parts, [0, 10], 4)
    assert idx.tolist() == [[2, 10, 11, 0]] and dist.tolist() == [[1.0, 1.0, 1.5, 2.0]]
    with pytest.raises(ValueError):
        merge_topk([], [], 3)


def test_sharded_approximate_is_flagged_and_ivf_with_every_cell_is_exact():
    rng = np.random.default_rng(3)
    refs = rng.normal(size=(4000, 16)).astype(np.float32)
    queries = rng.normal(size=(40, 16)).astype(np.float32)
    _, exact = build_index("brute", refs).search(queries, 20)
    ivf = build_index("faiss-ivf", refs, nlist=64, nprobe=1)
    assert not ivf.exact and not build_sharded("faiss-ivf", refs, 2).exact
    low = recall_against(ivf.search(queries, 20)[1], exact)
    ivf.nprobe = 64  # every cell scanned: the exact candidates, then the exact re-rank
    assert np.array_equal(ivf.search(queries, 20)[1], exact)
    ivf.nprobe = 16
    mid = recall_against(ivf.search(queries, 20)[1], exact)
    assert low < mid <= 1.0 and mid >= 0.8
