"""Overlap ground truth: 500 queries x 4,043 references (Micro-GPS sizes), against a shapely loop."""
from __future__ import annotations

import time

import numpy as np

from groundret.geometry.overlap import footprints, overlap_matrix, pair_overlap

from .common import Row, best_time, microgps_layout

SIZE = (1288, 964)


def shapely_pairs_per_second(q: np.ndarray, r: np.ndarray, n_pairs: int = 20_000) -> float:
    """A plain shapely double loop (no pruning), timed on a sample of all pairs."""
    from shapely.geometry import Polygon

    fq = [Polygon(p) for p in footprints(q, SIZE)]
    fr = [Polygon(p) for p in footprints(r, SIZE)]
    per_q = max(1, n_pairs // len(fr))
    t0 = time.perf_counter()
    done = 0
    for a in fq[:per_q]:
        for b in fr:
            a.intersection(b).area / a.area
            done += 1
    return done / (time.perf_counter() - t0)


def run(quick: bool = False) -> list[Row]:
    refs, queries = microgps_layout()
    seconds = best_time(lambda: overlap_matrix(queries, refs, SIZE), repeat=3 if quick else 7)
    m = overlap_matrix(queries, refs, SIZE)
    all_pairs = len(queries) * len(refs)
    rows = [
        Row("overlap", "500 x 4,043 overlap matrix (pruned, exact)", seconds * 1000, "ms",
            f"{m.nnz} overlapping pairs of {all_pairs:,}; target < 1000 ms"),
        Row("overlap", "all-pairs throughput (pruned)", all_pairs / seconds, "pairs/s"),
    ]
    # Clipping alone, on pairs that all need it (no pruning benefit): the raw kernel speed.
    rng = np.random.default_rng(0)
    fq = footprints(queries, SIZE)[rng.integers(0, len(queries), 100_000)]
    fr = fq + rng.normal(0, 300, (len(fq), 1, 2))
    kernel = best_time(lambda: pair_overlap(fq, fr), repeat=3)
    rows.append(Row("overlap", "clipping kernel, unpruned pairs", len(fq) / kernel, "pairs/s"))
    shapely_rate = shapely_pairs_per_second(queries, refs, 5_000 if quick else 20_000)
    rows.append(Row("overlap", "plain shapely double loop", shapely_rate, "pairs/s"))
    rows.append(Row("overlap", "speed-up over shapely loop (same 500 x 4,043 task)", (all_pairs / seconds) / shapely_rate, "x",
                    "target >= 50x"))
    return rows
