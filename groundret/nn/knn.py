"""Exact k nearest rows of a map of float rows (local descriptors, embeddings): a float32
search in torch (``TorchSearch``) and a bfloat16 screen with a proven error bound (``BF16Screen``).

Both keep the map's rows once, search all of them or a subset (a top-k's references: gathered
into a kept buffer, so a query pays neither a copy into a fresh array nor the norms again), and
return the k nearest by exact distance (float32 sums for OpenCV's whole-number SIFT, exact for
them; float64 otherwise), each query's sorted by (distance, index). Score blocks and gathered rows
go into buffers kept from search to search: a fresh block of a few MB costs page faults every
query, which at a top 11's size is as much as the arithmetic.

``TorchSearch``: ``||q - r||^2 = ||q||^2 - 2 q.r + ||r||^2`` ranks the rows, as a BLAS search
ranks them, for blocks of at most ``BLOCK_ELEMENTS`` (query x row) values, so a map of millions
of rows costs time, not memory; each block's k smallest, then the k smallest of those get their
exact distances.

``BF16Screen``: matching a query's ~1,000 descriptors against a top-k's ~11,000 reference descriptors is one
(1000 x 128) x (128 x 11000) product. On a CPU with bfloat16 matrix units (AVX512-BF16, AMX)
that product runs ~10x faster in bfloat16 than in float32. bfloat16 keeps 8 significant bits,
so the screen's scores are only near the true ones; what keeps the search exact is a bound on
that error, for any subset of the rows:

1. screen: ``s ~ v = ||q - r||^2 / 2`` for every row by one bfloat16 product (in blocks);
2. bound: ``|s - v| <= 2u |s| + c`` from the rounding of q, of r, of the norm columns, of the
   float32 accumulation and of the bfloat16 result (u = 2^-9; c per query);
3. threshold: the columns fall in groups of 32; the k smallest group minima are k rows'
   scores, so with ``tau`` the largest of them the k-th smallest true value is at most
   ``upper(tau) = tau (1 + 2u) + c``. Every row whose lower bound ``s (1 - 2u) - c`` reaches
   that is a candidate (found group by group: only groups whose minimum is under the
   threshold are looked into), and their exact distances decide (float64; for whole-number
   descriptors such as OpenCV's SIFT, float32 sums, which are exact for them). The exact k-th
   distance found in a block lowers the threshold for the blocks after it.

So the k nearest returned are those of an exact float64 search, whatever the CPU (a CPU
without bfloat16 units takes the float32 path, see ``bf16_supported``). Near-ties in
bfloat16 only make more candidates; the exact distances are computed in chunks, so even a
map of identical rows costs time, not memory.
"""
from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Any, Iterator

import numpy as np

from groundret.nn.bf16 import (BF16_UNIT, FP32_UNIT, as_bf16, bf16_bits, bf16_value, bf16_value32,
                               check_bf16_accumulation, half_norm_columns, key_above)

# Score blocks of at most this many (query x row) values.
BLOCK_ELEMENTS = 1 << 24
# The screen's columns come in groups of this many (padded with rows that score 1e38).
GROUP = 32
# Exact distances of at most this many candidate pairs at once.
EXACT_CHUNK = 1 << 18
# float64 values of one chunk of ``pair_distances`` (256 KiB: in a core's L2 cache).
PAIR_CHUNK_VALUES = 1 << 15


