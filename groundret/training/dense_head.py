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


def fit_head(net: Any, tds: "DenseData | list[DenseData]", conf: DenseConf, rng: np.random.Generator) -> Any:
    """Fit the head to the trunk's descriptors, in place: k-means centroids of the references'
    descriptors, the sharpness that makes the nearest centroid 100 times as likely as the second
    on the median descriptor, and the least-squares scale of the distances to ``1 - o``.

    ``tds``: one floor's inputs, or several (a model for every floor: the descriptors of all
    their references pooled, ``FIT_REFERENCES`` shared among them, and one scale over all of
    their pairs). Returns the references' embeddings under the fitted head, (R, K * dim) float32
    (a list of them, one a floor, where ``tds`` is a list), so that the validation after it need
    not embed them again."""
    import math

    import torch

    many = isinstance(tds, list)
    floors = tds if many else [tds]
    was = net.training
    net.eval()
    per_floor = max(1, FIT_REFERENCES // len(floors))
    with torch.inference_mode():
        chunks = []
        for td in floors:
            fit_refs = td.ref_rows[_evenly(len(td.ref_rows), per_floor)]
            chunks += [net.dense(_tensor(td.pixels[fit_refs[s:s + 32]])).flatten(2).transpose(1, 2).reshape(-1, conf.dim)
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
        ref_embs, d0s, ovs = [], [], []
        for td in floors:
            queries = _evenly(len(td.query_rows), max(1, FIT_QUERIES // len(floors)))
            ref_embs.append(embed(net, td.pixels[td.ref_rows]))
            d0s.append(torch.cdist(torch.from_numpy(embed(net, td.pixels[td.query_rows[queries]])),
                                   torch.from_numpy(ref_embs[-1])).flatten())
            ovs.append(torch.from_numpy(td.overlap[queries]).flatten())
        before = float(head.log_scale.detach())
        head.log_scale.fill_(least_squares_log_scale(torch.cat(d0s), torch.cat(ovs), conf.positive_weight))
    net.train(was)
    # the scale multiplies every embedding alike (the head's last factor): rescaled, not recomputed
    factor = np.float32(math.exp(float(head.log_scale.detach()) - before))
    out = [e * factor for e in ref_embs]
    return out if many else out[0]


def validate(net: Any, td: DenseData, k: int, ref_emb: np.ndarray | None = None) -> dict:
    """R_0@k, R_20@k and failures of the held-out images against the references (``ref_emb``:
    their embeddings under the model as it is, if at hand)."""
    refs = embed(net, td.pixels[td.ref_rows]) if ref_emb is None else ref_emb
    return _recall0(embed(net, td.pixels[td.val_rows]), refs, td.val_overlap, k)


def validate_floors(net: Any, tds: list[DenseData], names: list[str], ks: list[int],
                    ref_embs: list[np.ndarray] | None = None) -> dict:
    """``validate`` of one floor as it is; of several, the mean R_0@k and R_20@k over the floors
    with held-out images, their failures and queries summed, and each floor's under ``floors``."""
    per = {name: validate(net, td, k, None if ref_embs is None else ref_embs[i])
           for i, (name, td, k) in enumerate(zip(names, tds, ks)) if len(td.val_rows)}
    if len(tds) == 1:
        return next(iter(per.values()))
    return {"R0": float(np.mean([v["R0"] for v in per.values()])), "R20": float(np.nanmean([v["R20"] for v in per.values()])),
            "failures": int(sum(v["failures"] for v in per.values())), "queries": int(sum(v["queries"] for v in per.values())),
            "k": -1, "floors": per}
