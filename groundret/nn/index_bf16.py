"""The exact brute-force index with its map in bfloat16 (``brute-bf16``): a screen with a
proven error bound, then the shared float64 re-rank (see ``BruteBF16Index``)."""
from __future__ import annotations

from typing import Any

import numpy as np

from groundret.nn.index_base import BruteIndex

# The bfloat16 screen's (Q, block) score block: small enough to stay in cache between the
# product and the comparison that follows it (2x faster than 2^24 at 10^6 references).
SCREEN_BLOCK_ELEMENTS = 1 << 21
# bfloat16 keeps 8 significant bits: rounding to nearest is off by at most 2^-9 relative.
BF16_UNIT = 2.0 ** -9
FP32_UNIT = 2.0 ** -24


class BruteBF16Index(BruteIndex):
    """Exact, with the map streamed in bfloat16: a screen whose error is bounded, then a proof.

    The bfloat16 copy of the (centred) map is half the bytes of float32 and runs on the
    CPU's bfloat16 matrix units (AVX512-BF16 / AMX) where there are some. Scores are
    ``q . r - ||r||^2 / 2`` (largest = nearest), computed per query block as one bfloat16
    product with a last column carrying ``-(||r||^2 / 2 - c)`` (c: its mean, so the column
    stays small). Then, per query:

    1. the ``m' = 4 (k + margin)`` best screen values ``s_j``;
    2. a bound ``E`` on ``|s_j - (score_j + c)|`` from the rounding of q, of the map, of the
       float32 accumulation over D + 1 terms and of the bfloat16 result (``2^-8 |s_j|``);
    3. ``T`` = the (k + margin)-th best lower bound ``s_j - E`` among the m'; if every
       reference outside the m' has an upper bound under ``T`` (``s_(m') + E < T``) it
       cannot be in the top-(k + margin): the candidates are those of the m' whose upper
       bound reaches ``T``, and they are re-ranked exactly like every other index's;
    4. otherwise (rare; near-ties in bfloat16) the query is searched again in float32.

    Blocks of fewer than ``MIN_BATCH`` queries go straight to float32: a single query is bound
    by memory bandwidth, where float32 already runs at the floor and torch's bfloat16
    matrix-vector product is slower. So it returns what ``brute`` returns (``fallbacks``
    counts the queries of step 4). The
    bound assumes float32 accumulation of the bfloat16 products, which is checked on a test
    product when the index is built (``ValueError`` if this torch build rounds worse).
    """

    kind = "brute-bf16"
    SCREEN_FACTOR = 4
    MIN_BATCH = 16

    def __init__(self, vectors: np.ndarray) -> None:
        import torch

        super().__init__(vectors)
        check_bf16_accumulation(self.dim)
        sv = self.search_vectors
        n, dim = sv.shape
        half_norm2 = self.norms.astype(np.float64) / 2.0  # float32 sums: within D u of exact
        self.centre = float(half_norm2.mean()) if n else 0.0
        # The augmented map [r, -(h - c), 0...] in bfloat16, made in chunks (no float64 copy);
        # rows padded to a multiple of 32 values: the bfloat16 GEMM is ~2x faster aligned.
        self.width = -(-(dim + 1) // 32) * 32
        self.low = torch.zeros((n, self.width), dtype=torch.bfloat16)
        row_err, low_norm, col_err = np.zeros(n, np.float32), np.zeros(n, np.float32), np.zeros(n)
        for a in range(0, n, 65536):
            block = torch.from_numpy(sv[a:a + 65536])
            self.low[a:a + 65536, :dim] = block
            col = -(half_norm2[a:a + 65536] - self.centre)
            self.low[a:a + 65536, dim] = torch.from_numpy(col.astype(np.float32))
            low = self.low[a:a + 65536, :dim].float()
            low_norm[a:a + 65536] = low.norm(dim=1).numpy()
            row_err[a:a + 65536] = (block - low).norm(dim=1).numpy()  # r - r' is exact in float32
            col_err[a:a + 65536] = np.abs(self.low[a:a + 65536, dim].double().numpy() - col)
        inflate = 1.0 + 2 * (dim + 1) * FP32_UNIT  # float32 norms over D terms are within D u of exact
        max_h = float(half_norm2.max(initial=0.0))
        # Per row (the candidates' own bounds) and the maxima (the bound on all others).
        self.row_norm = np.sqrt(self.norms.astype(np.float64)) * inflate
        self.row_err = row_err.astype(np.float64) * inflate
        self.max_row_norm = float(self.row_norm.max(initial=0.0))
        self.max_row_err = float(self.row_err.max(initial=0.0))
        self.max_low_norm = float(low_norm.max(initial=0.0)) * inflate
        self.max_col = float(np.abs(self.low[:, dim].double().numpy()).max(initial=0.0)) if n else 0.0
        # ||r||^2 / 2 itself: float32 sum over D terms, rounded to float32, and the column's rounding.
        self.fixed_err = (dim + 2) * FP32_UNIT * max_h * inflate + float(col_err.max(initial=0.0))
        self.fallbacks = 0

    def _screen(self, q: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The ``width`` best screen values per query: values (Q, w), indices (Q, w), and the
        error terms: ``alpha = ||q - q'||``, ``gamma = ||q'||`` (Q,), the rest (Q,)."""
        import torch

        n, dim = len(self), self.dim
        qt = torch.zeros((len(q), self.width), dtype=torch.bfloat16)
        qt[:, :dim] = torch.from_numpy(np.ascontiguousarray(q))
        qt[:, dim] = 1.0
        step = max(width, SCREEN_BLOCK_ELEMENTS // len(q))
        best: tuple | None = None
        for a in range(0, n, step):
            best = keep_best(qt @ self.low[a:a + step].T, a, width, best)
        v, i = best
        qlow = qt[:, :dim].double().numpy()
        alpha = np.linalg.norm(q.astype(np.float64) - qlow, axis=1)  # ||q - q'||
        gamma = np.linalg.norm(qlow, axis=1)                         # ||q'||
        rest = (1.01 * (dim + 1) * FP32_UNIT * (gamma * self.max_low_norm + self.max_col)  # float32 sums
                + self.fixed_err)
        return v.double().numpy(), i.numpy().astype(np.int64), alpha, gamma, rest

    def _block_candidates(self, q: np.ndarray, m: int) -> np.ndarray:
        n = len(self)
        width = min(n, self.SCREEN_FACTOR * m)
        if width >= n:
            return super()._block_candidates(q, m)
        if len(q) < self.MIN_BATCH:
            # bfloat16 products only pay in batches (a matrix-vector product runs at the float32
            # memory floor already, and torch's bfloat16 one is slower): float32 then.
            return super()._block_candidates(q, m)
        s, idx, alpha, gamma, rest = self._screen(q, width)
        # |q.r - q'.r'| <= ||q - q'|| ||r|| + ||q'|| ||r - r'|| (the inputs' rounding), per row here
        err = (2 * BF16_UNIT * np.abs(s) + alpha[:, None] * self.row_norm[idx] + gamma[:, None] * self.row_err[idx]
               + rest[:, None])
        lower, upper = s - err, s + err
        t_low = -np.partition(-lower, m - 1, axis=1)[:, m - 1]  # <= the m-th best true score
        s_last = s.min(axis=1)                                   # every reference left out is below
        outside = (s_last + 2 * BF16_UNIT * np.abs(s_last) + alpha * self.max_row_norm + gamma * self.max_row_err
                   + rest)
        sure = outside < t_low
        keep = (upper >= t_low[:, None]) & sure[:, None]
        widest = max(m, int(keep.sum(axis=1).max(initial=0)))
        # The kept candidates first, -1 after them (their order does not matter to rerank).
        order = np.argsort(~keep, axis=1, kind="stable")[:, :widest]
        out = np.where(np.take_along_axis(keep, order, axis=1), np.take_along_axis(idx, order, axis=1), -1)
        if not sure.all():
            self.fallbacks += int((~sure).sum())
            out[~sure, :m] = super()._block_candidates(q[~sure], m)
        return out


def keep_best(scores: "Any", offset: int, width: int, best: tuple | None) -> tuple:
    """Merge a (Q, n) block of scores (columns ``offset``..) into the running ``width`` best.

    A full top-k costs ~4 ns per score; once ``width`` values are known, only scores above
    the running ``width``-th best can enter, so the rest of the block is a comparison and the
    few survivors are merged (the threshold only rises, so nothing dropped can come back).
    Returns (values (Q, width), indices (Q, width) int64).
    """
    import torch

    if best is None:
        first = min(scores.shape[1], max(8 * width, 16384))
        v, i = torch.topk(scores[:, :first], min(width, first), dim=1, sorted=False)
        best = (v, i + offset)
        scores, offset = scores[:, first:], offset + first
    v, i = best
    if scores.shape[1] == 0:
        return best
    if v.shape[1] < width:  # fewer than width so far: a plain top-k of everything
        allv = torch.cat([v, scores], 1)
        alli = torch.cat([i, torch.arange(offset, offset + scores.shape[1]).expand(len(v), -1)], 1)
        v, pos = torch.topk(allv, min(width, allv.shape[1]), dim=1, sorted=False)
        return v, torch.gather(alli, 1, pos)
    thr = v.min(dim=1).values[:, None]
    if scores.dtype == torch.bfloat16 and bool((thr > 0).all()):
        # Positive bfloat16 values order like their bit patterns read as int16, and every
        # negative one reads as a negative int16: one integer comparison, 2x faster.
        above = scores.view(torch.int16) > thr.view(torch.int16)
    else:
        above = scores > thr
    rows, cols = above.nonzero(as_tuple=True)
    if len(rows) == 0:
        return best
    counts = torch.bincount(rows, minlength=len(v))
    pos = torch.arange(len(rows)) - (torch.cumsum(counts, 0) - counts)[rows]  # rank within its row
    extra_v = torch.full((len(v), int(counts.max())), float("-inf"), dtype=scores.dtype)
    extra_i = torch.full(extra_v.shape, -1, dtype=torch.int64)
    extra_v[rows, pos] = scores[rows, cols]
    extra_i[rows, pos] = cols + offset
    allv, alli = torch.cat([v, extra_v], 1), torch.cat([i, extra_i], 1)
    v, pos = torch.topk(allv, width, dim=1, sorted=False)
    return v, torch.gather(alli, 1, pos)


def check_bf16_accumulation(dim: int) -> None:
    """Fail loudly if bfloat16 products here do not accumulate in float32 (the bound's premise)."""
    import torch

    rng = np.random.default_rng(0)
    a = rng.standard_normal((4, max(dim, 1))).astype(np.float32)
    b = rng.standard_normal((300, max(dim, 1))).astype(np.float32)
    at, bt = torch.from_numpy(a).to(torch.bfloat16), torch.from_numpy(b).to(torch.bfloat16)
    exact = at.double() @ bt.double().T
    for got in ((at @ bt.T).double(), (bt @ at[0]).double()[None, :]):
        ref = exact[: got.shape[0]]
        allowed = 2 * BF16_UNIT * ref.abs() + 1.01 * dim * FP32_UNIT * (at.double().norm(dim=1)[: got.shape[0], None] * bt.double().norm(dim=1)[None, :])
        if bool(((got - ref).abs() > allowed).any()):
            raise ValueError("this torch build's bfloat16 matrix product loses more than float32 accumulation; use index 'brute'")
