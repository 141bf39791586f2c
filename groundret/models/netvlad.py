"""DML on local features: a NetVLAD head over RootSIFT descriptors, trained with the overlap loss.

Why a second DML family beside the image CNNs: on these floors a place is told apart by the
exact arrangement of grains and pores, which a pooled CNN descriptor trained for minutes on
two CPU cores does not learn (README, "The shipped CNN model"). The strongest detector of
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

import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from groundret.data.dataset import Texture, load_dataset
from groundret.errors import InputError
from groundret.models.local_features import FeatureConf, FeatureSet, texture_features
from groundret.io import atomic_path

if TYPE_CHECKING:  # pragma: no cover
    import torch

# model name -> the local feature it aggregates (checked when a checkpoint is loaded)
LOCAL_MODELS: dict[str, str] = {"sift_netvlad": "sift"}
DESCRIPTOR_DIM = 128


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
def _head_class():
    import torch
    import torch.nn.functional as F
    from torch import nn

    class NetVladHead(nn.Module):
        """One texture's head: (B, N, 128) descriptors + (B, N) mask -> (B, K * 128) embeddings."""

        def __init__(self, clusters: int, alpha: float = 300.0, variants: int = 1) -> None:
            super().__init__()
            # squared-distance penalty of each reference variant (sharp first); fitted, not trained
            self.register_buffer("variant_penalty", torch.zeros(variants))
            self.centroids = nn.Parameter(torch.zeros(clusters, DESCRIPTOR_DIM))
            self.projection = nn.Parameter(torch.eye(DESCRIPTOR_DIM))
            self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha)))
            self.log_scale = nn.Parameter(torch.tensor(0.0))

        @property
        def embedding_dim(self) -> int:
            return int(self.centroids.shape[0]) * DESCRIPTOR_DIM

        def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
            m = mask.to(x.dtype)[..., None]                                   # (B, N, 1)
            x = F.normalize(x @ self.projection, dim=-1) * m                  # (B, N, D)
            c = self.centroids                                                # (K, D)
            alpha = self.log_alpha.exp()
            logits = alpha * (2.0 * x @ c.T - (c * c).sum(1))                 # -alpha |x - c|^2 + const(x)
            assign = torch.softmax(logits, dim=-1) * m                        # (B, N, K); padding rows 0
            resid = assign.transpose(1, 2) @ x - assign.sum(1)[..., None] * c  # (B, K, D)
            v = F.normalize(resid, dim=2).flatten(1)
            v = torch.sign(v) * torch.sqrt(v.abs() + 1e-12)
            return F.normalize(v, dim=1) * self.log_scale.exp()

    return NetVladHead


def NetVladHead(clusters: int, alpha: float = 300.0, variants: int = 1):  # noqa: N802 (factory named as the class: torch imported lazily)
    return _head_class()(clusters, alpha, variants)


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


