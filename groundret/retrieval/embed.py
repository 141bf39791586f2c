"""Images -> embeddings with a trained DML checkpoint, batched and cached.

Data path (kept off the critical path on purpose): every image of a texture is decoded and
downscaled once (cv2 INTER_AREA) into one ``(N, h, w) uint8`` array, cached on disk keyed
by the texture fingerprint and the preprocessing. Embedding then slices that array into
batches, converts to float on the fly and runs the model: no DataLoader, no per-image work.

Embeddings are cached keyed by the checkpoint file's SHA-256, the texture fingerprint, the
list of paths and the preprocessing, so a changed model never reuses stale embeddings.

Checkpoints are read with ``torch.load(weights_only=True)``: they hold only tensors and
plain types, the configuration as a JSON string (see ``groundret.training.train``).
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from groundret.cache import cached_arrays, file_digest, make_key
from groundret.data.dataset import Texture
from groundret.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    import torch

CHECKPOINT_FORMAT = "groundret-dml-1"
PREPROCESS_VERSION = 1  # bump when the decode/resize path changes: invalidates image caches
DEFAULT_BATCH = 256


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

    key = make_key(kind="dml-images", texture=texture.fingerprint(), paths=_digest_paths(paths), prep=preprocessing(input_size))
    return ImageStore(tuple(paths), cached_arrays("images", key, compute)["pixels"])


def _digest_paths(paths: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(paths).encode()).hexdigest()[:24]


# ----------------------------------------------------------------------------- checkpoints
@dataclass
class LoadedModel:
    """A model ready for inference, with what made it."""

    model: Any  # groundret.models.backbones.EmbeddingNet, in eval mode
    config: dict
    path: Path
    digest: str

    @property
    def on_local_features(self) -> bool:
        """A NetVLAD model (``groundret.models.netvlad``): it reads SIFT descriptors, not pixels."""
        from groundret.models.netvlad import LOCAL_MODELS

        return self.config.get("backbone") in LOCAL_MODELS

    @property
    def input_size(self) -> tuple[int, int]:
        w, h = self.config["input_size"]
        return int(w), int(h)


def read_checkpoint(path: str | Path) -> dict:
    """The raw checkpoint dict; a missing, corrupt or foreign file is an InputError."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found" if not path.exists() else "checkpoint is not a file")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, pickle of foreign objects, not a torch file at all
        raise InputError(path, f"not a readable groundret checkpoint ({type(exc).__name__})") from None
    if not isinstance(raw, dict) or raw.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not a groundret DML checkpoint (no format {CHECKPOINT_FORMAT!r})")
    try:
        raw["config"] = json.loads(raw["config"])
        raw["history"] = json.loads(raw.get("history", "{}"))
    except (KeyError, TypeError, json.JSONDecodeError):
        raise InputError(path, "checkpoint has no valid configuration") from None
    return raw


def model_from_checkpoint(raw: dict, path: Path) -> Any:
    from groundret.models.backbones import build_model
    from groundret.models.netvlad import LOCAL_MODELS, NetVladModel

    conf = raw["config"]
    if conf.get("backbone") in LOCAL_MODELS:
        return NetVladModel.from_state(conf, raw.get("model", {}), path)
    try:
        model = build_model(conf["backbone"], conf["embedding_dim"])
        model.load_state_dict(raw["model"])
    except (KeyError, RuntimeError, TypeError) as exc:
        raise InputError(path, f"checkpoint weights do not fit its configuration ({type(exc).__name__})") from None
    return model


def load_model(path: str | Path) -> LoadedModel:
    """Load a checkpoint for inference (eval mode, CPU)."""
    path = Path(path)
    raw = read_checkpoint(path)
    model = model_from_checkpoint(raw, path)
    model.eval()
    return LoadedModel(model, raw["config"], path, file_digest(path))


# ----------------------------------------------------------------------------- embedding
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
                   paths=_digest_paths(paths), prep=prep)
    return cached_arrays("embeddings", key, compute)["embeddings"]


