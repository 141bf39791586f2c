"""Region-vector retrieval (the cnn family's ``--regions``): one query's best-pair search over a
demo-sized map, the blocked search every exact index uses (``best_pair_search``) against the
index path it replaced for them (``BruteIndex.search`` for k x R rows of each query vector,
then ``rank_by_best_pair``), both on the same random unit vectors and this machine's CPU; and
the blocked search over product-quantiser codes as the default model stores them
(``CODED_DIMS`` dimensions in ``CODES`` one-byte codes a vector, ``compact.CodedVectors``:
decoded a block at a time) against the same search over the decoded vectors held in memory.
Per-query latencies: median and mean, the first (warm-up) query excluded."""
from __future__ import annotations

import numpy as np

from groundret.nn.index import build_index
from groundret.nn.best_pair import best_pair_search, rank_by_best_pair

from .bench_index import unit_random
from .common import Row, latencies

REFERENCES, REGIONS, DIM = 225, 50, 4096  # the demo map: 225 references, scale 4, the cnn's 4,096-d head
CODED_DIMS, CODES = 320, 160  # the default model's projection (dml_general_compact)


def run(quick: bool = False) -> list[Row]:
    n = 8 if quick else 30
    return (measure(REFERENCES, REGIONS, DIM, n) + measure_coded(REFERENCES, REGIONS, CODED_DIMS, CODES, n)
            + measure_embedding(4 if quick else 12))


def measure_embedding(n_batches: int, batch: int = 16) -> list[Row]:
    """Embedding cost per image of the default model (one network for every floor) and of the
    per-floor compact model it replaced, on a demo floor's input (160x120): the region vectors
    and their projection, on the same back end (this CPU, torch's threads), the first batch a warm-up."""
    from types import SimpleNamespace

    import torch

    from groundret.models.checkpoint import load_model
    from groundret.retrieval.methods.dml import default_model

    floor = SimpleNamespace(name="concrete", image_size=(320, 240))  # a demo floor: the input is 160x120
    x = torch.rand(batch, 1, 120, 160, generator=torch.Generator().manual_seed(0))
    rows: list[Row] = []
    for label, path in (("the default model for every floor (dml_general_compact)", default_model()),
                        ("the per-floor compact model (dml_cnn_compact_demo)", default_model().parent / "dml_cnn_compact_demo.pt")):
        loaded = load_model(path).for_texture(floor)
        proj = loaded.projection.for_texture(floor.name)

        def one(i: int) -> object:
            with torch.inference_mode():
                emb = loaded.model.region_embeddings(x, 4).numpy()
            return proj.apply(emb.reshape(-1, emb.shape[-1]))

        one(0)
        t = latencies(one, n_batches) * 1e3 / batch
        rows.append(Row("regions", f"embedding with {label}, 160x120, 50 region vectors projected, median", float(np.median(t)),
                        "ms/image", f"mean {t.mean():.2f} ms, {n_batches} batches of {batch} after one warm-up"))
    return rows


def measure_coded(references: int, regions: int, dims: int, codes: int, n_queries: int, k: int = 11) -> list[Row]:
    """Rows of the blocked search over codes and over their decoded vectors (a random codebook)."""
    from groundret.models.compact import CodedVectors, Projection

    rng = np.random.default_rng(2)
    proj = Projection(np.zeros(dims, np.float32), np.eye(dims, dtype=np.float32), np.zeros(dims, np.int64), 1,
                      codebook=rng.normal(size=(codes, 256, dims // codes)).astype(np.float32))
    coded = CodedVectors(rng.integers(0, 256, size=(references, regions, codes)).astype(np.uint8), proj)
    decoded = coded[:]
    queries = rng.normal(size=(n_queries + 1, regions, dims)).astype(np.float32)
    if not np.array_equal(best_pair_search(coded, queries[:1], k)[0], best_pair_search(decoded, queries[:1], k)[0]):
        raise AssertionError("the search over codes and over the decoded vectors disagree")
    label = f"{references} references x {regions} vectors x {dims} dims, k = {k}"
    rows: list[Row] = []
    for name, refs, per_ref in (("over product-quantiser codes", coded, regions * codes),
                                ("over the decoded float32 vectors", decoded, regions * dims * 4)):
        t = latencies(lambda i: best_pair_search(refs, queries[i + 1:i + 2], k), n_queries) * 1e3
        rows.append(Row("regions", f"blocked best-pair search {name} ({codes} codes), {label}, median", float(np.median(t)),
                        "ms/query", f"mean {t.mean():.1f} ms, {n_queries} queries after one warm-up; "
                                    f"references held {per_ref:,} bytes each"))
    return rows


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
