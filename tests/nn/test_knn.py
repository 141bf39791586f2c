"""The bfloat16 screen returns the exact float64 k nearest neighbours (against a literal loop)."""
from __future__ import annotations

import numpy as np
import pytest

from groundret.nn.knn import BF16Screen, TorchSearch, exact_l2_neighbours


def literal_knn(query: np.ndarray, data: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """One query at a time, every row, float64, sorted by (distance, index)."""
    dist = np.zeros((len(query), k))
    idx = np.zeros((len(query), k), np.int64)
    for i, q in enumerate(query.astype(np.float64)):
        d = [float(np.sqrt(np.sum((row.astype(np.float64) - q) ** 2))) for row in data]
        order = sorted(range(len(data)), key=lambda j: (d[j], j))[:k]
        idx[i] = order
        dist[i] = [d[j] for j in order]
    return dist, idx


def assert_exact_knn(query: np.ndarray, data: np.ndarray, dist: np.ndarray, idx: np.ndarray, k: int) -> None:
    """The k smallest distances, each index a row at that distance (rows tied at the k-th
    distance may be any of the tied ones)."""
    ref_d, _ = literal_knn(query, data, k)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-12, atol=1e-12)
    own = np.sqrt(((data[idx].astype(np.float64) - query[:, None, :].astype(np.float64)) ** 2).sum(-1))
    np.testing.assert_allclose(own, dist, rtol=1e-12, atol=1e-12)
    assert all(len(set(row)) == k for row in idx.tolist())


def sift_like(rng: np.random.Generator, n: int, dim: int = 128) -> np.ndarray:
    """Whole-number descriptors of norm ~512, as OpenCV's SIFT gives."""
    x = rng.gamma(0.6, 1.0, (n, dim))
    x = np.minimum(x / np.linalg.norm(x, axis=1, keepdims=True), 0.2)
    x = x / np.linalg.norm(x, axis=1, keepdims=True) * 512
    return np.round(x).astype(np.float32)


@pytest.mark.parametrize("kind", ["sift", "float"])
def test_screen_equals_literal_loop(kind: str) -> None:
    rng = np.random.default_rng(1)
    if kind == "sift":
        data = sift_like(rng, 1500)
        # queries near some rows (true neighbours), and a few exact duplicates of rows
        query = np.round(data[rng.integers(0, 1500, 40)] + rng.normal(0, 3, (40, 128))).astype(np.float32)
        query[:3] = data[:3]
    else:
        data = rng.standard_normal((1500, 48)).astype(np.float32)
        query = (data[rng.integers(0, 1500, 40)] + 0.1 * rng.standard_normal((40, 48))).astype(np.float32)
    screen = BF16Screen(data)
    k = 8
    dist, idx = screen.knn(query, k)
    ref_d, ref_i = literal_knn(query, data, k)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-12, atol=1e-12)
    # a subset of rows: indices count into the subset
    rows = np.sort(rng.choice(1500, 700, replace=False))[::-1].copy()
    dist, idx = screen.knn(query, k, rows)
    ref_d, ref_i = literal_knn(query, data[rows], k)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["sift", "float"])