def exact_l2_neighbours(query: np.ndarray, data: np.ndarray, idx: np.ndarray, rows: np.ndarray | None = None,
                        data_integer_range: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Float64 L2 distances of found neighbours, each row sorted by (distance, index).

    ``||q||^2 - 2 q.r + ||r||^2`` in float32 (how a BLAS search ranks) is off by ~0.1 % for
    close SIFT pairs (norms ~512): the ratio test gets the true distances.
    Args: query (n, D), data (N, D), idx (n, k) int64 (-1: none), rows: (R,) int64, the data
    row of each index (None: the index is the data row); data_integer_range: where the data are
    whole numbers, their (smallest, largest) value (see ``pair_distances``).
    Returns (dist (n, k), idx (n, k)).
    """
    valid = idx >= 0
    qi, col = np.nonzero(valid)
    dist = np.full(idx.shape, np.inf)
    data_rows = idx[qi, col] if rows is None else rows[idx[qi, col]]
    dist[qi, col] = pair_distances(query, qi, data, data_rows, data_integer_range)
    order = np.lexsort((np.where(valid, idx, np.iinfo(np.int64).max), dist), axis=1)
    return np.take_along_axis(dist, order, axis=1), np.take_along_axis(idx, order, axis=1)


def pair_distances(query: np.ndarray, query_rows: np.ndarray, data: np.ndarray, data_rows: np.ndarray,
                   data_integer_range: tuple[float, float] | None = None) -> np.ndarray:
    """``||query[query_rows[i]] - data[data_rows[i]]||`` (m,) float64, exact.

    Where the data are whole numbers in ``data_integer_range`` (smallest, largest) and so is
    the query, and D times the widest difference squared is under 2^24 (SIFT: 128 x 255^2),
    the sums are done in float32, where every difference, square and partial sum is a whole
    number under 2^24 and so exact: the same numbers as float64, at half the bytes and
    without the float64 copies (3x faster at a few thousand pairs).
    """
    if len(query_rows) == 0:
        return np.zeros(0)
    if _float32_exact(data_integer_range, query):
        diff = data[data_rows].astype(np.float32, copy=False) - query[query_rows].astype(np.float32, copy=False)
        return np.sqrt(np.einsum("md,md->m", diff, diff).astype(np.float64))
    # float64 differences of chunks that stay in cache, straight from the float32 rows (no
    # float64 copies of them): the same sums, 2x faster at a few hundred pairs of 1,000 values.
    out = np.empty(len(query_rows))
    step = max(1, PAIR_CHUNK_VALUES // data.shape[1])
    buf = np.empty((step, data.shape[1]))
    for a in range(0, len(query_rows), step):
        rows = buf[:min(len(query_rows), a + step) - a]
        np.subtract(data[data_rows[a:a + step]], query[query_rows[a:a + step]], out=rows, dtype=np.float64)
        out[a:a + step] = np.einsum("md,md->m", rows, rows)
    return np.sqrt(out)


def _float32_exact(data_integer_range: tuple[float, float] | None, query: np.ndarray) -> bool:
    """Whether squared distances of these whole-number data to this query are exact in float32:
    whole-number query too, and D times the widest difference squared under 2^24."""
    if data_integer_range is None or query.size == 0:
        return False
    span = max(float(query.max()), data_integer_range[1]) - min(float(query.min()), data_integer_range[0])
    return query.shape[1] * span ** 2 < 2 ** 24 and bool(np.array_equal(query, np.round(query)))


def _integer_range(data: np.ndarray, rows: int = 65536) -> tuple[float, float] | None:
    """(smallest, largest) value of (N, D) ``data`` where every value is a whole number, else None.
    Block by block: rows that are not whole numbers (embeddings) answer at the first block, and no
    rounded copy of the whole map is made."""
    if not len(data):
        return None
    for a in range(0, len(data), rows):
        block = data[a:a + rows]
        if not np.array_equal(block, np.round(block)):
            return None
    return float(data.min()), float(data.max())


class MapRows:
    """A map's float descriptor rows as the searches keep them: float32 (by reference where
    already so), a torch view for ``index_select``, the range of whole-number rows (OpenCV's
    SIFT: re-ranked exactly in float32), and buffers kept from search to search."""

    def __init__(self, descriptors: np.ndarray) -> None:
        import torch

        self.data = np.ascontiguousarray(descriptors, dtype=np.float32)
        self._data_t = torch.from_numpy(self.data)
        self.integer_range = _integer_range(self.data)
        self._kept = _Workspace()
        self._kept_lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.data)

    def _sized(self, query: np.ndarray, k: int, rows: np.ndarray | None) -> tuple[int, int, np.ndarray]:
        """A search's sizes: (rows searched, k capped at them, the query (n, D) as float32)."""
        n_rows = len(self) if rows is None else len(rows)
        return n_rows, min(k, n_rows), np.ascontiguousarray(query, dtype=np.float32)


