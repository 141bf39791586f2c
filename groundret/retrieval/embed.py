"""Images -> embeddings with a trained DML checkpoint, batched and cached.

Pixels come from the texture's image store (``groundret.data.images``, decoded and
downscaled once); NetVLAD models read cached SIFT descriptors instead
(``groundret.models.netvlad``). Embeddings are cached keyed by the checkpoint file's
SHA-256, the texture fingerprint, the list of paths and the preprocessing, so a changed
model never reuses stale embeddings. Checkpoints: ``groundret.models.checkpoint``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from groundret.cache import cached_arrays, make_key
from groundret.data.dataset import Texture
from groundret.data.images import digest_paths, preprocessing, texture_images
from groundret.models.checkpoint import LoadedModel, load_model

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
        key = make_key(kind="dml-embeddings", checkpoint=loaded.digest, texture=texture.fingerprint(),
                       paths=digest_paths(paths), prep=prep)
        return cached_arrays("embeddings", key, lambda: {"embeddings": full(paths)})["embeddings"]

    step = max(1, int(chunk))

    def streamed() -> dict[str, np.ndarray]:
        parts = [transform(full(paths[a:a + step])).astype(dtype) for a in range(0, len(paths), step)]
        return {"embeddings": np.concatenate(parts)}

    key = make_key(kind="dml-embeddings-projected", checkpoint=loaded.digest, texture=texture.fingerprint(),
                   paths=digest_paths(paths), prep=prep, projection=transform_key, dtype=np.dtype(dtype).name)
    return cached_arrays("embeddings", key, streamed)["embeddings"]