def first_distinct(owner: np.ndarray, idx: np.ndarray, dist: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Ranked vectors (Q, m) -> the first k distinct owners per query and their distances.

    ``m >= V k`` guarantees k distinct owners when every reference has V vectors.
    """
    out_i = np.empty((len(idx), k), np.int64)
    out_d = np.empty((len(idx), k), np.float64)
    for q in range(len(idx)):
        refs = owner[idx[q]]
        _, first = np.unique(refs, return_index=True)
        keep = np.sort(first)[:k]
        if len(keep) < k:
            raise ValueError(f"query {q}: only {len(keep)} distinct references among {idx.shape[1]} candidates")
        out_i[q] = refs[keep]
        out_d[q] = dist[q, keep]
    return out_i, out_d


def rank_with_penalties(sq_dists: list[np.ndarray], penalty: np.ndarray, k: int) -> np.ndarray:
    """Top k (Q, k) by ``min_v (sq_dists[v] + penalty[v])`` over (Q, R) squared distances (ties: lower index)."""
    best = np.min([d + p for d, p in zip(sq_dists, penalty)], axis=0)
    return np.argsort(best, axis=1, kind="stable")[:, :k]


# ----------------------------------------------------------------------------- training
def kmeans_centroids(x: np.ndarray, mask: np.ndarray, k: int, iters: int, seed: int) -> np.ndarray:
    """k-means (faiss) of the valid descriptors -> (k, 128) float32; fewer points than k repeat some."""
    import faiss

    pts = np.ascontiguousarray(x[mask])
    if len(pts) == 0:
        raise InputError(None, "no SIFT keypoints in the reference images: NetVLAD cannot be initialised")
    if len(pts) < k:
        pts = pts[np.random.default_rng(seed).integers(0, len(pts), k)]
    km = faiss.Kmeans(DESCRIPTOR_DIM, k, niter=iters, seed=seed, verbose=False)
    km.train(pts)
    return np.ascontiguousarray(km.centroids, np.float32)


def _recall0(queries: np.ndarray, refs: np.ndarray, overlap: Any, k: int) -> dict:
    """R_0@k, R_20@k and failures of (Q, D) query against (R, D) reference embeddings (exact search)."""
    from groundret.retrieval.index import build_index
    from groundret.training.train import recall_at_k

    _, idx = build_index("brute", refs).search(queries, min(k, len(refs)))
    rec, fail = recall_at_k(idx, overlap)
    return {"R0": rec[0], "R20": rec[20], "failures": fail, "queries": int(len(queries)), "k": int(idx.shape[1])}


def _pick_references(overlap: np.ndarray, rows: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """References of a step: those overlapping any of ``rows`` (at most n), then random others."""
    n_refs = overlap.shape[1]
    if n >= n_refs:
        return np.arange(n_refs)
    pos = np.flatnonzero((overlap[rows] > 0).any(0))
    if len(pos) > n:
        return np.sort(rng.choice(pos, n, replace=False))
    rest = np.setdiff1d(np.arange(n_refs), pos)
    return np.sort(np.concatenate([pos, rng.choice(rest, n - len(pos), replace=False)]))


@dataclass
class TrainingData:
    """One texture's training inputs (descriptors padded as ``padded_descriptors``).

    Attributes:
        xr, mr: references (R, n, 128), (R, n).
        xq, mq, overlap: loss queries, the training images then every reference, and their
            true overlaps with the references (Q, R).
        xv, mv, val_overlap: held-out validation images and their overlaps (CSR), or empty.
    """

    xr: np.ndarray
    mr: np.ndarray
    xq: np.ndarray
    mq: np.ndarray
    overlap: np.ndarray
    xv: np.ndarray
    mv: np.ndarray
    val_overlap: Any
    training_images: int


def training_data(texture: Texture, conf: NetVladConf) -> TrainingData:
    """Descriptors and overlaps of a texture's posed training sequences (minus the held-out tail)."""
    from groundret.geometry.overlap import overlap_matrix
    from groundret.training.train import split_validation

    held = split_validation(texture, conf.val_fraction, 1000)
    parts: dict[bool, tuple[list[str], list[np.ndarray]]] = {False: ([], []), True: ([], [])}
    for name in texture.train_sequences:
        seq = texture.sequences[name]
        if seq.poses is None:
            continue
        for path, pose in zip(seq.paths, seq.poses):
            parts[path in held][0].append(path)
            parts[path in held][1].append(pose)
    refs = texture.database
    size = texture.image_size

    def overlaps(poses: list[np.ndarray]):
        return overlap_matrix(np.asarray(poses, np.float64).reshape(-1, 3, 3), refs.poses, size)

    xr, mr = image_descriptors(texture, refs.paths, conf)
    xt, mt = image_descriptors(texture, parts[False][0], conf)
    xv, mv = image_descriptors(texture, parts[True][0], conf)
    ov_train = overlaps(parts[False][1]).toarray()
    ov_refs = overlap_matrix(refs.poses, refs.poses, size).toarray()
    return TrainingData(xr, mr, np.concatenate([xt, xr]), np.concatenate([mt, mr]),
                        np.concatenate([ov_train, ov_refs]).astype(np.float32), xv, mv, overlaps(parts[True][1]),
                        len(parts[False][0]))


def initial_head(td: TrainingData, conf: NetVladConf) -> Any:
    """The untrained head: k-means centroids of the references, identity projection, and the
    least-squares scale, so that the starting distances already fit ``1 - o`` on average."""
    import torch

    torch.manual_seed(conf.seed)
    head = NetVladHead(conf.clusters, conf.alpha, conf.variants)
    with torch.no_grad():
        head.centroids.copy_(torch.from_numpy(kmeans_centroids(td.xr, td.mr, conf.clusters, conf.kmeans_iters, conf.seed)))
        d0 = torch.cdist(torch.from_numpy(embed_descriptors(head, td.xq, td.mq)), torch.from_numpy(embed_descriptors(head, td.xr, td.mr)))
        o = torch.from_numpy(td.overlap)
        w = torch.where(o > 0, conf.positive_weight, 1.0)
        head.log_scale.fill_(math.log(float((w * d0 * (1 - o)).sum() / (w * d0 * d0).sum().clamp_min(1e-12))))
    head.eval()
    return head


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A, D), (B, D) -> (A, B) float64 squared L2 distances."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T, 0.0)