def test_many_blocks_equal_literal_loop(kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Score blocks of 256 rows: each block's threshold comes from the group minima and the
    exact k-th distance of the blocks before it; the answer is still the literal one."""
    import groundret.nn.knn as search

    monkeypatch.setattr(search, "BLOCK_ELEMENTS", 40 * 256)
    rng = np.random.default_rng(6)
    if kind == "sift":
        data = sift_like(rng, 1500)
        query = np.round(data[rng.integers(0, 1500, 40)] + rng.normal(0, 3, (40, 128))).astype(np.float32)
    else:
        data = rng.standard_normal((1500, 48)).astype(np.float32)
        query = (data[rng.integers(0, 1500, 40)] + 0.1 * rng.standard_normal((40, 48))).astype(np.float32)
    screen = BF16Screen(data)
    dist, idx = screen.knn(query, 8)
    ref_d, ref_i = literal_knn(query, data, 8)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-12, atol=1e-12)
    assert screen.candidates < 40 * 1500 / 10  # the thresholds prune: few rows are re-ranked


def test_near_ties_widen_the_candidates_and_stay_exact() -> None:
    """Many rows at almost the same distance: the bound cannot tell them apart, so they are all
    candidates, and the answer is still the literal one."""
    rng = np.random.default_rng(2)
    base = sift_like(rng, 1)[0]
    data = np.repeat(base[None], 400, axis=0) + rng.integers(-2, 3, (400, 128))  # all ~20 from base
    data = np.concatenate([data, sift_like(rng, 400)]).astype(np.float32)
    query = base[None].copy()
    screen = BF16Screen(data)
    dist, idx = screen.knn(query, 8)
    assert_exact_knn(query, data, dist, idx, 8)
    assert screen.candidates > 3 * 8  # far more than the 8 asked for: the near-tied rows


def test_identical_rows_tie_by_index() -> None:
    """A map of one row repeated (a blank floor): every row ties, all are candidates, and the
    first k indices win, in the subset's numbering too."""
    rng = np.random.default_rng(5)
    row = sift_like(rng, 1)
    data = np.concatenate([sift_like(rng, 300), np.repeat(row, 2000, axis=0)])
    screen = BF16Screen(data)
    dist, idx = screen.knn(row, 8)
    np.testing.assert_array_equal(idx[0], 300 + np.arange(8))
    np.testing.assert_array_equal(dist[0], 0.0)
    assert screen.candidates >= 2000
    rows = np.arange(len(data))[::-1].copy()
    dist, idx = screen.knn(row, 8, rows)
    np.testing.assert_array_equal(idx[0], np.arange(8))


@pytest.mark.parametrize("kind", ["bf16-screen", "torch"])
def test_empty_input_gives_empty_output(kind: str) -> None:

    search = (BF16Screen if kind == "bf16-screen" else TorchSearch)(sift_like(np.random.default_rng(3), 100))
    d, i = search.knn(np.zeros((0, 128), np.float32), 8)
    assert d.shape == (0, 0) and i.shape == (0, 0)
    d, i = search.knn(np.zeros((5, 128), np.float32), 8, rows=np.zeros(0, np.int64))
    assert d.shape == (5, 0) and i.shape == (5, 0)


def test_float32_rerank_of_whole_numbers_equals_float64() -> None:
    rng = np.random.default_rng(4)
    data = sift_like(rng, 300)
    query = sift_like(rng, 20)
    # the widest differences SIFT allows (0 against 255 in every dimension: 128 x 255^2 < 2^24)
    data[0], query[0] = 255.0, 0.0
    idx = rng.integers(-1, 300, (20, 12))
    idx[0, 0] = 0
    d64, i64 = exact_l2_neighbours(query, data, idx)
    d32, i32 = exact_l2_neighbours(query, data, idx, data_integer_range=(float(data.min()), float(data.max())))
    np.testing.assert_array_equal(i64, i32)
    np.testing.assert_array_equal(d64, d32)


def _data_and_queries(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    if kind == "sift":
        data = sift_like(rng, 1500)
        query = np.round(data[rng.integers(0, 1500, 40)] + rng.normal(0, 3, (40, 128))).astype(np.float32)
        query[:3] = data[:3]  # exact duplicates of rows
    else:
        data = rng.standard_normal((1500, 48)).astype(np.float32)
        query = (data[rng.integers(0, 1500, 40)] + 0.1 * rng.standard_normal((40, 48))).astype(np.float32)
    return data, query


@pytest.mark.parametrize("kind", ["sift", "float"])
@pytest.mark.parametrize("block_elements", [None, 40 * 256])
def test_torch_search_equals_literal_loop(kind: str, block_elements: int | None, monkeypatch: pytest.MonkeyPatch) -> None:
    """The torch back end: in one score block and in many (each block's k best, then the k best
    of those), over all rows and over a subset, twice in a row (kept buffers), the literal k
    nearest with their exact distances."""
    import groundret.nn.knn as knn

    if block_elements is not None:
        monkeypatch.setattr(knn, "BLOCK_ELEMENTS", block_elements)
    rng = np.random.default_rng(7)
    data, query = _data_and_queries(kind, rng)
    search = knn.TorchSearch(data)
    ref_d, ref_i = literal_knn(query, data, 8)
    for _ in range(2):
        dist, idx = search.knn(query, 8)
        np.testing.assert_array_equal(idx, ref_i)
        np.testing.assert_allclose(dist, ref_d, rtol=1e-12, atol=1e-12)
    rows = np.sort(rng.choice(1500, 700, replace=False))[::-1].copy()
    sub_d, sub_i = literal_knn(query, data[rows], 8)
    for _ in range(2):
        dist, idx = search.knn(query, 8, rows)
        np.testing.assert_array_equal(idx, sub_i)
        np.testing.assert_allclose(dist, sub_d, rtol=1e-12, atol=1e-12)
    # fewer rows than neighbours asked for: all of them, sorted
    dist, idx = search.knn(query[:2], 8, rows[:5])
    assert idx.shape == (2, 5)
    np.testing.assert_array_equal(idx, literal_knn(query[:2], data[rows[:5]], 5)[1])
