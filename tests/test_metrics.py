"""R_x@k, failures and the 40 % split: the vectorised code against a literal loop (SPEC section 2)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse

from groundret.metrics import THRESHOLDS, mean_scores, recall_curve, retrieved_overlaps, score_texture


def literal_scores(dense: np.ndarray, retrieved: list[list[int]], k: int) -> dict:
    """The SPEC definitions written as plainly as possible: loops over queries and references."""
    recall = {}
    for x in THRESHOLDS:
        num = den = 0
        for q in range(dense.shape[0]):
            if x == 0:
                good = {r for r in range(dense.shape[1]) if dense[q, r] > 0}
            else:
                good = {r for r in range(dense.shape[1]) if dense[q, r] >= x / 100}
            if not good:
                continue
            top = set(r for r in retrieved[q][:k] if r >= 0)
            num += len(top & good)
            den += min(k, len(good))
        recall[str(x)] = num / den if den else None
    failures = 0
    cb = ab = ca = aa = 0
    for q in range(dense.shape[0]):
        top = set(r for r in retrieved[q][:k] if r >= 0)
        if not any(dense[q, r] > 0 for r in top):
            failures += 1
        below = {r for r in range(dense.shape[1]) if 0 < dense[q, r] < 0.4}
        above = {r for r in range(dense.shape[1]) if dense[q, r] >= 0.4}
        cb += len(top & below)
        ca += len(top & above)
        ab += min(k, len(below))
        aa += min(k, len(above))
    return {"queries": dense.shape[0], "recall": recall, "failures": failures,
            "correct_below_40": cb, "available_below_40": ab, "correct_at_least_40": ca, "available_at_least_40": aa}


def random_case(rng: np.random.Generator, q: int, r: int, k: int, density: float):
    dense = np.where(rng.random((q, r)) < density, rng.random((q, r)), 0.0)
    # Exact threshold values must fall on the inclusive side.
    if q and r:
        dense[0, 0] = 0.4
        dense[-1, -1] = 0.2
    if q > 2:
        dense[1] = 0.0  # a query that overlaps no reference
    retrieved = []
    for _ in range(q):
        n = rng.integers(0, k + 1) if rng.random() < 0.2 else k  # some queries with fewer ranks
        row = list(rng.choice(r, size=min(n, r), replace=False)) if r else []
        if row and rng.random() < 0.2:
            row.append(row[0])  # a duplicate never counts twice
        retrieved.append(row)
    width = max([len(x) for x in retrieved] + [k])
    indices = np.full((q, width), -1, np.int64)
    for i, row in enumerate(retrieved):
        indices[i, : len(row)] = row
    return dense, retrieved, indices


@pytest.mark.parametrize("seed", range(25))
def test_vectorised_equals_literal(seed):
    rng = np.random.default_rng(seed)
    q, r = int(rng.integers(1, 12)), int(rng.integers(1, 15))
    k = int(rng.integers(1, 20))  # often larger than the map
    dense, retrieved, indices = random_case(rng, q, r, k, density=rng.uniform(0.05, 0.6))
    got = score_texture(sparse.csr_matrix(dense), indices, k=k)
    want = literal_scores(dense, retrieved, k)
    assert got.keys() == want.keys()
    for key in want:
        if key == "recall":
            for x, v in want["recall"].items():
                assert (got["recall"][x] is None) == (v is None), (x, got["recall"][x], v)
                if v is not None:
                    assert got["recall"][x] == pytest.approx(v, abs=1e-12)
        else:
            assert got[key] == want[key], key


@pytest.mark.parametrize("seed", range(8))
def test_recall_curve_equals_score_at_each_k(seed):
    rng = np.random.default_rng(100 + seed)
    dense, retrieved, indices = random_case(rng, 9, 13, 10, 0.3)
    ks = np.arange(1, 11)
    curve = recall_curve(sparse.csr_matrix(dense), indices[:, :10], ks)
    for j, k in enumerate(ks):
        want = literal_scores(dense, retrieved, int(k))["recall"]
        for x in THRESHOLDS:
            if want[str(x)] is None:
                assert np.isnan(curve[x][j])
            else:
                assert curve[x][j] == pytest.approx(want[str(x)], abs=1e-12)


def test_hand_case():
    # 2 queries, 4 references. q0 overlaps r0 (0.5) and r1 (0.1); q1 overlaps nothing.
    dense = np.array([[0.5, 0.1, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    indices = np.array([[1, 2], [0, 3]])
    s = score_texture(sparse.csr_matrix(dense), indices, k=2)
    assert s["recall"] == {"0": 0.5, "20": 0.0, "40": 0.0, "60": None, "80": None}
    assert s["failures"] == 1  # q1 has no overlapping reference at all
    assert (s["correct_below_40"], s["available_below_40"]) == (1, 1)
    assert (s["correct_at_least_40"], s["available_at_least_40"]) == (0, 1)


def test_empty_and_padding():
    empty = score_texture(sparse.csr_matrix((0, 5)), np.zeros((0, 3), np.int64), k=3)
    assert empty["queries"] == 0 and empty["failures"] == 0 and empty["recall"]["0"] is None
    o = retrieved_overlaps(sparse.csr_matrix(np.array([[0.3, 0.0]])), np.array([[-1, 0, 0]]))
    assert o.tolist() == [[0.0, 0.3, 0.0]]


def test_mean_is_plain_average_and_failures_total():
    a = {"recall": {"0": 0.2, "20": None}, "failures": 3}
    b = {"recall": {"0": 0.6, "20": 0.5}, "failures": 4}
    m = mean_scores({"a": a, "b": b}, thresholds=(0, 20))
    assert m["recall"]["0"] == pytest.approx(0.4) and m["recall"]["20"] == 0.5 and m["failures"] == 7
