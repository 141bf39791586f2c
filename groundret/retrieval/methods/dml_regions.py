"""DML retrieval with region vectors (the cnn family's ``DenseConf.regions``).

Every image is R vectors: the whole image's embedding and one per window of
``groundret.models.dense_cnn.region_windows`` (the same head over that window's descriptors).
A query's distance to a reference is the smallest over the R x R pairs of their vectors. All
references' vectors go into one index of ``len(references) * R`` rows; every query vector asks
for its ``k * R`` nearest rows, and the first k distinct references of that union, ordered by
distance, are the answer. That is exact: a reference whose best pair is missing from its query
vector's list is beaten by ``k * R`` rows of at least k other references (``rank_by_best_pair``,
tested against a literal loop over every pair). That path serves the approximate indexes
(``faiss-hnsw``, ``faiss-ivf``); every exact index gives the same answer as the blocked search of
``best_pair_search``, which is used for them because it re-ranks k + 8 references a query in
float64 instead of the ``k * R`` rows of each of its R vectors.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from groundret.data.dataset import ImageSequence, Texture
from groundret.retrieval.index_base import RERANK_MARGIN

# float32 elements of one (query vectors, reference vectors) distance block of best_pair_search
PAIR_BLOCK_ELEMENTS = 1 << 23


def region_scale(loaded: Any, override: int | None) -> int:
    """The region scale a retrieval uses: ``override`` (--regions) where given, else the model's."""
    if override is not None:
        return int(override)
    conf = getattr(loaded.model, "conf", None)
    return int(getattr(conf, "regions", 0) or 0)


def embed_regions(texture: Texture, paths: Sequence[str], loaded: Any, scale: int, batch_size: int) -> np.ndarray:
    """(N, R, D) float32 region embeddings of ``paths`` by one texture's cnn network, cached by
    the checkpoint's digest, the texture, the paths, the preprocessing and the scale."""
    import torch

    from groundret.cache import cached_arrays, make_key
    from groundret.data.images import digest_paths, preprocessing, texture_images
    from groundret.models.dense_cnn import region_windows

    paths = list(paths)
    net = loaded.model
    regions = len(region_windows(64, 64, scale))

    def run() -> dict[str, np.ndarray]:
        store = texture_images(texture, loaded.input_size)
        pixels = store.pixels[store.rows(paths)]
        out = np.empty((len(paths), regions, net.embedding_dim), np.float32)
        net.eval()
        with torch.inference_mode():
            for start in range(0, len(paths), batch_size):
                x = torch.from_numpy(np.ascontiguousarray(pixels[start:start + batch_size])).unsqueeze(1)
                out[start:start + len(x)] = net.region_embeddings(x.float().mul_(1.0 / 255.0), scale).numpy()
        return {"embeddings": out}

    if not paths:
        return np.zeros((0, regions, net.embedding_dim), np.float32)
    key = make_key(kind="dml-region-embeddings", checkpoint=loaded.digest, texture=texture.fingerprint(),
                   paths=digest_paths(paths), prep=preprocessing(loaded.input_size), scale=int(scale))
    return cached_arrays("embeddings", key, run)["embeddings"]


