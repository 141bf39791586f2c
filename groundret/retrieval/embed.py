"""Images -> embeddings with a trained DML checkpoint, batched and cached.

Pixels come from the texture's image store (``groundret.data.images``, decoded and
downscaled once); NetVLAD models read cached SIFT descriptors instead
(``groundret.models.netvlad``). Embeddings are cached keyed by the checkpoint file's
SHA-256, the texture fingerprint, the list of paths and the preprocessing, so a changed
model never reuses stale embeddings. Checkpoints: ``groundret.models.checkpoint``.

A compact-embedding model (``groundret project``) is embedded a chunk at a time and projected
at once (``projected_embeddings``), so the full (N, D) embeddings are never held. The cnn family's
region vectors (``embed_regions``, ``compact_regions``): every image is R vectors, the whole
image's embedding and one per window of ``groundret.models.dense_cnn.region_windows``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from groundret.cache import cached_arrays, make_key
from groundret.data.dataset import Texture
from groundret.data.images import digest_paths, preprocessing, texture_images
from groundret.models.checkpoint import LoadedModel, load_model
from groundret.models.compact import CodedVectors
from groundret.models.dense_cnn import region_count

DEFAULT_BATCH = 256
STREAM_CHUNK = 512  # images embedded at a time before a projection (NetVLAD: ~350 MB of descriptors)


def embed_pixels(model: Any, pixels: np.ndarray, batch_size: int = DEFAULT_BATCH) -> np.ndarray:
    """Embed uint8 images (N, h, w) -> (N, D) float32, in batches, without autograd, on the
    device of the model's weights (a model trained on a GPU validates there)."""
    import torch

    n = len(pixels)
    dim = model.embedding_dim
    out = np.empty((n, dim), np.float32)
    first = next(iter(model.parameters()), None)
    device = first.device if first is not None else torch.device("cpu")
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        for start in range(0, n, batch_size):
            x = torch.from_numpy(np.ascontiguousarray(pixels[start:start + batch_size])).unsqueeze(1).to(device)
            out[start:start + len(x)] = model(x.float().mul_(1.0 / 255.0)).cpu().numpy()
    model.train(was_training)
    return out


def requested_device() -> Any:
    """Where a single process trains or embeds with a torch model: ``cuda`` when
    ``GROUNDRET_DEVICE=cuda`` and a GPU is there, else the CPU (torchrun picks per rank)."""
    import os

    import torch

    wanted = os.environ.get("GROUNDRET_DEVICE", "") == "cuda" and torch.cuda.is_available()
    return torch.device("cuda" if wanted else "cpu")


def embed_texture(texture: Texture, paths: Sequence[str], checkpoint: str | Path | LoadedModel,
                  batch_size: int = DEFAULT_BATCH, blur_sigma: float = 0.0,
                  transform: Callable[[np.ndarray], np.ndarray] | None = None, transform_key: Any = None,
                  chunk: int = STREAM_CHUNK, dtype: Any = np.float32) -> np.ndarray:
    """Embeddings (N, D) float32 of ``paths`` (images of ``texture``), cached.

    The cache key covers the checkpoint file digest, the texture fingerprint, the paths and
    the preprocessing. ``blur_sigma`` > 0 (NetVLAD models only): of the images blurred first
    (the reference variants of ``groundret.models.netvlad``).

    ``transform`` (a compact-embedding projection, (n, D) -> (n, d)): the images are embedded
    ``chunk`` at a time and each chunk is projected at once, so the full (N, D) embeddings are
    never held (bounded memory); the (N, d) result is cached as ``dtype`` (float16 storage),
    keyed also by ``transform_key``.
    """
    loaded = (checkpoint if isinstance(checkpoint, LoadedModel) else load_model(checkpoint)).for_texture(texture)
    if blur_sigma > 0 and not loaded.on_local_features:
        raise ValueError("blurred variants are embedded by NetVLAD models only")
    paths = list(paths)
    if not paths:
        return np.zeros((0, int(loaded.config["embedding_dim"])), np.float32)

    if loaded.on_local_features:
        from groundret.models.netvlad import embed_paths

        def full(some: list[str]) -> np.ndarray:
            return embed_paths(texture, some, loaded.model, loaded.path, blur_sigma=blur_sigma)

        prep = {"features": loaded.model.conf.feature().key(), "descriptors": loaded.model.conf.descriptors,
                "blur_sigma": float(blur_sigma)}
    else:
        def full(some: list[str]) -> np.ndarray:
            store = texture_images(texture, loaded.input_size)
            if hasattr(loaded.model, "to"):  # a torch module: an image CNN or a cnn-family texture network
                loaded.model.to(requested_device())
            return embed_pixels(loaded.model, store.pixels[store.rows(some)], batch_size)

        prep = preprocessing(loaded.input_size)
    if transform is None:
        key = make_key(kind="dml-embeddings", checkpoint=loaded.digest, texture=texture.files_fingerprint(paths),
                       paths=digest_paths(paths), prep=prep)
        return cached_arrays("embeddings", key, lambda: {"embeddings": full(paths)})["embeddings"]

    step = max(1, int(chunk))

    def streamed() -> dict[str, np.ndarray]:
        parts = [transform(full(paths[a:a + step])).astype(dtype) for a in range(0, len(paths), step)]
        return {"embeddings": np.concatenate(parts)}

    key = make_key(kind="dml-embeddings-projected", checkpoint=loaded.digest, texture=texture.files_fingerprint(paths),
                   paths=digest_paths(paths), prep=prep, projection=transform_key, dtype=np.dtype(dtype).name)
    return cached_arrays("embeddings", key, streamed)["embeddings"]