def _score(idx: np.ndarray, overlap: Any) -> tuple[int, float]:
    from groundret.training.train import recall_at_k

    rec, fail = recall_at_k(idx, overlap)
    return fail, float(np.nan_to_num(rec[0]))


def reference_variants(head: Any, texture: Texture, conf: NetVladConf, sharp: np.ndarray) -> list[np.ndarray]:
    """Embeddings (R, D) of the references: ``sharp`` (already embedded), then one per blur sigma."""
    out = [sharp]
    for sigma in conf.reference_blur:
        out.append(embed_descriptors(head, *image_descriptors(texture, texture.database.paths, conf, sigma)))
    return out


def fit_variant_penalties(variants: list[np.ndarray], queries: np.ndarray, overlap: Any, k: int) -> tuple[np.ndarray, dict]:
    """Penalties (V,) of the reference variants (R, D) each, fitted on (Q, D) training queries
    with their overlaps (Q, R) CSR.

    The blur variants are added one at a time (those not yet added are left out), each by a
    grid search of its penalty relative to the sharp one in ``[-0.5, 0.5] x`` the median
    squared distance (41 steps); the best has the fewest retrieval failures at k, then the
    highest R_0@k, then the smallest |penalty|. Shifted so that the smallest is 0. Without
    blur variants or training queries: zeros.
    """
    penalty = np.zeros(len(variants))
    if len(variants) == 1 or len(queries) == 0:
        return penalty.astype(np.float32), {"penalties": penalty.tolist()}
    sq = [squared_distances(queries, v) for v in variants]
    k = min(k, len(variants[0]))
    penalty[1:] = np.inf  # variants not added yet
    start = _score(rank_with_penalties(sq, penalty, k), overlap)
    grid = np.linspace(-0.5, 0.5, 41) * float(np.median(sq[0]))
    for v in range(1, len(variants)):
        best = None
        for c in grid:
            trial = penalty.copy()
            trial[v] = c
            fail, r0 = _score(rank_with_penalties(sq, trial - trial.min(), k), overlap)
            key = (-fail, r0, -abs(c))
            if best is None or key > best[0]:
                best = (key, c)
        penalty[v] = best[1]
    penalty -= penalty.min()
    fail, r0 = _score(rank_with_penalties(sq, penalty, k), overlap)
    return penalty.astype(np.float32), {"penalties": penalty.tolist(), "training_images": int(len(queries)), "k": int(k),
                                        "sharp_only": {"failures": start[0], "R0": start[1]},
                                        "with_variants": {"failures": fail, "R0": r0}}


