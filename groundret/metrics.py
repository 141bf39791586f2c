"""Retrieval metrics of SPEC section 2, vectorised over queries and ranks.

For one texture, with ``o(q, r)`` the exact footprint overlap and ``top_k(q)`` the first k
retrieved references of query q:

* ``R_x@k = sum_q |top_k(q) ∩ G_x(q)| / sum_q min(k, |G_x(q)|)``, ``G_0(q) = {r: o > 0}``,
  ``G_x(q) = {r: o >= x/100}`` for x > 0. Queries with empty ``G_x(q)`` add nothing; a
  texture where every ``G_x(q)`` is empty has no ``R_x@k`` (None).
* A retrieval failure is a query whose ``top_k(q)`` holds no reference with ``o > 0``
  (so a query that overlaps no reference at all is always a failure).
* The paper's Figures 5/6 split retrievals at 40 % overlap: ``correct_below_40`` counts the
  retrieved references with ``0 < o < 0.4``, ``available_below_40`` is
  ``sum_q min(k, |{r: 0 < o < 0.4}|)``; likewise ``..._at_least_40`` for ``o >= 0.4`` (so
  ``correct_at_least_40 / available_at_least_40 == R_40@k``).

``top_k`` is a set: a reference retrieved twice for one query counts once. Rows of the index
array may be padded with -1 where a query has fewer than k retrievals.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

THRESHOLDS: tuple[int, ...] = (0, 20, 40, 60, 80)
SPLIT = 0.4  # the paper's Figures 5/6 boundary


def _in_band(values: np.ndarray, x: int) -> np.ndarray:
    """Membership of overlap values in G_x (boolean, same shape)."""
    return values > 0 if x == 0 else values >= x / 100.0


def retrieved_overlaps(overlap: sparse.csr_matrix, indices: np.ndarray) -> np.ndarray:
    """Overlap of each retrieved reference with its query.

    Args:
        overlap: (Q, R) CSR of o(q, r) (only o > 0 stored).
        indices: (Q, k) int reference indices, -1 for padding.
    Returns:
        (Q, k) float64; 0 for padding, for non-overlapping references and for every
        repeat of a reference already retrieved earlier for the same query.
    """
    indices = np.asarray(indices, dtype=np.int64)
    indices = indices.reshape(overlap.shape[0], indices.shape[-1] if indices.ndim == 2 else -1)
    q, k = indices.shape
    out = np.zeros((q, k), dtype=np.float64)
    if q == 0 or k == 0 or overlap.nnz == 0:
        return out
    csr = overlap.tocsr(copy=True)
    csr.sum_duplicates()  # also sorts the column indices of each row
    n_ref = csr.shape[1]
    rows = np.repeat(np.arange(csr.shape[0], dtype=np.int64), np.diff(csr.indptr))
    keys = rows * n_ref + csr.indices.astype(np.int64)  # sorted: row-major, columns sorted
    valid = (indices >= 0) & (indices < n_ref)
    wanted = np.arange(q, dtype=np.int64)[:, None] * n_ref + np.where(valid, indices, 0)
    pos = np.searchsorted(keys, wanted)
    pos_c = np.minimum(pos, len(keys) - 1)
    found = valid & (keys[pos_c] == wanted)
    out[found] = csr.data[pos_c[found]]
    # Keep only the first occurrence of each reference in a row.
    order = np.argsort(indices, axis=1, kind="stable")
    sorted_idx = np.take_along_axis(indices, order, axis=1)
    repeat = np.zeros_like(found)
    repeat_sorted = np.zeros((q, k), dtype=bool)
    repeat_sorted[:, 1:] = sorted_idx[:, 1:] == sorted_idx[:, :-1]
    np.put_along_axis(repeat, order, repeat_sorted, axis=1)
    out[repeat] = 0.0
    return out


def _row_counts(overlap: sparse.csr_matrix, member_of) -> np.ndarray:
    """(Q,) number of stored overlaps of each row for which ``member_of(values)`` holds."""
    csr = overlap.tocsr()
    rows = np.repeat(np.arange(csr.shape[0]), np.diff(csr.indptr))
    return np.bincount(rows, weights=member_of(csr.data), minlength=csr.shape[0]).astype(np.int64)


def available_counts(overlap: sparse.csr_matrix, x: int) -> np.ndarray:
    """(Q,) |G_x(q)|."""
    return _row_counts(overlap, lambda v: _in_band(v, x))


def recall_curve(overlap: sparse.csr_matrix, indices: np.ndarray, ks: np.ndarray | list[int],
                 thresholds: tuple[int, ...] = THRESHOLDS) -> dict[int, np.ndarray]:
    """R_x@k' for every k' in ``ks`` (each <= indices.shape[1]).

    Returns:
        {x: (len(ks),) float64}, NaN where the denominator is 0.
    """
    ks = np.asarray(ks, dtype=np.int64)
    hit_o = retrieved_overlaps(overlap, indices)  # (Q, k)
    out = {}
    for x in thresholds:
        hits = np.cumsum(_in_band(hit_o, x), axis=1)  # (Q, k): hits within the first j+1
        n = available_counts(overlap, x)
        num = hits[:, ks - 1].sum(axis=0) if hits.shape[0] and len(ks) else np.zeros(len(ks))
        den = np.minimum(ks[None, :], n[:, None]).sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[x] = np.where(den > 0, num / np.maximum(den, 1), np.nan)
    return out


def score_texture(overlap: sparse.csr_matrix, indices: np.ndarray, k: int | None = None,
                  thresholds: tuple[int, ...] = THRESHOLDS) -> dict:
    """The SPEC report.json entry of one texture.

    Args:
        overlap: (Q, R) CSR overlaps of the queries with the references.
        indices: (Q, k0) retrieved reference indices, best first, -1 padding.
        k: evaluate the first k ranks (default k0).
    Returns:
        {"queries", "recall": {"0": float|None, ...}, "failures", "correct_below_40",
        "available_below_40", "correct_at_least_40", "available_at_least_40"}.
    """
    indices = np.asarray(indices, dtype=np.int64)
    indices = indices.reshape(overlap.shape[0], indices.shape[-1] if indices.ndim == 2 else -1)
    k = indices.shape[1] if k is None else int(k)
    top = indices[:, :k]
    if top.shape[1] < k:  # fewer ranks than k: pad, the SPEC's denominators still use k
        top = np.concatenate([top, np.full((top.shape[0], k - top.shape[1]), -1, np.int64)], axis=1)
    hit_o = retrieved_overlaps(overlap, top)
    recall: dict[str, float | None] = {}
    for x in thresholds:
        num = int(_in_band(hit_o, x).sum())
        den = int(np.minimum(k, available_counts(overlap, x)).sum())
        recall[str(x)] = (num / den) if den > 0 else None
    below = _row_counts(overlap, lambda v: (v > 0) & (v < SPLIT))
    above = _row_counts(overlap, lambda v: v >= SPLIT)
    return {
        "queries": int(top.shape[0]),
        "recall": recall,
        "failures": int(np.sum(~np.any(hit_o > 0, axis=1))) if top.shape[0] else 0,
        "correct_below_40": int(np.sum((hit_o > 0) & (hit_o < SPLIT))),
        "available_below_40": int(np.minimum(k, below).sum()),
        "correct_at_least_40": int(np.sum(hit_o >= SPLIT)),
        "available_at_least_40": int(np.minimum(k, above).sum()),
    }


def mean_scores(per_texture: dict[str, dict], thresholds: tuple[int, ...] = THRESHOLDS) -> dict:
    """The SPEC "mean" entry: plain average of per-texture recalls (textures without a value
    are left out of that threshold's average), and the total of failures."""
    recall: dict[str, float | None] = {}
    for x in thresholds:
        vals = [t["recall"][str(x)] for t in per_texture.values() if t["recall"].get(str(x)) is not None]
        recall[str(x)] = float(np.mean(vals)) if vals else None
    return {"recall": recall, "failures": int(sum(t["failures"] for t in per_texture.values()))}


def recall_at_k(overlap: sparse.csr_matrix, indices: np.ndarray,
                thresholds: tuple[int, ...] = (0, 20)) -> tuple[dict[int, float], int]:
    """R_x@k (k = indices.shape[1]) and the retrieval failures of one texture, as ``score_texture``.

    The form training validation uses: ``({x: recall}, failures)``, NaN for a threshold
    that no query has a relevant reference for.
    """
    scores = score_texture(overlap, indices, thresholds=thresholds)
    recall = {x: (float("nan") if scores["recall"][str(x)] is None else scores["recall"][str(x)]) for x in thresholds}
    return recall, scores["failures"]
