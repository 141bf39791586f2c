"""The head of the cnn family fitted to its trunk, and held-out validation (``groundret.training.dense``).

``fit_head`` sets the NetVLAD head from the trunk's descriptors (k-means centroids, sharpness,
least-squares scale); ``validate`` measures R_0@k of the held-out images; ``embed`` turns
images into embeddings without autograd.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from groundret.models.dense_cnn import DenseConf, DenseNetVlad
from groundret.training.dense_data import DenseData
from groundret.training.netvlad import _recall0, kmeans_centroids, least_squares_log_scale

KMEANS_SAMPLE = 40_000  # descriptors drawn for the head's k-means
# A head fit reads these many references' descriptors (evenly spaced; 1,200 descriptors an image
# at 160x120, so 256 images hold several times KMEANS_SAMPLE) and fits its scale on these many
# training images: at the paper's 2,025-4,096 references a fit over all of them (and validation
# embedding the map again) took a large part of a texture's share of a 20-minute run on 2 cores.
# Maps this small or smaller use every image, as before.
FIT_REFERENCES = 256
FIT_QUERIES = 1_024


def _tensor(pixels: np.ndarray) -> Any:
    import torch

    return torch.from_numpy(np.ascontiguousarray(pixels)).unsqueeze(1).float().mul_(1.0 / 255.0)


def embed(net: Any, pixels: np.ndarray, batch: int = 32) -> np.ndarray:
    """(N, h, w) uint8 -> (N, K * dim) float32 embeddings, eval mode, no autograd."""
    import torch

    out = np.empty((len(pixels), net.embedding_dim), np.float32)
    was = net.training
    net.eval()
    with torch.inference_mode():
        for s in range(0, len(pixels), batch):
            out[s:s + batch] = net(_tensor(pixels[s:s + batch])).numpy()
    net.train(was)
    return out


def initial_model(td: DenseData, conf: DenseConf, rng: np.random.Generator) -> Any:
    """The untrained model: seeded trunk, then ``fit_head``."""
    return _initial_model_and_refs(td, conf, rng)[0]


def _initial_model_and_refs(td: DenseData, conf: DenseConf, rng: np.random.Generator) -> tuple[Any, np.ndarray]:
    import torch

    torch.manual_seed(conf.seed)
    net = DenseNetVlad(conf)
    return net, fit_head(net, td, conf, rng)


def _evenly(n: int, most: int) -> np.ndarray:
    """At most ``most`` of the indices 0..n-1, evenly spaced (all of them when n <= most)."""
    return np.arange(n) if n <= most else np.unique(np.linspace(0, n - 1, most).round().astype(int))


def fit_head(net: Any, td: DenseData, conf: DenseConf, rng: np.random.Generator) -> np.ndarray:
    """Fit the head to the trunk's descriptors, in place: k-means centroids of the references'
    descriptors, the sharpness that makes the nearest centroid 100 times as likely as the second
    on the median descriptor, and the least-squares scale of the distances to ``1 - o``.
    Returns the references' embeddings under the fitted head, (R, K * dim) float32, so that the
    validation after it need not embed them again."""
    import math

    import torch

    was = net.training
    net.eval()
    fit_refs = td.ref_rows[_evenly(len(td.ref_rows), FIT_REFERENCES)]
    with torch.inference_mode():
        chunks = [net.dense(_tensor(td.pixels[fit_refs[s:s + 32]])).flatten(2).transpose(1, 2).reshape(-1, conf.dim)
                  for s in range(0, len(fit_refs), 32)]
    desc = torch.cat(chunks).numpy()
    desc = desc[rng.choice(len(desc), min(len(desc), KMEANS_SAMPLE), replace=False)]
    cent = kmeans_centroids(desc[None], np.ones((1, len(desc)), bool), conf.clusters, conf.kmeans_iters, conf.seed)
    head = net.head
    with torch.no_grad():
        head.centroids.copy_(torch.from_numpy(cent))
        alpha = conf.alpha
        if not alpha:
            d2 = torch.cdist(torch.from_numpy(desc[:5000]), head.centroids) ** 2
            two = d2.topk(2, dim=1, largest=False).values
            alpha = math.log(100.0) / max(float((two[:, 1] - two[:, 0]).median()), 1e-6)
        head.log_alpha.fill_(math.log(alpha))
        queries = _evenly(len(td.query_rows), FIT_QUERIES)
        ref_emb = embed(net, td.pixels[td.ref_rows])
        d0 = torch.cdist(torch.from_numpy(embed(net, td.pixels[td.query_rows[queries]])), torch.from_numpy(ref_emb))
        before = float(head.log_scale.detach())
        head.log_scale.fill_(least_squares_log_scale(d0, torch.from_numpy(td.overlap[queries]), conf.positive_weight))
    net.train(was)
    # the scale multiplies every embedding alike (the head's last factor): rescaled, not recomputed
    return ref_emb * np.float32(math.exp(float(head.log_scale.detach()) - before))


def validate(net: Any, td: DenseData, k: int, ref_emb: np.ndarray | None = None) -> dict:
    """R_0@k, R_20@k and failures of the held-out images against the references (``ref_emb``:
    their embeddings under the model as it is, if at hand)."""
    refs = embed(net, td.pixels[td.ref_rows]) if ref_emb is None else ref_emb
    return _recall0(embed(net, td.pixels[td.val_rows]), refs, td.val_overlap, k)
