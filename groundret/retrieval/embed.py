"""Images -> embeddings with a trained DML checkpoint, batched and cached.

Pixels come from the texture's image store (``groundret.data.images``, decoded and
downscaled once); NetVLAD models read cached SIFT descriptors instead
(``groundret.models.netvlad``). Embeddings are cached keyed by the checkpoint file's
SHA-256, the texture fingerprint, the list of paths and the preprocessing, so a changed
model never reuses stale embeddings. Checkpoints: ``groundret.models.checkpoint``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from groundret.cache import cached_arrays, make_key
from groundret.data.dataset import Texture
from groundret.data.images import digest_paths, preprocessing, texture_images
from groundret.models.checkpoint import LoadedModel, load_model

DEFAULT_BATCH = 256


def embed_pixels(model: Any, pixels: np.ndarray, batch_size: int = DEFAULT_BATCH) -> np.ndarray:
    """Embed uint8 images (N, h, w) -> (N, D) float32, in batches, without autograd."""
    import torch

    n = len(pixels)
    dim = model.embedding_dim
    out = np.empty((n, dim), np.float32)
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        for start in range(0, n, batch_size):
            x = torch.from_numpy(np.ascontiguousarray(pixels[start:start + batch_size])).unsqueeze(1)
            out[start:start + len(x)] = model(x.float().mul_(1.0 / 255.0)).numpy()
    model.train(was_training)
    return out


def embed_texture(texture: Texture, paths: Sequence[str], checkpoint: str | Path | LoadedModel,
                  batch_size: int = DEFAULT_BATCH, blur_sigma: float = 0.0) -> np.ndarray:
    """Embeddings (N, D) float32 of ``paths`` (images of ``texture``), cached.

    The cache key covers the checkpoint file digest, the texture fingerprint, the paths and
    the preprocessing. ``blur_sigma`` > 0 (NetVLAD models only): of the images blurred first
    (the reference variants of ``groundret.models.netvlad``).
    """
    loaded = checkpoint if isinstance(checkpoint, LoadedModel) else load_model(checkpoint)
    if blur_sigma > 0 and not loaded.on_local_features:
        raise ValueError("blurred variants are embedded by NetVLAD models only")
    paths = list(paths)
    if not paths:
        return np.zeros((0, int(loaded.config["embedding_dim"])), np.float32)

    if loaded.on_local_features:
        from groundret.models.netvlad import embed_paths

        def compute() -> dict[str, np.ndarray]:
            return {"embeddings": embed_paths(texture, paths, loaded.model, loaded.path, blur_sigma=blur_sigma)}

        prep = {"features": loaded.model.conf.feature().key(), "descriptors": loaded.model.conf.descriptors,
                "blur_sigma": float(blur_sigma)}
    else:
        def compute() -> dict[str, np.ndarray]:
            store = texture_images(texture, loaded.input_size)
            return {"embeddings": embed_pixels(loaded.model, store.pixels[store.rows(paths)], batch_size)}

        prep = preprocessing(loaded.input_size)
    key = make_key(kind="dml-embeddings", checkpoint=loaded.digest, texture=texture.fingerprint(),
                   paths=digest_paths(paths), prep=prep)
    return cached_arrays("embeddings", key, compute)["embeddings"]