class BF16Screen(MapRows):
    """The bfloat16 copy of a map's float descriptors and the map's terms of the error bound.

    Each row is stored as ``[r', hi, lo, 1, 1, 0...]`` and each query as ``[-q', 1, 1, hi_q,
    lo_q, 0...]``, where ``hi + lo`` is ``||.||^2 / 2`` split into two bfloat16 numbers (the
    second holds what the first rounds away): the product is then ``||q - r||^2 / 2`` itself,
    a small number near the nearest neighbours, so its bfloat16 rounding is small too.

    Args:
        descriptors: (N, D) float32, the map's rows (kept by reference, not copied).
    """

    def __init__(self, descriptors: np.ndarray) -> None:
        import torch

        super().__init__(descriptors)
        data = self.data
        n, dim = data.shape
        self.dim = dim
        check_bf16_accumulation(dim)
        # Rows padded to a multiple of 32 values: the bfloat16 product is ~2x faster aligned.
        self.width = -(-(dim + 4) // 32) * 32
        # Padded to a multiple of GROUP rows; the padding (and the sentinel row at index n that
        # pads a subset) scores 1e38 against every query, above every real row.
        self.padded = -(-(n + 1) // GROUP) * GROUP
        self.low = torch.zeros((self.padded, self.width), dtype=torch.bfloat16)
        self.low[n:, dim] = 1e38
        max_row_err = max_row_norm = max_col_err = max_col = 0.0
        for a in range(0, n, 65536):
            block = torch.from_numpy(data[a:a + 65536])
            low = self.low[a:min(n, a + 65536)]
            low[:, :dim] = block
            hi, lo, err, size, _ = half_norm_columns(data[a:a + 65536])
            low[:, dim], low[:, dim + 1], low[:, dim + 2:dim + 4] = as_bf16(hi), as_bf16(lo), 1.0
            max_row_err = max(max_row_err, float((block.double() - low[:, :dim].double()).norm(dim=1).max()))
            max_row_norm = max(max_row_norm, float(block.double().norm(dim=1).max()))
            max_col_err = max(max_col_err, float(err.max()))
            max_col = max(max_col, float(size.max()))
        self.max_row_norm = max_row_norm                             # max ||r||
        self.max_row_err = max_row_err                               # max ||r - r'|| (r' its bfloat16 copy)
        self.max_col_err = max_col_err                               # max |hi + lo - ||r||^2 / 2|
        self.max_low_norm = max_row_norm + max_row_err               # >= ||r'||
        self.max_col = max_col
        self.candidates = 0                                           # exact distances computed, all searches

    def knn(self, query: np.ndarray, k: int, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The k exact nearest rows (float64 L2) of each query descriptor.

        Args:
            query: (n, D) float32. k: neighbours (capped at the rows searched).
            rows: (R,) int64 map rows to search (None: all). Returned indices count into ``rows``.
        Returns:
            dist (n, k) float64 ascending (ties by index), idx (n, k) int64.
        """
        import torch

        n_rows, k, q = self._sized(query, k, rows)
        n = len(q)
        if k == 0 or n == 0:
            return np.zeros((n, 0)), np.zeros((n, 0), np.int64)
        global_rows = None if rows is None else np.asarray(rows, np.int64)  # None: the map's own rows
        if n_rows <= GROUP * k:  # fewer groups than neighbours: every row exactly
            self.candidates += n * n_rows
            return self._exact(q, global_rows, np.broadcast_to(np.arange(n_rows), (n, n_rows)), k)
        qt, const = self._query_rows(q)
        # Whole numbers on both sides (OpenCV's SIFT): the candidates' exact distances in float32.
        whole = _float32_exact(self.integer_range, q)
        best = _Best(n, k)
        group_min = np.zeros((n, 0), np.int16)  # the k smallest group minima so far
        with kept_workspace(self._kept, self._kept_lock) as work:
            if rows is None:
                sub = self.low
            else:
                padded = np.full(-(-n_rows // GROUP) * GROUP, len(self), np.int64)
                padded[:n_rows] = global_rows
                sub = torch.index_select(self.low, 0, torch.from_numpy(padded),
                                         out=work.get("rows_bf16", (len(padded), self.width), torch.bfloat16))
            step = min(len(sub), max(GROUP * k, BLOCK_ELEMENTS // n) // GROUP * GROUP)
            buffer = work.get("scores", (n * step,), torch.bfloat16)
            for start in range(0, len(sub), step):
                block = sub[start:start + step]
                scores = torch.matmul(qt, block.T, out=buffer[:n * len(block)].view(n, len(block)))
                group_min, pair_query, pos = _candidates(scores.view(torch.int16), group_min, const, best.limit(), k)
                pos += start
                inside = pos < n_rows                                 # not the padding
                pair_query, pos = pair_query[inside], pos[inside]
                self.candidates += len(pos)
                best.merge(pair_query, pos, self._distances(q, whole, global_rows, pair_query, pos, work))
        return best.dist, best.pos

    def _query_rows(self, q: np.ndarray) -> tuple[Any, np.ndarray]:
        """The queries as screen rows ``[-q', 1, 1, hi_q, lo_q, 0...]`` (q' = q in bfloat16), (n,
        width) bfloat16, and the constant c of each query's error bound ``|s - v| <= 2u |s| + c``
        (n,) float64."""
        n, dim = q.shape
        hi, lo, q_col_err, q_col, half = half_norm_columns(q)
        bits = bf16_bits(q)
        rows = np.zeros((n, self.width), np.uint16)
        rows[:, :dim] = bits ^ np.uint16(0x8000)                     # -q': the sign bit flipped
        rows[:, dim:dim + 2] = bf16_bits(np.ones(2))
        rows[:, dim + 2], rows[:, dim + 3] = hi, lo
        qlow = bf16_value32(bits)
        if np.array_equal(qlow, q):  # bfloat16 holds every value (SIFT's whole numbers <= 256)
            alpha = np.zeros(n)
            gamma = np.sqrt(2.0 * half) * (1 + 1e-12)                # ||q'|| = ||q||, a hair above
        else:
            alpha = np.linalg.norm(q.astype(np.float64) - qlow, axis=1)  # ||q - q'||
            gamma = np.linalg.norm(qlow.astype(np.float64), axis=1)     # ||q'||
        # the bfloat16 result's rounding is the 2u |s|; then |q.r - q'.r'| <= ||q - q'|| ||r||
        # + ||q'|| ||r - r'||, the columns' split and the float32 accumulation over D + 4 terms.
        const = (alpha * self.max_row_norm + gamma * self.max_row_err + self.max_col_err + q_col_err
                 + 1.01 * (dim + 4) * FP32_UNIT * (gamma * self.max_low_norm + self.max_col + q_col))
        return as_bf16(rows), const

    def _distances(self, q: np.ndarray, whole: bool, global_rows: np.ndarray | None, pair_query: np.ndarray,
                   pos: np.ndarray, work: "_Workspace") -> np.ndarray:
        """Exact distances (M,) float64 of candidate pairs (query row, position into
        ``global_rows``, None: map rows). Where both sides are whole numbers that float32 sums
        exactly (``whole``), in torch, in float32, into this screen's kept buffers (a fresh
        temporary per search costs page faults, ~4x the arithmetic); else in float64. In chunks:
        a degenerate screen (a blank floor, every row tied) costs time, not memory."""
        dist = np.zeros(len(pos))
        for c in range(0, len(pos), EXACT_CHUNK):
            pq, pp = pair_query[c:c + EXACT_CHUNK], pos[c:c + EXACT_CHUNK]
            data_rows = pp if global_rows is None else global_rows[pp]
            if not whole:
                dist[c:c + EXACT_CHUNK] = pair_distances(q, pq, self.data, data_rows, self.integer_range)
                continue
            dist[c:c + EXACT_CHUNK] = whole_number_distances(self._data_t, q, data_rows, pq, work)
        return dist

    def _exact(self, q: np.ndarray, global_rows: np.ndarray | None, cand: np.ndarray,
               k: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact distances of candidate positions (into ``global_rows``, None: map rows; -1: none), best k."""
        dist, pos = exact_l2_neighbours(q, self.data, np.ascontiguousarray(cand, dtype=np.int64), global_rows,
                                        self.integer_range)
        return dist[:, :k].copy(), pos[:, :k].copy()


def _candidates(keys: Any, group_min: np.ndarray, const: np.ndarray, limit: np.ndarray,
                k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One block's candidates.

    Args:
        keys: (n, m) int16 torch view of the block's bfloat16 scores, m a multiple of ``GROUP``.
        group_min: (n, k) the k smallest group minima of the blocks before ((n, 0) at first).
        const: (n,) the bound's constant c. limit: (n,) ``v`` of the exact k-th nearest so far
            (inf while none). k: neighbours asked for.
    Returns:
        the k smallest group minima so far (n, k), and the candidate pairs: query row
        (ascending) and column, (M,) each: every row whose lower bound ``s (1 - 2u) - c``
        reaches the k-th smallest upper bound.

    At least k rows score <= tau, the largest of the k smallest group minima (each is a row's
    score), so the k-th smallest true value is <= ``upper(tau) = tau (1 + 2u) + c``. Column c is
    in group c mod (m / GROUP): the group minima are one vectorised pass over a strided view,
    and only the groups whose minimum is under the threshold are looked into.
    """
    n, m = keys.shape
    groups = m // GROUP
    block_min = keys.view(n, GROUP, groups).amin(dim=1).numpy()     # (n, groups)
    grouped = keys.numpy().reshape(n, GROUP, groups)
    group_min = np.partition(np.concatenate([group_min, block_min], 1), k - 1, axis=1)[:, :k]
    tau = np.maximum(bf16_value(group_min.max(axis=1)), 0.0)
    upper = np.minimum(tau * (1 + 2 * BF16_UNIT) + const, limit)
    threshold = key_above((upper + const) / (1 - 2 * BF16_UNIT))    # (n,) int16
    qi, g = np.divmod(np.flatnonzero(block_min <= threshold[:, None]), groups)
    members = grouped[qi, :, g]                                      # (groups kept, GROUP)
    inside = members <= threshold[qi][:, None]
    p, member = np.divmod(np.flatnonzero(inside), GROUP)
    pair_query, column = qi[p], member * groups + g[p]
    # Tighter, per row: the k-th smallest upper bound among a query's candidates (at least its
    # k group-minimum rows are among them) bounds its k-th nearest too, and no row outside them
    # can be under it; a candidate whose lower bound is over it cannot enter.
    s = bf16_value(members[inside])
    err = 2 * BF16_UNIT * np.abs(s) + const[pair_query]
    upper_row = s + err
    counts = np.bincount(pair_query, minlength=n)
    kth = np.full(n, np.inf)
    full = np.flatnonzero(counts >= k)
    if len(full):
        order = np.lexsort((upper_row, pair_query))
        first = np.cumsum(counts) - counts
        kth[full] = upper_row[order[first[full] + k - 1]]
    keep = s - err <= np.minimum(kth, limit)[pair_query]
    return group_min, pair_query[keep], column[keep]


def whole_number_distances(data: Any, q: np.ndarray, data_rows: np.ndarray, query_rows: np.ndarray,
                           work: "_Workspace") -> np.ndarray:
    """``||q[query_rows[i]] - data[data_rows[i]]||`` (m,) float64 for whole-number rows and
    queries whose squared distances float32 holds exactly (``_float32_exact``): torch
    ``index_select`` into ``work``'s buffers "rows" and "query", summed in float32.
    data: (N, D) float32 torch tensor; q: (n, D) float32."""
    import torch

    shape = (len(data_rows), q.shape[1])
    diff = torch.index_select(data, 0, torch.from_numpy(np.asarray(data_rows, np.int64)),
                              out=work.get("rows", shape, torch.float32))
    diff -= torch.index_select(torch.from_numpy(q), 0, torch.from_numpy(np.asarray(query_rows, np.int64)),
                               out=work.get("query", shape, torch.float32))
    # whole-number squares and sums under 2^24: exact in float32, in any order
    return np.sqrt(diff.mul_(diff).sum(dim=1).numpy().astype(np.float64))


@contextmanager
def kept_workspace(kept: "_Workspace", lock: threading.Lock) -> Iterator["_Workspace"]:
    """Buffers for one search: a search object's own ``kept``, reused from search to search (a
    fresh score block costs page faults on every search, and its release an unmap), or fresh
    ones while another thread's search holds ``lock``."""
    own = lock.acquire(blocking=False)
    try:
        yield kept if own else _Workspace()
    finally:
        if own:
            lock.release()


class _Workspace:
    """Named torch buffers that grow to the largest size asked for and are then reused."""

    def __init__(self) -> None:
        self._buffers: dict[str, Any] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: Any) -> Any:
        """A tensor of ``shape`` and ``dtype`` over this workspace's buffer ``name`` (its values are
        whatever the last user left)."""
        import torch

        size = int(np.prod(shape))
        buffer = self._buffers.get(name)
        if buffer is None or buffer.dtype != dtype or buffer.numel() < size:
            buffer = self._buffers[name] = torch.empty(size, dtype=dtype)
        return buffer[:size].view(shape)


class _Best:
    """The k nearest found so far of each of n queries, merged block after block."""

    def __init__(self, n: int, k: int) -> None:
        self.dist = np.full((n, k), np.inf)
        self.pos = np.full((n, k), -1, np.int64)

    def limit(self) -> np.ndarray:
        """(n,) float64: ``v = ||q - r||^2 / 2`` of the k-th nearest so far, a hair above (inf
        while fewer than k): a row whose lower bound is over it cannot enter."""
        d = self.dist[:, -1]
        return d * d / 2 * (1 + 1e-9)

    def merge(self, pair_query: np.ndarray, pos: np.ndarray, dist: np.ndarray) -> None:
        """Add candidate pairs (query row, ascending; position; exact distance), (M,) each:
        then each query's k best by (distance, position)."""
        if len(pair_query) == 0:
            return
        n, k = self.dist.shape
        none = np.iinfo(np.int64).max
        counts = np.bincount(pair_query, minlength=n)
        width = k + int(counts.max())
        if n * width > 4 * (n * k + len(pair_query)) + 65536:
            # A few queries with very many candidates (near-ties): one flat sort, not a wide table.
            held = np.nonzero(self.pos >= 0)
            all_q = np.concatenate([held[0], pair_query])
            all_d = np.concatenate([self.dist[held], dist])
            all_p = np.concatenate([self.pos[held], pos])
            order = np.lexsort((all_p, all_d, all_q))
            all_q, all_d, all_p = all_q[order], all_d[order], all_p[order]
            rank = np.arange(len(all_q)) - np.searchsorted(all_q, all_q, side="left")
            keep = rank < k
            self.dist[all_q[keep], rank[keep]] = all_d[keep]
            self.pos[all_q[keep], rank[keep]] = all_p[keep]
            return
        # Each query's row: its k held, then its new candidates; sorted along the row.
        col = k + np.arange(len(pair_query)) - (np.cumsum(counts) - counts)[pair_query]
        table_d = np.full((n, width), np.inf)
        table_p = np.full((n, width), none)
        table_d[:, :k] = self.dist
        table_p[:, :k] = np.where(self.pos >= 0, self.pos, none)
        table_d[pair_query, col] = dist
        table_p[pair_query, col] = pos
        order = np.lexsort((table_p, table_d), axis=1)[:, :k]
        self.dist = np.take_along_axis(table_d, order, axis=1)
        self.pos = np.where(np.isfinite(self.dist), np.take_along_axis(table_p, order, axis=1), -1)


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

