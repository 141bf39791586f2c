"""DML on local features: a NetVLAD head over RootSIFT descriptors, trained with the overlap loss.

Why a second DML family beside the image CNNs: on these floors a place is told apart by the
exact arrangement of grains and pores, which a pooled CNN descriptor trained for minutes on
two CPU cores does not learn. The strongest detector of
such spots is already at hand, the SIFT keypoints the localization matches, so this model
learns how to aggregate them into one global embedding (Arandjelović et al., NetVLAD):

* input: the ``descriptors`` strongest SIFT descriptors of an image (the extraction the
  localization caches), as RootSIFT (L1-normalised, square root; unit L2 norm);
* a learned 128 x 128 projection of the descriptors (identity at the start), re-normalised;
* soft assignment to K centroids, ``a_k(x) = softmax_k(-alpha |x - c_k|^2)``;
* residual sums ``V_k = sum_x a_k(x) (x - c_k)``, each normalised (intra-normalisation),
  signed square root, L2 normalisation, times a learned scale ``s``:
  ``e = s V / |V|`` (K x 128 numbers), so ``d(q, r) = |e_q - e_r|`` as SPEC section 2.

One head per texture (ground maps are site-specific, as BoW's per-texture vocabulary),
started from k-means on that texture's reference descriptors (the classic VLAD), with
``s`` set by least squares so that the starting distances already fit ``1 - o`` on
average. Training then minimises the overlap loss over (training image, reference) and
(reference, reference) pairs, overlapping pairs weighted ``positive_weight`` times. The
mixed-condition training sequence (night, blur, occlusion frames) is where the head
learns what a plain vocabulary cannot: which descriptor directions survive those
conditions. The model card records validation recall before and after training.

Blurred reference variants (``reference_blur``): motion blur removes the fine keypoints
a sharp reference is described by, so each reference is also embedded from copies blurred
by a Gaussian of each sigma. The distance of a query to a reference is the smallest over
its variants, ``d^2 = min_v (|e_q - e_r,v|^2 + p_v)``, with one penalty ``p_v >= 0`` per
variant and texture fitted after training on the training images (fewest retrieval
failures, then highest R_0@k). Appending ``sqrt(p_v)`` to each reference vector and 0 to
each query makes that an ordinary nearest-neighbour search over ``V x R`` vectors
(``augmented_references``, ``query_vectors``); the first ``k`` distinct references of the
``V k`` nearest vectors are the top k. Localization still matches the sharp references.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from groundret.data.dataset import Texture
from groundret.errors import InputError
from groundret.models.local_features import FeatureConf, FeatureSet, texture_features
from groundret.models.netvlad_head import DESCRIPTOR_DIM, NetVladHead

# model name -> the local feature it aggregates (checked when a checkpoint is loaded)
LOCAL_MODELS: dict[str, str] = {"sift_netvlad": "sift"}


@dataclass(frozen=True)
class NetVladConf:
    """Everything that defines a NetVLAD model and its training.

    Attributes:
        keypoints: SIFT extraction size (the strongest n, shared with localization's cache).
        descriptors: the strongest this many of them are aggregated.
        clusters: K.
        alpha: starting assignment sharpness (300: close to hard assignment for RootSIFT).
        steps: optimisation steps per texture.
        batch_size: training images per step; references: references per step (the
            batch's overlapping ones first, the rest drawn at random).
        lr: Adam learning rate of the centroids and the projection (10 x for alpha and s).
        positive_weight: loss weight of an overlapping pair relative to a disjoint one.
        val_fraction: held-out tail of each training sequence (validation, not trained on).
        seed: k-means, batches.
    """

    keypoints: int = 1000
    descriptors: int = 500
    clusters: int = 256
    alpha: float = 300.0
    steps: int = 80
    batch_size: int = 32
    references: int = 128
    lr: float = 1e-3
    positive_weight: float = 4.0
    val_fraction: float = 0.1
    kmeans_iters: int = 25
    seed: int = 0
    reference_blur: tuple[float, ...] = (1.5,)

    def __post_init__(self) -> None:
        object.__setattr__(self, "reference_blur", tuple(float(v) for v in self.reference_blur))  # JSON gives a list

    @property
    def variants(self) -> int:
        """Embeddings per reference: the sharp image and one per blur sigma."""
        return 1 + len(self.reference_blur)

    def check(self) -> "NetVladConf":
        for name in ("keypoints", "descriptors", "clusters", "steps", "batch_size", "references", "kmeans_iters"):
            if getattr(self, name) <= 0:
                raise InputError(None, f"NetVLAD {name.replace('_', ' ')} must be positive, got {getattr(self, name)}")
        if self.descriptors > self.keypoints:
            raise InputError(None, f"NetVLAD aggregates at most the {self.keypoints} extracted keypoints, got descriptors = {self.descriptors}")
        if not (self.alpha > 0 and self.lr > 0 and self.positive_weight > 0):
            raise InputError(None, "NetVLAD alpha, lr and positive weight must be positive")
        if any(not v > 0 for v in self.reference_blur):
            raise InputError(None, f"NetVLAD reference blur sigmas must be positive, got {list(self.reference_blur)}")
        if not 0 <= self.val_fraction < 1:
            raise InputError(None, f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        return self

    def feature(self) -> FeatureConf:
        return FeatureConf("sift", self.keypoints)


# ----------------------------------------------------------------------------- the model
class NetVladModel:
    """The heads of a checkpoint, one per texture name, with their configuration."""

    def __init__(self, heads: dict[str, Any], conf: NetVladConf) -> None:
        self.heads = heads
        self.conf = conf

    @property
    def embedding_dim(self) -> int:
        return self.conf.clusters * DESCRIPTOR_DIM

    def head(self, texture: str, path: Path | None = None) -> Any:
        if texture not in self.heads:
            raise InputError(path, f"this NetVLAD model has no head for texture {texture!r} (trained on: "
                                   f"{', '.join(sorted(self.heads))}); train one with groundret train --backbone sift_netvlad")
        return self.heads[texture]

    def eval(self) -> "NetVladModel":
        """Every head in inference mode (as ``torch.nn.Module.eval``)."""
        for head in self.heads.values():
            head.eval()
        return self

    def state_dict(self) -> dict:
        return {f"{name}/{key}": value for name, head in self.heads.items() for key, value in head.state_dict().items()}

    @classmethod
    def from_state(cls, config: dict, state: dict, path: Path | None = None) -> "NetVladModel":
        try:
            conf = NetVladConf(**config["netvlad"])
            names = list(config["heads"])
            heads = {}
            for name in names:
                head = NetVladHead(conf.clusters, conf.alpha, conf.variants)
                head.load_state_dict({k.split("/", 1)[1]: v for k, v in state.items() if k.split("/", 1)[0] == name})
                heads[name] = head
        except (KeyError, TypeError, RuntimeError, IndexError) as exc:
            raise InputError(path, f"NetVLAD checkpoint does not fit its configuration ({type(exc).__name__})") from None
        return cls(heads, conf).eval()


# ----------------------------------------------------------------------------- inputs
def root_sift(desc: np.ndarray) -> np.ndarray:
    """(N, 128) SIFT -> RootSIFT float32 (L1-normalise, square root: unit L2 norm; zeros stay zero)."""
    d = np.asarray(desc, np.float32)
    d = d / (np.abs(d).sum(1, keepdims=True) + 1e-12)
    return np.sqrt(d)


def padded_descriptors(fs: FeatureSet, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The first (strongest) ``n`` RootSIFT descriptors of every image, zero-padded.

    Returns:
        descriptors (M, n, 128) float32 and mask (M, n) bool.
    """
    m = len(fs)
    x = np.zeros((m, n, DESCRIPTOR_DIM), np.float32)
    mask = np.zeros((m, n), bool)
    for i in range(m):
        d = fs.image(i)[1][:n]
        x[i, :len(d)] = root_sift(d)
        mask[i, :len(d)] = True
    return x, mask


def image_descriptors(texture: Texture, paths: Sequence[str], conf: NetVladConf,
                      blur_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Cached SIFT of ``paths`` (blurred first where ``blur_sigma`` > 0) -> ``padded_descriptors``."""
    return padded_descriptors(texture_features(texture, list(paths), conf.feature(), blur_sigma), conf.descriptors)


def embed_descriptors(head: Any, x: np.ndarray, mask: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """(M, n, 128), (M, n) -> (M, K * 128) float32 embeddings, without autograd."""
    import torch

    out = np.empty((len(x), head.embedding_dim), np.float32)
    was_training = head.training
    head.eval()
    with torch.inference_mode():
        for start in range(0, len(x), batch_size):
            stop = start + batch_size
            out[start:stop] = head(torch.from_numpy(x[start:stop]), torch.from_numpy(mask[start:stop])).numpy()
    head.train(was_training)
    return out


def embed_paths(texture: Texture, paths: Sequence[str], model: NetVladModel, path: Path | None = None,
                batch_size: int = 64, blur_sigma: float = 0.0) -> np.ndarray:
    """Embeddings (N, K * 128) of images of ``texture`` (blurred by ``blur_sigma`` first if > 0) by that texture's head."""
    head = model.head(texture.name, path)
    if not len(paths):
        return np.zeros((0, model.embedding_dim), np.float32)
    x, mask = image_descriptors(texture, paths, model.conf, blur_sigma)
    return embed_descriptors(head, x, mask, batch_size)


def augmented_references(variants: list[np.ndarray], penalty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """V embeddings (R, D) of the references -> (V R, D + 1) vectors ``[e_r,v, sqrt(p_v)]`` and
    their owners (V R,) int64 (the reference index), so that ``|[q, 0] - [e_r,v, sqrt(p_v)]|^2
    = |q - e_r,v|^2 + p_v``."""
    if len(variants) != len(penalty):
        raise ValueError(f"{len(variants)} variants but {len(penalty)} penalties")
    if not variants or len(variants[0]) == 0:
        dim = variants[0].shape[1] if variants else 0
        return np.zeros((0, dim + 1), np.float32), np.zeros(0, np.int64)
    rows = [np.hstack([v, np.full((len(v), 1), math.sqrt(max(float(p), 0.0)), np.float32)]) for v, p in zip(variants, penalty)]
    owner = np.tile(np.arange(len(variants[0]), dtype=np.int64), len(variants))
    return np.ascontiguousarray(np.concatenate(rows), dtype=np.float32), owner


def query_vectors(embeddings: np.ndarray) -> np.ndarray:
    """(Q, D) query embeddings -> (Q, D + 1) with a zero last coordinate (see ``augmented_references``)."""
    return np.ascontiguousarray(np.hstack([embeddings, np.zeros((len(embeddings), 1), np.float32)]), dtype=np.float32)


def rank_with_penalties(sq_dists: list[np.ndarray], penalty: np.ndarray, k: int) -> np.ndarray:
    """Top k (Q, k) by ``min_v (sq_dists[v] + penalty[v])`` over (Q, R) squared distances (ties: lower index)."""
    best = np.min([d + p for d, p in zip(sq_dists, penalty)], axis=0)
    return np.argsort(best, axis=1, kind="stable")[:, :k]


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A, D), (B, D) -> (A, B) float64 squared L2 distances."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T, 0.0)




def conf_with(**overrides: Any) -> NetVladConf:
    """Defaults with the given (non-None) fields replaced."""
    return replace(NetVladConf(), **{k: v for k, v in overrides.items() if v is not None})