def train_texture(texture: Texture, conf: NetVladConf, deadline: float | None = None, log=print) -> tuple[Any, dict]:
    """Initialise (``initial_head``) and train one texture's head. Returns (head, history)."""
    import torch
    from scipy import sparse

    from groundret.training.losses import cross_overlap_loss
    from groundret.training.train import val_k

    td = training_data(texture, conf)
    head = initial_head(td, conf)
    history: dict = {"texture": texture.name, "training_images": td.training_images, "references": len(td.xr), "loss": []}
    k = val_k(None, len(td.xr))
    if len(td.xv):
        history["val_start"] = _recall0(embed_descriptors(head, td.xv, td.mv), embed_descriptors(head, td.xr, td.mr),
                                        td.val_overlap, k)
    opt = torch.optim.Adam([{"params": [head.centroids, head.projection], "lr": conf.lr},
                            {"params": [head.log_alpha, head.log_scale], "lr": 10 * conf.lr}])
    rng = np.random.default_rng([conf.seed, 17])
    xq, mq, xr, mr, ov = (torch.from_numpy(a) for a in (td.xq, td.mq, td.xr, td.mr, td.overlap))
    head.train()
    step = 0
    for step in range(1, conf.steps + 1):
        rows = np.sort(rng.choice(len(xq), min(conf.batch_size, len(xq)), replace=False))
        cols = _pick_references(td.overlap, rows, conf.references, rng)
        rows_t, cols_t = torch.from_numpy(rows), torch.from_numpy(cols)
        loss = cross_overlap_loss(head(xq[rows_t], mq[rows_t]), head(xr[cols_t], mr[cols_t]), ov[rows_t][:, cols_t],
                                  conf.positive_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history["loss"].append(loss.item())
        if deadline is not None and time.monotonic() > deadline:
            break
    history["steps"] = step
    head.eval()
    # every reference variant embedded once, for the fit and the validation
    variants = reference_variants(head, texture, conf, embed_descriptors(head, td.xr, td.mr))
    n = td.training_images
    penalty, history["variant_fit"] = fit_variant_penalties(
        variants, embed_descriptors(head, td.xq[:n], td.mq[:n]), sparse.csr_matrix(td.overlap[:n]), k)
    with torch.no_grad():
        head.variant_penalty.copy_(torch.from_numpy(penalty))
    if len(td.xv):
        queries = embed_descriptors(head, td.xv, td.mv)
        history["val_end"] = _recall0(queries, variants[0], td.val_overlap, k)
        sq = [squared_distances(queries, v) for v in variants]
        fail, r0 = _score(rank_with_penalties(sq, penalty, min(k, len(td.xr))), td.val_overlap)
        history["val_variants"] = {"R0": r0, "failures": fail, "queries": int(len(queries))}
        s, e, f = history["val_start"], history["val_end"], history["val_variants"]
        log(f"train: {texture.name}: {step} steps, validation R_0@{k} {s['R0']:.3f} -> {e['R0']:.3f} "
            f"(with blurred reference variants {f['R0']:.3f}), failures {s['failures']} -> {e['failures']} "
            f"({f['failures']}) of {e['queries']} held-out images; penalties {np.round(penalty, 4).tolist()}")
    return head, history


def main(conf: NetVladConf, data: Path, out: Path, textures: list[str] | None = None, minutes: float | None = None,
         threads: int | None = None, card: Path | None = None, command: str = "") -> Path:
    """Train one head per texture of ``data`` and write the checkpoint ``out`` (atomically)."""
    import sys

    import torch

    from groundret.retrieval.embed import CHECKPOINT_FORMAT
    from groundret.io import atomic_write_json

    conf = conf.check()
    if threads:
        torch.set_num_threads(int(threads))
    dataset = load_dataset(data, textures)
    if not dataset.textures:
        raise InputError(data, "no texture folder to train on")
    start = time.monotonic()
    heads, histories = {}, {}
    names = list(dataset.textures)
    for i, name in enumerate(names):
        deadline = None if minutes is None else start + 60.0 * minutes * (i + 1) / len(names)
        heads[name], histories[name] = train_texture(dataset.textures[name], conf, deadline,
                                                     log=lambda m: print(m, file=sys.stderr))
    model = NetVladModel(heads, conf)
    config = {"backbone": "sift_netvlad", "embedding_dim": model.embedding_dim, "netvlad": asdict(conf), "heads": names}
    state = {"format": CHECKPOINT_FORMAT, "config": json.dumps(config), "model": model.state_dict(),
             "history": json.dumps(histories)}
    with atomic_path(out) as tmp:
        torch.save(state, tmp)
    seconds = time.monotonic() - start
    if card is not None:
        atomic_write_json(card, {"checkpoint": out.name, "command": command, "training_minutes": round(seconds / 60.0, 2),
                                 "data": {"folder": str(data), "textures": names}, "config": config,
                                 "validation": {n: {"start": h.get("val_start"), "end": h.get("val_end"),
                                                    "end_with_variants": h.get("val_variants"), "steps": h["steps"],
                                                    "variant_fit": h.get("variant_fit")}
                                                for n, h in histories.items()},
                                 "size_bytes": out.stat().st_size})
    return out


def conf_with(**overrides: Any) -> NetVladConf:
    """Defaults with the given (non-None) fields replaced."""
    return replace(NetVladConf(), **{k: v for k, v in overrides.items() if v is not None})
