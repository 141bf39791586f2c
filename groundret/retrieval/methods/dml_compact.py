"""DML retrieval with a compact-embedding model (a checkpoint with a ``groundret project`` block).

References and queries are embedded a chunk at a time and projected at once
(``groundret.retrieval.embed.embed_texture`` with a transform), so the full embeddings are
never held: memory grows with the compact size, R x d (x V variants for NetVLAD), not R x D.
``storage`` float16: the reference vectors are kept as float16 (the cache and the index:
``brute`` becomes ``brute-fp16``; another index gets the float16 values as float32); ``pq``:
the references are searched as their product-quantiser reconstructions (``Projection.stored``).
NetVLAD: every reference has V projected vectors (sharp + blurred), with the variant penalties
refitted in the projected space; the search is ``groundret.models.netvlad``'s, unchanged.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from groundret.data.dataset import ImageSequence, Texture


def describe_projection(path: Path) -> dict:
    """Retrieval metadata of a projected model ({} for a full-embedding one)."""
    from groundret.models.checkpoint import read_checkpoint

    conf = read_checkpoint(path).get("projection_config")
    if conf is None:
        return {}
    dims = sorted({int(e["dims"]) for e in conf["entries"].values()})
    return {"projection": {"format": conf["format"], "storage": conf["storage"], "scope": conf["scope"], "dims": dims}}


def projected_embeddings(texture: Texture, paths: list[str], loaded: Any, batch: int, blur_sigma: float = 0.0,
                         store: bool = False) -> np.ndarray:
    """(N, d) projected embeddings of ``paths``; where ``store``, as the model stores references
    (float16 values, or product-quantiser reconstructions)."""
    from groundret.cache import make_key
    from groundret.retrieval.embed import embed_texture

    proj = loaded.projection.for_texture(texture.name, loaded.path)
    dtype = np.float16 if store and loaded.projection.storage == "float16" else np.float32
    key = make_key(dims=proj.dims, blocks=proj.blocks, digest=loaded.digest, scope=loaded.projection.scope)
    out = embed_texture(texture, paths, loaded, batch, blur_sigma=blur_sigma, transform=proj.apply,
                        transform_key=key, dtype=dtype)
    return proj.stored(out) if store else out


def projected_index(index_name: str, refs: np.ndarray, storage: str) -> Any:
    """The index of projected reference vectors: float16 storage keeps float16 values."""
    from groundret.nn.index import build_index

    if storage == "float16":
        refs = np.asarray(refs, np.float16)
        if index_name == "brute":
            return build_index("brute-fp16", refs)
        refs = refs.astype(np.float32)
    return build_index(index_name, refs)


def retrieve_projected(texture: Texture, sequences: list[ImageSequence], k: int, loaded: Any, index_name: str,
                       batch: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """As ``dml.retrieve_texture`` over the projected embeddings: {sequence: (dist (Q, k), idx (Q, k))}."""
    storage = loaded.projection.storage
    refs_paths = list(texture.database.paths)
    if not loaded.on_local_features:
        index = projected_index(index_name, projected_embeddings(texture, refs_paths, loaded, batch, store=True), storage)
        out = {}
        for seq in sequences:
            dist, idx = index.search(projected_embeddings(texture, list(seq.paths), loaded, batch), k)
            out[seq.name] = (dist.astype(np.float64), idx.astype(np.int64))
        return out
    from groundret.models.netvlad import augmented_references, query_vectors
    from groundret.ranking import first_distinct

    proj = loaded.projection.for_texture(texture.name, loaded.path)
    conf = loaded.model.conf
    variants = [projected_embeddings(texture, refs_paths, loaded, batch, store=True)]
    variants += [projected_embeddings(texture, refs_paths, loaded, batch, blur_sigma=s, store=True) for s in conf.reference_blur]
    penalty = proj.penalty if proj.penalty is not None else loaded.model.head(texture.name, loaded.path).variant_penalty.numpy()
    refs, owner = augmented_references([v.astype(np.float32) for v in variants], penalty)
    index = projected_index(index_name, refs, storage)
    wide = min(len(refs), conf.variants * k)
    out = {}
    for seq in sequences:
        queries = query_vectors(projected_embeddings(texture, list(seq.paths), loaded, batch))
        dist, idx = index.search(queries, wide)
        refs_i, refs_d = first_distinct(owner, idx, dist, k)
        out[seq.name] = (refs_d, refs_i)
    return out
