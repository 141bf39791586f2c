"""Region-vector retrieval (the cnn family's ``--regions``): one query's best-pair search over a
demo-sized map, the blocked search every exact index uses (``best_pair_search``) against the
index path it replaced for them (``BruteIndex.search`` for k x R rows of each query vector,
then ``rank_by_best_pair``), both on the same random unit vectors and this machine's CPU.
Per-query latencies: median and mean, the first (warm-up) query excluded."""
from __future__ import annotations

import numpy as np

from groundret.retrieval.index import build_index
from groundret.retrieval.methods.dml_regions import best_pair_search, rank_by_best_pair

from .bench_index import unit_random
from .common import Row, latencies

REFERENCES, REGIONS, DIM = 225, 50, 4096  # the demo map: 225 references, scale 4, the cnn's 4,096-d head


def run(quick: bool = False) -> list[Row]:
    return measure(REFERENCES, REGIONS, DIM, 8 if quick else 30)


def measure(references: int, regions: int, dim: int, n_queries: int, ks: tuple[int, ...] = (11, 50)) -> list[Row]:
    """The rows of both paths for one map size, each k of ``ks``."""
    refs = unit_random(references * regions, dim, seed=0)
    queries = unit_random((n_queries + 1) * regions, dim, seed=1).reshape(n_queries + 1, regions, dim)
    owner = np.repeat(np.arange(references), regions)
    index = build_index("brute", refs)
    by_ref = refs.reshape(references, regions, dim)
    rows: list[Row] = []
    for k in ks:
        def blocked(i: int) -> object:
            return best_pair_search(by_ref, queries[i:i + 1], k)

        def indexed(i: int) -> object:
            dist, idx = index.search(queries[i], k * regions)
            return rank_by_best_pair(dist, idx, owner, regions, k)

        if not np.array_equal(blocked(0)[0], indexed(0)[0]):  # the same answer before timing it
            raise AssertionError("the blocked best-pair search and the index path disagree")
        label = f"{references} references x {regions} vectors x {dim} dims, k = {k}"
        for name, fn in (("blocked best-pair search", blocked), ("index + rank_by_best_pair", indexed)):
            t = latencies(lambda i: fn(i + 1), n_queries) * 1e3
            rows.append(Row("regions", f"{name}, {label}, median", float(np.median(t)), "ms/query",
                            f"mean {t.mean():.1f} ms, {n_queries} queries after one warm-up"))
    return rows