def projected_embeddings(texture: Texture, paths: list[str], loaded: Any, batch: int, blur_sigma: float = 0.0,
                         store: bool = False) -> np.ndarray:
    """(N, d) projected embeddings of ``paths``; where ``store``, as the model stores references
    (float16 values, or product-quantiser reconstructions)."""
    proj = loaded.projection.for_texture(texture.name, loaded.path)
    dtype = np.float16 if store and loaded.projection.storage == "float16" else np.float32
    key = make_key(dims=proj.dims, blocks=proj.blocks, digest=loaded.digest, scope=loaded.projection.scope)
    out = embed_texture(texture, paths, loaded, batch, blur_sigma=blur_sigma, transform=proj.apply,
                        transform_key=key, dtype=dtype)
    return proj.stored(out) if store else out


def region_batches(texture: Texture, paths: list[str], loaded: Any, scale: int, batch_size: int):
    """Yield (start, (b, R, D) float32 region embeddings) of ``paths``, ``batch_size`` images at a time."""
    import torch

    store = texture_images(texture, loaded.input_size)
    rows = store.rows(paths)
    net = loaded.model
    net.eval()
    with torch.inference_mode():
        for start in range(0, len(paths), batch_size):
            x = torch.from_numpy(np.ascontiguousarray(store.pixels[rows[start:start + batch_size]])).unsqueeze(1)
            yield start, net.region_embeddings(x.float().mul_(1.0 / 255.0), scale).numpy()


def _region_key(texture: Texture, paths: list[str], loaded: Any, scale: int, form: str) -> str:
    return make_key(kind="dml-region-embeddings", checkpoint=loaded.digest, texture=texture.files_fingerprint(paths),
                    paths=digest_paths(paths), prep=preprocessing(loaded.input_size), scale=int(scale), form=form)


def embed_regions(texture: Texture, paths: Sequence[str], loaded: Any, scale: int, batch_size: int) -> np.ndarray:
    """(N, R, D) float32 region embeddings of ``paths`` by one texture's cnn network, cached by
    the checkpoint's digest, the texture, the paths, the preprocessing and the scale."""
    paths = list(paths)
    shape = (len(paths), region_count(scale), loaded.model.embedding_dim)

    def run() -> dict[str, np.ndarray]:
        out = np.empty(shape, np.float32)
        for start, emb in region_batches(texture, paths, loaded, scale, batch_size):
            out[start:start + len(emb)] = emb
        return {"embeddings": out}

    if not paths:
        return np.zeros(shape, np.float32)
    return cached_arrays("embeddings", _region_key(texture, paths, loaded, scale, "full"), run)["embeddings"]


def compact_regions(texture: Texture, paths: Sequence[str], loaded: Any, scale: int, batch_size: int, proj: Any,
                    references: bool) -> np.ndarray:
    """(N, R, d) float32 projected region vectors of ``paths`` (a compact model, ``proj`` its
    texture's ``compact.Projection``), computed a batch of images at a time so the full (N, R, D)
    vectors are never all held, and cached in their compact form: ``references`` of a
    product-quantised model as their codes (N, R, M) uint8, returned as ``CodedVectors`` (their
    reconstructions on reading); queries and other references as the projected float32 vectors."""
    paths = list(paths)
    regions = region_count(scale)
    codes = references and proj.codebook is not None
    if not paths:
        return np.zeros((0, regions, proj.dims), np.float32)

    def run() -> dict[str, np.ndarray]:
        width = proj.codebook.shape[0] if codes else proj.dims
        out = np.empty((len(paths), regions, width), np.uint8 if codes else np.float32)
        for start, emb in region_batches(texture, paths, loaded, scale, batch_size):
            y = proj.apply(emb.reshape(-1, emb.shape[-1]))
            out[start:start + len(emb)] = (proj.encode(y) if codes else y).reshape(len(emb), regions, width)
        return {"vectors": out}

    got = cached_arrays("embeddings", _region_key(texture, paths, loaded, scale, "codes" if codes else "projected"), run)["vectors"]
    return CodedVectors(got, proj) if codes else got


def project_regions(emb: np.ndarray, proj: Any) -> np.ndarray:
    """A query's side: (N, R, D) region vectors -> (N, R, d) float32 by ``proj`` (a
    ``compact.Projection``; None: as they are), unquantised. References are stored by
    ``compact_regions``."""
    if proj is None:
        return emb
    flat = proj.apply(emb.reshape(-1, emb.shape[-1]))
    return np.ascontiguousarray(flat, dtype=np.float32).reshape(len(emb), emb.shape[1], flat.shape[-1])
