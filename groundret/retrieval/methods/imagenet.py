"""The plain-CNN baseline (``retrieve --method imagenet``): a backbone never trained on ground images.

Each image (gray, downscaled as for the DML model) goes through the backbone's convolutions
and global average pooling; the pooled activations (B, F), L2-normalised as is usual for
off-the-shelf global descriptors, are compared by L2 distance. With ``--imagenet-weights FILE``
(a local torchvision ImageNet state dict) this is the classic "ImageNet features" baseline;
without it the network is randomly initialised (seeded by ``--seed``) and the retrievals
are labelled "untrained" everywhere they are reported. Nothing is ever downloaded.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundret.data.dataset import ImageSequence, Texture
from groundret.errors import InputError

DEFAULT_BACKBONE = "resnet18"
CNN_VERSION = 1  # part of the feature cache key


@dataclass(frozen=True)
class Options:
    """The ``--imagenet-*`` options (``arg``: the option's argparse name) and the shared ``--seed``."""

    backbone: str = field(default=DEFAULT_BACKBONE, metadata={"arg": "imagenet_backbone"})
    weights: Path | None = field(default=None, metadata={"arg": "imagenet_weights"})  # None: untrained
    input_width: int | None = field(default=None, metadata={"arg": "imagenet_input_width"})
    seed: int = 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--imagenet-backbone", default=DEFAULT_BACKBONE,
                        help="backbone of groundret.models.backbones.BACKBONES (default resnet18)")
    parser.add_argument("--imagenet-weights", type=Path, default=None, metavar="FILE",
                        help="local ImageNet weights (torchvision state dict); without it the network is untrained")
    parser.add_argument("--imagenet-input-width", type=int, default=None, metavar="W",
                        help="input width in pixels, height by the images' aspect ratio (default: the backbone's)")


def _settings(options: Options) -> dict:
    from groundret.models.backbones import get_spec

    backbone = options.backbone
    get_spec(backbone)  # unknown name -> InputError
    weights = options.weights
    if weights is not None and not Path(weights).is_file():
        raise InputError(weights, "weights file not found (weights are only read from a local file; nothing is downloaded)")
    width = options.input_width
    if width is not None and width < 16:
        raise InputError(None, f"--imagenet-input-width must be at least 16, got {width}")
    return {"backbone": backbone, "weights": None if weights is None else str(weights),
            "input_width": width, "seed": int(options.seed or 0)}


def label(settings: dict) -> str:
    if settings["weights"] is None:
        return f"imagenet (untrained {settings['backbone']})"
    return f"imagenet ({settings['backbone']}, {Path(settings['weights']).name})"


def describe(options: Options) -> dict:
    from groundret.cache import file_digest

    s = _settings(options)
    return {"label": label(s), "imagenet": {**s, "pretrained": s["weights"] is not None,
            "weights_sha256": file_digest(s["weights"]) if s["weights"] else None}}


def _input_size(settings: dict, image_size: tuple[int, int]) -> tuple[int, int]:
    from groundret.models.backbones import default_input_size

    w, h = default_input_size(settings["backbone"], image_size)
    if settings["input_width"]:
        w = int(settings["input_width"])
        h = max(16, int(round(w * image_size[1] / image_size[0])))
    return w, h


def texture_descriptors(texture: Texture, settings: dict, paths: list[str], batch: int = 32) -> np.ndarray:
    """Pooled, L2-normalised activations (N, F) float32 of the images ``paths`` (cached)."""
    from groundret.cache import cached_arrays, file_digest, make_key
    from groundret.data.images import preprocessing

    size = _input_size(settings, texture.image_size)
    digest = file_digest(settings["weights"]) if settings["weights"] else None
    key = make_key(kind="cnn-features", version=CNN_VERSION, texture=texture.files_fingerprint(paths), paths=list(paths),
                   backbone=settings["backbone"], weights=digest, seed=settings["seed"], prep=preprocessing(size))

    def compute() -> dict[str, np.ndarray]:
        import cv2
        import torch

        from groundret.models.backbones import build_model

        with torch.random.fork_rng(devices=[]):  # seed the random init without touching global state
            torch.manual_seed(settings["seed"])
            model = build_model(settings["backbone"], weights=settings["weights"])
        model.eval()
        out = []
        with torch.inference_mode():
            for start in range(0, len(paths), batch):
                pixels = np.stack([cv2.resize(texture.load_image(p), size, interpolation=cv2.INTER_AREA)
                                   for p in paths[start:start + batch]])
                x = torch.from_numpy(pixels).unsqueeze(1)
                out.append(model.features(x.float().mul_(1.0 / 255.0)).numpy().astype(np.float32))
        feats = np.concatenate(out) if out else np.zeros((0, 1), np.float32)
        norms = np.linalg.norm(feats, axis=1, keepdims=True)
        return {"features": feats / np.where(norms > 0, norms, 1.0)}

    return cached_arrays("cnn-features", key, compute)["features"]


def retrieve_texture(texture: Texture, sequences: list[ImageSequence], k: int, options: Options) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    from groundret.nn.index import build_index

    settings = _settings(options)
    # One pass (one model build) over the references and every requested query.
    paths = list(dict.fromkeys(list(texture.database.paths) + [p for seq in sequences for p in seq.paths]))
    feats = texture_descriptors(texture, settings, paths)
    row = {p: i for i, p in enumerate(paths)}
    refs = feats[[row[p] for p in texture.database.paths]]
    index = build_index("brute", refs)
    out = {}
    for seq in sequences:
        queries = feats[[row[p] for p in seq.paths]] if len(seq) else np.zeros((0, refs.shape[1]), np.float32)
        dist, idx = index.search(queries, k)
        out[seq.name] = (dist.astype(np.float64), idx.astype(np.int64))
    return out
