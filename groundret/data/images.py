"""Images at model input size: every image of a texture decoded and downscaled once, cached.

Every image of a texture is decoded and downscaled once (cv2 INTER_AREA) into one
``(N, h, w) uint8`` array, cached on disk keyed by the texture fingerprint and the
preprocessing. Embedding and training then slice that array into batches and convert to
float on the fly: no DataLoader, no per-image work.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from groundret.cache import cached_arrays, make_key
from groundret.data.dataset import Texture

PREPROCESS_VERSION = 1  # bump when the decode/resize path changes: invalidates image caches


@dataclass
class ImageStore:
    """Every image of a texture at model input size.

    Attributes:
        paths: N relative paths (database first, then every sequence, in file order).
        pixels: (N, h, w) uint8.
    """

    paths: tuple[str, ...]
    pixels: np.ndarray

    def rows(self, paths: Sequence[str]) -> np.ndarray:
        lookup = {p: i for i, p in enumerate(self.paths)}
        return np.fromiter((lookup[p] for p in paths), np.int64, count=len(paths))


def preprocessing(input_size: tuple[int, int]) -> dict:
    """Everything about how pixels reach the model (part of every cache key)."""
    return {"input_size": [int(input_size[0]), int(input_size[1])], "gray": True, "resize": "cv2.INTER_AREA",
            "scale": "1/255", "version": PREPROCESS_VERSION}


def texture_images(texture: Texture, input_size: tuple[int, int]) -> ImageStore:
    """Decode and downscale every image of ``texture`` once (cached): see ``ImageStore``."""
    import cv2

    paths = list(texture.database.paths)
    for name in sorted(texture.sequences):
        paths.extend(p for p in texture.sequences[name].paths)
    paths = list(dict.fromkeys(paths))  # a file listed twice is decoded once
    w, h = input_size

    def compute() -> dict[str, np.ndarray]:
        out = np.empty((len(paths), h, w), np.uint8)
        for i, rel in enumerate(paths):
            img = texture.load_image(rel)
            out[i] = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        return {"pixels": out}

    key = make_key(kind="dml-images", texture=texture.fingerprint(), paths=digest_paths(paths), prep=preprocessing(input_size))
    return ImageStore(tuple(paths), cached_arrays("images", key, compute)["pixels"])


def digest_paths(paths: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(paths).encode()).hexdigest()[:24]