def rank_by_best_pair(dist: np.ndarray, idx: np.ndarray, owner: np.ndarray, regions: int,
                      k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-vector neighbour lists -> the k best references per query by their best pair.

    Args:
        dist, idx: (Q * R, m) distances and rows of each query vector's m nearest reference
            vectors, a query's R vectors consecutive.
        owner: (rows,) the reference of each row.
        regions: R.
    Returns:
        (Q, k) reference indices and (Q, k) distances, best first (ties: the earlier query
        vector, then the earlier list position).
    """
    from groundret.models.netvlad import first_distinct

    q = len(dist) // regions
    if q == 0:
        return np.zeros((0, k), np.int64), np.zeros((0, k), np.float64)
    dist = np.asarray(dist).reshape(q, -1)
    idx = np.asarray(idx).reshape(q, -1)
    order = np.argsort(dist, axis=1, kind="stable")
    refs_i, refs_d = first_distinct(owner, np.take_along_axis(idx, order, 1), np.take_along_axis(dist, order, 1), k)
    return refs_i, refs_d


def best_pair_search(refs: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k references nearest each query by their best pair of vectors, exactly.

    Args:
        refs: (N, R, D) the references' vectors (float32, or float16 values: exact over them).
        queries: (Q, R', D) the queries' vectors.
    Returns:
        (Q, k') reference indices and (Q, k') float64 best-pair L2 distances, best first, ties to
        the lower index; k' = min(k, N).

    A float32 product of each query's vectors with blocks of whole references (centred on the
    references' mean, as ``BruteIndex``) gives every reference's best pair approximately; the
    k + ``RERANK_MARGIN`` best by it are recomputed in float64 over all their pairs.
    """
    n, r, dim = refs.shape
    k = min(int(k), n)
    q_count = len(queries)
    if q_count == 0 or k <= 0:
        return np.zeros((q_count, max(k, 0)), np.int64), np.zeros((q_count, max(k, 0)))
    flat = np.asarray(refs, np.float32).reshape(n * r, dim)
    mean = flat.mean(axis=0, dtype=np.float64).astype(np.float32)
    centred = flat - mean
    norms = np.einsum("rd,rd->r", centred, centred)
    keep = min(n, k + RERANK_MARGIN)
    per_block = max(1, PAIR_BLOCK_ELEMENTS // max(1, queries.shape[1] * r))
    out_i, out_d = np.empty((q_count, k), np.int64), np.empty((q_count, k))
    approx = np.empty(n, np.float32)
    for qi in range(q_count):
        qv = np.asarray(queries[qi], np.float32) - mean                   # (R', D)
        q_norms = np.einsum("rd,rd->r", qv, qv)[:, None]
        for a in range(0, n, per_block):
            b = min(n, a + per_block)
            d = qv @ centred[a * r:b * r].T                              # (R', (b - a) R)
            d *= -2.0
            d += norms[None, a * r:b * r]
            d += q_norms
            approx[a:b] = d.reshape(len(qv), b - a, r).min(axis=(0, 2))
        cand = np.arange(n) if keep == n else np.argpartition(approx, keep - 1)[:keep]
        exact_q = np.asarray(queries[qi], np.float64)                      # (R', D)
        rows = np.asarray(refs[cand], np.float64).reshape(len(cand) * r, dim)
        sq = (exact_q * exact_q).sum(1)[:, None] + (rows * rows).sum(1)[None, :] - 2.0 * (exact_q @ rows.T)
        best = np.sqrt(np.maximum(sq.reshape(len(exact_q), len(cand), r).min(axis=(0, 2)), 0.0))
        order = np.lexsort((cand, best))[:k]
        out_i[qi], out_d[qi] = cand[order], best[order]
    return out_i, out_d


class RegionSearch:
    """The best-pair search over references' region vectors, for batch and one-image retrieval.

    ``refs`` (N, R, D); ``storage`` the vectors' stored precision ("float16": exact over those
    values). An exact index name gets ``best_pair_search``; an approximate one is built over the
    N x R rows and ranked by ``rank_by_best_pair``.
    """

    def __init__(self, refs: np.ndarray, index_name: str, storage: str = "float32") -> None:
        from groundret.retrieval.index import EXACT_INDEXES
        from groundret.retrieval.methods.dml_compact import projected_index

        self.n, self.regions, dim = refs.shape
        self.index = None
        if index_name in EXACT_INDEXES:
            self.refs = refs.astype(np.float16) if storage == "float16" else refs
        else:
            self.index = projected_index(index_name, np.ascontiguousarray(refs.reshape(-1, dim)), storage)
            self.owner = np.repeat(np.arange(self.n, dtype=np.int64), self.regions)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, R, D) query vectors -> (Q, k) reference indices and (Q, k) distances, best first."""
        if self.index is None:
            return best_pair_search(self.refs, queries, k)
        dist, idx = self.index.search(queries.reshape(-1, queries.shape[-1]), min(self.n * self.regions, k * self.regions))
        return rank_by_best_pair(dist, idx, self.owner, self.regions, k)


def retrieve_regions(texture: Texture, sequences: list[ImageSequence], k: int, loaded: Any, index_name: str,
                     batch: int, scale: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """As ``dml.retrieve_texture`` with region vectors: {sequence: (dist (Q, k), idx (Q, k))}.
    A compact-embedding model (``groundret project``) projects every region vector with its
    texture's projection (fitted on whole-image and window vectors) and keeps its storage."""
    proj = None if loaded.projection is None else loaded.projection.for_texture(texture.name, loaded.path)

    def vectors(paths: Sequence[str]) -> np.ndarray:
        emb = embed_regions(texture, paths, loaded, scale, batch)
        if proj is None:
            return emb
        flat = np.ascontiguousarray(proj.apply(emb.reshape(-1, emb.shape[-1])), dtype=np.float32)
        return flat.reshape(len(emb), emb.shape[1], flat.shape[-1])

    search = RegionSearch(vectors(texture.database.paths), index_name,
                          "float32" if proj is None else loaded.projection.storage)
    out = {}
    for seq in sequences:
        refs_i, refs_d = search.search(vectors(seq.paths), k)
        out[seq.name] = (refs_d, refs_i)
    return out
