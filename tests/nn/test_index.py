"""Index back-ends: exact ones agree (kd-tree = brute force = faiss flat), ties by index."""
from __future__ import annotations

import numpy as np
import pytest

from groundret.nn.index import EXACT_INDEXES, INDEXES, build_index, recall_against


def _literal(refs, queries, k):
    out_d, out_i = [], []
    for q in queries.astype(np.float64):
        d = np.sqrt(((refs.astype(np.float64) - q) ** 2).sum(1))
        order = sorted(range(len(refs)), key=lambda j: (d[j], j))[:k]
        out_i.append(order)
        out_d.append(d[order])
    return np.array(out_d), np.array(out_i)


@pytest.mark.parametrize("dim", [3, 64])
def test_exact_indexes_agree_with_a_literal_search(dim):
    rng = np.random.default_rng(dim)
    refs = rng.normal(size=(500, dim)).astype(np.float32)
    queries = rng.normal(size=(40, dim)).astype(np.float32)
    exp_d, exp_i = _literal(refs, queries, 25)
    for kind in EXACT_INDEXES:
        dist, idx = build_index(kind, refs).search(queries, 25)
        assert idx.dtype == np.int64 and idx.shape == (40, 25)
        assert np.array_equal(idx, exp_i), kind
        assert np.allclose(dist, exp_d, rtol=1e-9), kind
        assert np.all(np.diff(dist, axis=1) >= 0)


def test_ties_are_broken_by_reference_index():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(50, 8)).astype(np.float32)
    refs = np.concatenate([base, base, base])  # every vector three times
    queries = base[:10] + 0.01
    results = {kind: build_index(kind, refs).search(queries, 4) for kind in EXACT_INDEXES}
    for kind, (dist, idx) in results.items():
        # The nearest vector comes three times: indices j, j+50, j+100 in that order.
        assert np.array_equal(idx[:, :3], np.stack([np.arange(10), np.arange(10) + 50, np.arange(10) + 100], 1)), kind
        assert np.array_equal(idx, results["brute"][1])


def test_k_larger_than_the_map_and_empty_queries():
    refs = np.random.default_rng(1).normal(size=(5, 4)).astype(np.float32)
    for kind in INDEXES:
        index = build_index(kind, refs)
        dist, idx = index.search(refs[:2], 10)
        assert idx.shape == (2, 5) and sorted(idx[0].tolist()) == list(range(5))
        assert idx[0, 0] == 0 and dist[0, 0] == 0.0
        d0, i0 = index.search(np.zeros((0, 4), np.float32), 3)
        assert d0.shape == (0, 3) and i0.shape == (0, 3)


def test_hnsw_recall_against_exact():
    rng = np.random.default_rng(2)
    refs = rng.normal(size=(3000, 32)).astype(np.float32)
    queries = rng.normal(size=(50, 32)).astype(np.float32)
    _, exact = build_index("brute", refs).search(queries, 20)
    _, approx = build_index("faiss-hnsw", refs).search(queries, 20)
    assert recall_against(approx, exact) >= 0.95
    assert recall_against(exact, exact) == 1.0
    assert recall_against(exact[:, ::-1][:, :10], exact[:, :10]) < 1.0  # not trivially 1


def test_unknown_index_and_bad_query_shape():
    with pytest.raises(ValueError, match="unknown index"):
        build_index("annoy", np.zeros((3, 2)))
    with pytest.raises(ValueError):
        build_index("brute", np.zeros((3, 2))).search(np.zeros((1, 3)), 1)


@pytest.mark.parametrize("kind", ["brute", "brute-bf16"])
def test_brute_force_is_exact_far_from_the_origin(kind):
    """Untrained embeddings share a large offset; float32 ||r||^2 - 2 q.r would cancel."""
    rng = np.random.default_rng(5)
    refs = (rng.normal(size=(3000, 64)) * 0.01 + 10.0).astype(np.float32)
    queries = (rng.normal(size=(20, 64)) * 0.01 + 10.0).astype(np.float32)
    exact = np.argsort(((refs[None].astype(np.float64) - queries[:, None]) ** 2).sum(-1), axis=1, kind="stable")[:, :50]
    _, idx = build_index(kind, refs).search(queries, 50)
    assert np.array_equal(np.sort(idx, axis=1), np.sort(exact, axis=1))


def _unit(rng, n, dim):
    x = rng.normal(size=(n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_bf16_screen_proves_its_candidates_on_random_unit_vectors():
    """The bfloat16 screen is the fast path: few exact distances on random unit vectors, yet the
    literal answer, for batches and for single queries."""
    rng = np.random.default_rng(7)
    refs, queries = _unit(rng, 6000, 96), _unit(rng, 30, 96)
    exp_d, exp_i = _literal(refs, queries, 40)
    index = build_index("brute-bf16", refs)
    for batch in (queries, queries[:1]):
        dist, idx = index.search(batch, 40)
        assert np.array_equal(idx, exp_i[:len(batch)])
        assert np.allclose(dist, exp_d[:len(batch)], rtol=1e-9)
    # The proof keeps few candidates beyond the k + margin needed (the bound is tight enough):
    # the batch's exact distances, per query, against the 6,000 references of a plain search.
    before = index.screen.candidates
    index._candidates(queries, 48)
    assert (index.screen.candidates - before) / len(queries) < 4 * 48


def test_bf16_near_ties_become_candidates_and_stay_exact():
    """References bfloat16 cannot tell apart (q.r within 1e-5 of one value for all of them):
    the bound cannot tell which are nearest, so every one gets its exact distance, and the
    answer is the literal one."""
    rng = np.random.default_rng(8)
    u = _unit(rng, 1, 64)[0]
    side = _unit(rng, 2000, 64)
    side -= np.outer(side @ u, u)  # orthogonal to u, then unit
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    a = 0.2 + rng.normal(size=(2000, 1)) * 1e-5
    refs = (a * u + np.sqrt(1 - a**2) * side).astype(np.float32)
    queries = np.repeat(u[None], index_batch := 20, axis=0).astype(np.float32)
    index = build_index("brute-bf16", refs)
    assert index_batch >= index.MIN_BATCH  # the bfloat16 screen runs (smaller batches: float32)
    _, idx = index.search(queries, 10)
    assert index.screen.candidates == index_batch * len(refs)
    assert np.array_equal(idx, _literal(refs, queries, 10)[1])