# ----------------------------------------------------------------------------- throughput
def throughput_report(backbone: str = "smallcnn", batch_size: int = 64, input_size: tuple[int, int] | None = None,
                      repeats: int = 5, threads: int | None = None, seed: int = 0) -> dict:
    """Measure the data path against the bare model, side by side on the same batch.

    * embedding: ``model(x)`` on a ready float tensor vs ``embed_pixels`` from uint8 images;
    * training: forward + loss + backward + Adam step on ready tensors vs ``train.train_step``
      (gathering pairs from the uint8 store, augmentation, overlap recomputation included).

    Bare and pipeline runs alternate, ``repeats`` rounds. Returns seconds per batch (best of
    each), the ratio of the bests and the median of the per-round ratios (robust on a shared CPU).
    """
    import torch

    from groundret.training.losses import overlap_loss
    from groundret.models.backbones import build_model, get_spec
    from groundret.training.train import Augment, PairTable, draw_augment, make_batch, train_step

    if threads:
        torch.set_num_threads(threads)
    w, h = input_size or get_spec(backbone).input_size
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    model = build_model(backbone)
    pixels = rng.integers(0, 256, (2 * batch_size, h, w), dtype=np.uint8)

    def paired(bare, pipeline) -> tuple[float, float, float]:
        """Interleaved runs (the machine may be shared): best of each and the median per-round ratio."""
        bare(), pipeline()  # warm-up
        tb, tp = [], []
        for _ in range(repeats):
            for fn, acc in ((bare, tb), (pipeline, tp)):
                t0 = time.perf_counter()
                fn()
                acc.append(time.perf_counter() - t0)
        return min(tb), min(tp), float(np.median(np.array(tp) / np.array(tb)))

    x = torch.from_numpy(pixels[:batch_size]).unsqueeze(1).float() / 255.0
    model.eval()

    def bare_forward() -> None:
        with torch.inference_mode():
            model(x)

    t_fwd, t_embed, r_embed = paired(bare_forward, lambda: embed_pixels(model, pixels[:batch_size], batch_size))

    # Training: a synthetic pair table over the same pixels (poses: identity, full overlap).
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=1e-5)
    xq = torch.from_numpy(pixels[:batch_size]).unsqueeze(1).float() / 255.0
    xr = torch.from_numpy(pixels[batch_size:]).unsqueeze(1).float() / 255.0
    target = torch.full((batch_size,), 0.5)

    def bare_train() -> None:
        opt.zero_grad(set_to_none=True)
        e = model(torch.cat([xq, xr]))
        overlap_loss(e[:batch_size], e[batch_size:], target).backward()
        opt.step()

    eye = np.repeat(np.eye(3)[None], 2 * batch_size, axis=0)
    eye[:, 0, 2] = np.arange(2 * batch_size) * 10.0  # distinct, partly overlapping footprints
    table = PairTable(q_rows=np.arange(batch_size), r_rows=np.arange(batch_size, 2 * batch_size),
                      overlap=np.full(batch_size, 0.5), q_pose=eye[:batch_size], r_pose=eye[batch_size:],
                      image_wh=np.tile(np.array([[float(w * 5), float(h * 5)]]), (batch_size, 1)))
    aug = Augment()
    store = torch.from_numpy(pixels)
    ids = np.arange(batch_size)
    def pipeline_train() -> None:
        params = draw_augment(aug, np.random.default_rng(0), batch_size)
        train_step(model, opt, *make_batch(store, table, ids, params))

    t_bare_train, t_train, r_train = paired(bare_train, pipeline_train)
    return {"backbone": backbone, "batch_size": batch_size, "input_size": [w, h], "threads": torch.get_num_threads(),
            "forward_s": t_fwd, "embed_s": t_embed, "embed_ratio": t_embed / t_fwd, "embed_ratio_median": r_embed,
            "forward_backward_s": t_bare_train, "train_step_s": t_train, "train_ratio": t_train / t_bare_train,
            "train_ratio_median": r_train}
