"""Stage: train the deep metric learning model with the overlap loss (``groundret train``).

Pairs: ``groundret.data.pairs.texture_pairs`` of every selected texture (one model for all of
them), minus the pairs whose query is a held-out validation image (the last
``val_fraction`` of each training sequence). The pair list of all textures is one global
table; epoch e visits it in the order ``default_rng([seed, 7, e]).permutation(P)``, so the
data order is a pure function of (seed, stream position): a checkpoint stores the position
and ``--resume`` continues with exactly the next batch.

Losses (``--loss``): ``allpairs`` (default, beyond the paper) supervises every pair of a
batch of ``batch_size`` images, built from groups of an anchor training image and
``group_size - 1`` of its positive references (``AllPairsSampler``); the overlaps of all
same-texture pairs are computed exactly from the augmented poses and the positives
(o >= 0.2) and the rest get equal total weight (``losses.allpairs_overlap_loss``). The
batch of step s is drawn from ``default_rng([seed, 13, s])``. ``pairs`` is the paper's:
``batch_size`` pairs of the pair table per step, in the order below.

Augmentation, and why the overlap stays true:

* **Flip** (probability 0.5): both images of a pair are mirrored together. Mirroring both
  about their own vertical axes is what a mirrored world would look like, ``T -> M T F``
  (``F`` flips image columns, ``M`` mirrors the map), and overlap is invariant under the
  isometry ``M``: the pair keeps its overlap exactly. Flipping only one image would pair
  two unrelated-looking patches, so it is never done.
* **Rotation** (each image independently, probability 0.5, angle uniform in +-45 degrees)
  about the image centre. Pixel ``p`` of the rotated image shows what pixel ``A^-1 p`` of
  the original showed, so its pose becomes ``T' = T A^-1``. The corners of the rotated
  frame show ground the camera never saw; they are filled with the image mean. The
  overlap target is therefore recomputed from the ground each image actually shows,
  ``V = footprint(T') ∩ footprint(T)``: ``o = area(V_q ∩ V_r) / area(V_q)`` (exact
  polygon intersection, shapely). Negatives stay exactly 0 (``V ⊂ footprint(T)``).

The randomness of batch ``s`` comes from ``default_rng([seed, 11, s])`` and is drawn for the
whole global batch before it is split among processes, so one process and several see the
same pairs with the same augmentation.

Checkpoints (``torch.save`` to a temporary file, then rename; loadable with
``weights_only=True``) hold the model, the Adam state, torch's RNG state, the step, the
stream position, a digest of the pair table (a resumed run on changed data is refused),
the configuration as a JSON string and the training history.

Multi-process: run under ``torchrun --nproc_per_node N -m groundret.cli train ...``;
each rank takes a contiguous shard of every global batch, DistributedDataParallel averages
the gradients (gloo on CPU, nccl on GPU); only rank 0 validates and writes files.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from groundret.data.dataset import Texture, load_dataset, parse_name_list
from groundret.errors import InputError
from groundret.io import atomic_path, atomic_write_json

DEFAULTS: dict[str, Any] = {
    "backbone": "smallcnn",
    "embedding_dim": None,      # backbone default
    "input_size": None,         # backbone default width, images' aspect ratio
    "weights": None,            # local ImageNet weights file for torchvision backbones
    "batch_size": 64,
    "lr": 1e-4,
    "weight_decay": 1e-5,
    "seed": 0,
    "textures": None,
    "augment": True,
    "rotate_deg": 45.0,
    "val_fraction": 0.1,
    "val_max_queries": 100,     # per texture
    "val_k": None,              # default: the paper's k / R = 100 / 2,014 applied to each map, at most 100
    "loss": "allpairs",         # "allpairs": every in-batch pair (see AllPairsSampler); "pairs": the paper's pair list
    "group_size": 4,            # allpairs: images per group (an anchor and group_size - 1 of its positives)
}
LOSSES = ("allpairs", "pairs")
# May change on --resume: they do not alter what the next step computes.
RUN_KEYS = ("steps", "minutes", "val_every", "checkpoint_every", "threads", "curve", "card")
DEFAULT_STEPS = 10_000


# ----------------------------------------------------------------------------- pair table
@dataclass
class PairTable:
    """All training pairs of all textures, rows into one global uint8 image store.

    Attributes (P pairs): q_rows, r_rows (P,) int64; overlap (P,); q_pose, r_pose (P, 3, 3);
    image_wh (P, 2) full-resolution (W, H) of the pair's texture.
    """

    q_rows: np.ndarray
    r_rows: np.ndarray
    overlap: np.ndarray
    q_pose: np.ndarray
    r_pose: np.ndarray
    image_wh: np.ndarray
    texture: np.ndarray | None = None  # (P,) texture index of each pair; not part of the digest

    def __len__(self) -> int:
        return len(self.overlap)

    def digest(self) -> str:
        h = hashlib.sha256()
        for a in (self.q_rows, self.r_rows, self.overlap, self.q_pose, self.r_pose, self.image_wh):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:24]


@dataclass
class ValSet:
    """Held-out queries of one texture: rows of queries and references, overlaps (Q, R) CSR."""

    texture: str
    query_rows: np.ndarray
    reference_rows: np.ndarray
    overlap: Any


def split_validation(texture: Texture, fraction: float, max_queries: int) -> set[str]:
    """The last ``fraction`` of each posed training sequence (at most ``max_queries`` per texture, evenly spaced)."""
    held: list[str] = []
    for name in texture.train_sequences:
        seq = texture.sequences[name]
        if seq.poses is None or len(seq) < 2:
            continue
        n_val = int(math.floor(len(seq) * fraction))
        if n_val > 0:
            held.extend(seq.paths[len(seq) - n_val:])
    if len(held) > max_queries:
        pick = np.linspace(0, len(held) - 1, max_queries).round().astype(int)
        return set(held[i] for i in np.unique(pick))
    return set(held)


def build_data(conf: dict, data: Path) -> tuple[list[Texture], "Any", PairTable, list[ValSet]]:
    """Textures, the global uint8 image store (N, h, w) torch tensor, pairs and validation sets."""
    import torch

    from groundret.retrieval.embed import texture_images
    from groundret.geometry.overlap import overlap_matrix
    from groundret.data.pairs import texture_pairs

    dataset = load_dataset(data, conf["textures"])
    textures = list(dataset.textures.values())
    size = tuple(conf["input_size"])
    stores, offsets, offset = [], [], 0
    parts = {k: [] for k in ("q_rows", "r_rows", "overlap", "q_pose", "r_pose", "image_wh", "texture")}
    val_sets: list[ValSet] = []
    for tex in textures:
        store = texture_images(tex, size)
        lookup = {p: i + offset for i, p in enumerate(store.paths)}
        held = split_validation(tex, conf["val_fraction"], conf["val_max_queries"])
        pairs = texture_pairs(tex, seed=conf["seed"])
        keep = np.fromiter((p not in held for p in pairs.query_paths), bool, count=len(pairs))
        pose_of = {}
        for name in tex.train_sequences:
            seq = tex.sequences[name]
            if seq.poses is not None:
                pose_of.update(zip(seq.paths, seq.poses))
        qp = pairs.query_paths[keep]
        parts["q_rows"].append(np.fromiter((lookup[p] for p in qp), np.int64, count=len(qp)))
        parts["r_rows"].append(np.array([lookup[tex.database.paths[i]] for i in pairs.reference_index[keep]], np.int64))
        parts["overlap"].append(pairs.overlap[keep].astype(np.float64))
        parts["q_pose"].append(np.array([pose_of[p] for p in qp]).reshape(-1, 3, 3))
        parts["r_pose"].append(tex.database.poses[pairs.reference_index[keep]].reshape(-1, 3, 3))
        parts["image_wh"].append(np.tile(np.array(tex.image_size, np.float64), (len(qp), 1)))
        parts["texture"].append(np.full(len(qp), len(stores), np.int64))
        if held:
            held_list = [p for p in store.paths if p in held]
            ov = overlap_matrix(np.array([pose_of[p] for p in held_list]), tex.database.poses, tex.image_size)
            val_sets.append(ValSet(tex.name, np.array([lookup[p] for p in held_list]),
                                   np.array([lookup[p] for p in tex.database.paths]), ov.tocsr()))
        stores.append(store.pixels)
        offsets.append(offset)
        offset += len(store.paths)
    table = PairTable(**{k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()})
    if len(table) == 0:
        raise InputError(data, "no training pairs: the selected textures have no posed training sequences")
    pixels = torch.from_numpy(np.concatenate(stores))
    return textures, pixels, table, val_sets


def batch_ids(n_pairs: int, seed: int, position: int, batch_size: int, cache: dict | None = None) -> np.ndarray:
    """Pair ids at stream positions [position, position + batch_size); epochs reshuffle."""
    cache = {} if cache is None else cache
    out = []
    pos = position
    while len(out) < batch_size:
        epoch, within = divmod(pos, n_pairs)
        if epoch not in cache:
            cache.clear()  # only the current epoch's order is kept
            cache[epoch] = np.random.default_rng([seed, 7, epoch]).permutation(n_pairs)
        take = min(batch_size - len(out), n_pairs - within)
        out.extend(cache[epoch][within:within + take].tolist())
        pos += take
    return np.asarray(out, np.int64)


# ----------------------------------------------------------------------------- augmentation
@dataclass(frozen=True)
class Augment:
    enabled: bool = True
    flip_p: float = 0.5
    rotate_p: float = 0.5
    rotate_deg: float = 45.0


@dataclass
class AugmentParams:
    """Per pair: flip (both images), rotation angles in radians of query and reference."""

    flip: np.ndarray
    angle_q: np.ndarray
    angle_r: np.ndarray

    def take(self, ids: np.ndarray) -> "AugmentParams":
        return AugmentParams(self.flip[ids], self.angle_q[ids], self.angle_r[ids])


def draw_augment(aug: Augment, rng: np.random.Generator, n: int) -> AugmentParams:
    flip = rng.random(n) < aug.flip_p
    lim = math.radians(aug.rotate_deg)
    angles = rng.uniform(-lim, lim, (2, n)) * (rng.random((2, n)) < aug.rotate_p)
    if not aug.enabled:
        return AugmentParams(np.zeros(n, bool), np.zeros(n), np.zeros(n))
    return AugmentParams(flip, angles[0], angles[1])


def augmented_pose(pose: np.ndarray, wh: np.ndarray, flip: np.ndarray, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (n, 3, 3) after flip-then-rotate: returns (flipped pose, flipped-and-rotated pose)."""
    n = len(pose)
    w, h = wh[:, 0], wh[:, 1]
    f = np.repeat(np.eye(3)[None], n, axis=0)
    f[flip, 0, 0] = -1.0
    f[flip, 0, 2] = w[flip]
    m = np.repeat(np.eye(3)[None], n, axis=0)
    m[flip, 0, 0] = -1.0
    tf = m @ pose @ f
    c, s = np.cos(angle), np.sin(angle)
    cx, cy = w / 2.0, h / 2.0
    # A^-1 = Tr(c) R(-a) Tr(-c)
    a_inv = np.zeros((n, 3, 3))
    a_inv[:, 0, 0], a_inv[:, 0, 1] = c, s
    a_inv[:, 1, 0], a_inv[:, 1, 1] = -s, c
    a_inv[:, 0, 2] = cx - (c * cx + s * cy)
    a_inv[:, 1, 2] = cy - (-s * cx + c * cy)
    a_inv[:, 2, 2] = 1.0
    return tf, tf @ a_inv


def _quads(poses: np.ndarray, wh: np.ndarray) -> np.ndarray:
    n = len(poses)
    corners = np.zeros((n, 4, 3))
    corners[:, :, 2] = 1.0
    corners[:, 1, 0] = corners[:, 2, 0] = wh[:, 0]
    corners[:, 2, 1] = corners[:, 3, 1] = wh[:, 1]
    mapped = np.einsum("nij,nkj->nki", poses, corners)
    return mapped[..., :2] / mapped[..., 2:3]


def augmented_overlap(q_pose: np.ndarray, r_pose: np.ndarray, wh: np.ndarray, p: AugmentParams) -> np.ndarray:
    """Overlap of the ground actually shown by the augmented images: (n,) in [0, 1]."""
    import shapely

    qf, qa = augmented_pose(q_pose, wh, p.flip, p.angle_q)
    rf, ra = augmented_pose(r_pose, wh, p.flip, p.angle_r)
    vq = shapely.intersection(shapely.polygons(_quads(qa, wh)), shapely.polygons(_quads(qf, wh)))
    vr = shapely.intersection(shapely.polygons(_quads(ra, wh)), shapely.polygons(_quads(rf, wh)))
    shared = shapely.area(shapely.intersection(vq, vr))
    return np.clip(shared / np.maximum(shapely.area(vq), 1e-12), 0.0, 1.0)


def warp_images(x: "Any", flip: np.ndarray, angle: np.ndarray, wh: np.ndarray) -> "Any":
    """Flip then rotate (B, 1, h, w) images about their centres; the unseen corners get the image mean.

    The rotation is by ``angle`` in full-resolution pixel coordinates (W, H = ``wh``), so it
    matches ``augmented_pose`` whatever the downscale.
    """
    import torch
    import torch.nn.functional as tf

    if flip.any():
        fl = torch.from_numpy(flip)
        x = torch.where(fl.view(-1, 1, 1, 1), x.flip(-1), x)
    rot = np.flatnonzero(angle != 0)
    if len(rot) == 0:
        return x
    c, s = np.cos(angle[rot]), np.sin(angle[rot])
    ratio = wh[rot, 1] / wh[rot, 0]  # H / W
    theta = np.zeros((len(rot), 2, 3), np.float32)
    # Output normalised coords -> input normalised coords: diag(2/W, 2/H) R(-a) diag(W/2, H/2).
    theta[:, 0, 0], theta[:, 0, 1] = c, s * ratio
    theta[:, 1, 0], theta[:, 1, 1] = -s / ratio, c
    sub = x[rot]
    mean = sub.mean(dim=(1, 2, 3), keepdim=True)
    grid = tf.affine_grid(torch.from_numpy(theta), list(sub.shape), align_corners=False)
    warped = tf.grid_sample(sub - mean, grid, mode="bilinear", padding_mode="zeros", align_corners=False) + mean
    x = x.clone()
    x[torch.from_numpy(rot)] = warped
    return x


def make_batch(store: "Any", table: PairTable, ids: np.ndarray, params: AugmentParams) -> tuple["Any", "Any"]:
    """Images (2b, 1, h, w) float [0, 1] (queries then references) and overlaps (b,) float32."""
    import torch

    rows = torch.from_numpy(np.concatenate([table.q_rows[ids], table.r_rows[ids]]))
    x = store.index_select(0, rows).unsqueeze(1).float().mul_(1.0 / 255.0)
    overlap = table.overlap[ids].copy()
    wh = np.concatenate([table.image_wh[ids], table.image_wh[ids]])
    x = warp_images(x, np.concatenate([params.flip, params.flip]), np.concatenate([params.angle_q, params.angle_r]), wh)
    rotated = (params.angle_q != 0) | (params.angle_r != 0)
    if rotated.any():
        sel = np.flatnonzero(rotated)
        overlap[sel] = augmented_overlap(table.q_pose[ids][sel], table.r_pose[ids][sel], table.image_wh[ids][sel], params.take(sel))
    return x, torch.from_numpy(overlap.astype(np.float32))


# ----------------------------------------------------------------------------- all-pairs batches
class AllPairsSampler:
    """Batches of images whose every pair is supervised (``--loss allpairs``).

    A batch is made of groups: an anchor (a training image with positives) and
    ``group_size - 1`` of its positive references (o >= 0.2), drawn from the pair table, so
    each batch holds many overlapping pairs besides the zero ones between groups. The
    overlap of every pair of the same texture is computed exactly from the (augmented)
    poses; pairs of different textures are masked out (their maps are unrelated).

    Batch ``s`` is a pure function of ``default_rng([seed, 13, s])``: exact resume needs
    only the step.
    """

    def __init__(self, table: PairTable, group_size: int = 4) -> None:
        from groundret.data.pairs import POSITIVE_MIN_OVERLAP

        rows = np.concatenate([table.q_rows, table.r_rows])
        uniq, first = np.unique(rows, return_index=True)
        n = len(table)
        poses = np.concatenate([table.q_pose, table.r_pose])
        wh = np.concatenate([table.image_wh, table.image_wh])
        tex = np.concatenate([table.texture, table.texture]) if table.texture is not None else np.zeros(2 * n, np.int64)
        self.row_index = {int(r): i for i, r in enumerate(uniq)}
        self.rows, self.pose, self.wh, self.tex = uniq, poses[first], wh[first], tex[first]
        pos = np.flatnonzero(table.overlap >= POSITIVE_MIN_OVERLAP)
        pos = pos[np.argsort(table.q_rows[pos], kind="stable")]
        self.anchors, starts = np.unique(table.q_rows[pos], return_index=True)
        self.pos_start = np.append(starts, len(pos))
        self.pos_rows = table.r_rows[pos]
        self.group_size = max(1, int(group_size))
        if len(self.anchors) == 0:
            raise InputError(None, "no positive training pairs: --loss allpairs needs overlapping images")

    def draw(self, seed: int, step: int, batch: int, aug: Augment) -> tuple[np.ndarray, AugmentParams]:
        """Store rows (B,) and their augmentation (flip per texture, rotation per image)."""
        rng = np.random.default_rng([seed, 13, step])
        out: list[int] = []
        while len(out) < batch:
            a = int(rng.integers(len(self.anchors)))
            cand = self.pos_rows[self.pos_start[a]:self.pos_start[a + 1]]
            take = min(self.group_size - 1, batch - len(out) - 1)
            out.append(int(self.anchors[a]))
            if take > 0:
                out.extend(rng.choice(cand, take, replace=len(cand) < take).tolist())
        rows = np.asarray(out, np.int64)
        idx = np.array([self.row_index[int(r)] for r in rows])
        # A flip mirrors the world: it must be shared by every image of a texture to keep overlaps true.
        flip_tex = rng.random(int(self.tex.max()) + 1) < aug.flip_p
        lim = math.radians(aug.rotate_deg)
        angle = rng.uniform(-lim, lim, len(rows)) * (rng.random(len(rows)) < aug.rotate_p)
        if not aug.enabled:
            return rows, AugmentParams(np.zeros(len(rows), bool), np.zeros(len(rows)), np.zeros(len(rows)))
        return rows, AugmentParams(flip_tex[self.tex[idx]], angle, angle)

    def overlaps(self, rows: np.ndarray, params: AugmentParams) -> tuple[np.ndarray, np.ndarray]:
        """Symmetric overlaps (B, B) of the augmented images and the same-texture mask (B, B).

        ``o_ij`` is the mean of the two directed overlaps of the ground the images actually
        show (``V = footprint(T A^-1) ∩ footprint(T)``, as ``augmented_overlap``); they are
        equal unless a rotation hid some ground.
        """
        import shapely

        idx = np.array([self.row_index[int(r)] for r in rows], np.int64)
        b = len(rows)
        wh = self.wh[idx]
        tf, ta = augmented_pose(self.pose[idx], wh, params.flip, params.angle_q)
        vis = shapely.intersection(shapely.polygons(_quads(ta, wh)), shapely.polygons(_quads(tf, wh)))
        area = np.maximum(shapely.area(vis), 1e-12)
        mask = self.tex[idx][:, None] == self.tex[idx][None, :]
        iu, ju = np.triu_indices(b, 1)
        keep = mask[iu, ju]
        iu, ju = iu[keep], ju[keep]
        shared = shapely.area(shapely.intersection(vis[iu], vis[ju]))
        o = np.zeros((b, b))
        o[iu, ju] = np.clip(0.5 * (shared / area[iu] + shared / area[ju]), 0.0, 1.0)
        o = o + o.T
        np.fill_diagonal(o, 1.0)
        return o, mask


def make_allpairs_batch(store: "Any", sampler: AllPairsSampler, rows: np.ndarray, params: AugmentParams) -> tuple["Any", "Any", "Any"]:
    """Images (B, 1, h, w) float [0, 1], overlaps (B, B) float32 and the pair mask (B, B) bool."""
    import torch

    x = store.index_select(0, torch.from_numpy(rows)).unsqueeze(1).float().mul_(1.0 / 255.0)
    wh = sampler.wh[[sampler.row_index[int(r)] for r in rows]]
    x = warp_images(x, params.flip, params.angle_q, wh)
    o, mask = sampler.overlaps(rows, params)
    return x, torch.from_numpy(o.astype(np.float32)), torch.from_numpy(mask)


def train_step_allpairs(model: "Any", optimizer: "Any", x: "Any", overlap: "Any", mask: "Any") -> float:
    """One Adam step on a batch from ``make_allpairs_batch``; returns the loss."""
    from groundret.training.losses import allpairs_overlap_loss

    optimizer.zero_grad(set_to_none=True)
    emb = model(x)
    loss = allpairs_overlap_loss(emb, overlap.to(emb.device), mask.to(emb.device))
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def train_step(model: "Any", optimizer: "Any", x: "Any", overlap: "Any") -> float:
    """One Adam step on a batch from ``make_batch``; returns the loss."""
    from groundret.training.losses import overlap_loss

    b = len(overlap)
    optimizer.zero_grad(set_to_none=True)
    emb = model(x)
    loss = overlap_loss(emb[:b], emb[b:], overlap.to(emb.device))
    loss.backward()
    optimizer.step()
    return float(loss.detach())


# ----------------------------------------------------------------------------- validation
def recall_at_k(topk: np.ndarray, overlap: Any, thresholds: tuple[int, ...] = (0, 20)) -> tuple[dict[int, float], int]:
    """SPEC R_x@k of one texture and its retrieval failures.

    Args:
        topk: (Q, k) reference indices; overlap: (Q, R) sparse overlaps (only o > 0 stored).
    Returns:
        ({x: recall}, failures); a threshold with no relevant pair gives NaN.
    """
    ov = overlap.tocsr()
    k = topk.shape[1]
    correct = {x: 0 for x in thresholds}
    available = {x: 0 for x in thresholds}
    failures = 0
    for q in range(topk.shape[0]):
        cols = ov.indices[ov.indptr[q]:ov.indptr[q + 1]]
        vals = ov.data[ov.indptr[q]:ov.indptr[q + 1]]
        hit = np.isin(cols, topk[q])
        if not np.any(hit & (vals > 0)):
            failures += 1
        for x in thresholds:
            rel = vals > 0 if x == 0 else vals >= x / 100.0
            correct[x] += int(np.sum(hit & rel))
            available[x] += min(k, int(np.sum(rel)))
    return {x: (correct[x] / available[x] if available[x] else float("nan")) for x in thresholds}, failures


def validate(model: Any, store: Any, val_sets: list[ValSet], k_conf: int | None) -> dict:
    """Mean R_0@k, R_20@k and failures over the textures' held-out queries (brute-force index)."""
    from groundret.retrieval.embed import embed_pixels
    from groundret.retrieval.index import build_index

    pixels = store.numpy()
    per = {}
    for vs in val_sets:
        refs = embed_pixels(model, pixels[vs.reference_rows])
        queries = embed_pixels(model, pixels[vs.query_rows])
        k = val_k(k_conf, len(refs))
        _, idx = build_index("brute", refs).search(queries, k)
        rec, fail = recall_at_k(idx, vs.overlap)
        per[vs.texture] = {"k": k, "queries": len(queries), "R0": rec[0], "R20": rec[20], "failures": fail}
    mean = {m: float(np.nanmean([p[m] for p in per.values()])) if per else float("nan") for m in ("R0", "R20")}
    return {"textures": per, "R0": mean["R0"], "R20": mean["R20"], "failures": int(sum(p["failures"] for p in per.values()))}


def val_k(k_conf: int | None, n_refs: int) -> int:
    # The benchmark's rule: the paper's k / R = 100 / 2,014 (Micro-GPS carpet), at most 100.
    k = k_conf if k_conf else min(100, max(1, round(n_refs * 100 / 2014)))
    return max(1, min(k, n_refs))


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, model: Any, optimizer: Any, conf: dict, step: int, position: int,
                    digest: str, elapsed: float, history: dict) -> None:
    import torch

    from groundret.retrieval.embed import CHECKPOINT_FORMAT

    state = {"format": CHECKPOINT_FORMAT, "config": json.dumps(conf), "model": model.state_dict(),
             "optimizer": optimizer.state_dict(), "rng_torch": torch.get_rng_state(), "step": int(step),
             "position": int(position), "pairs_digest": digest, "elapsed_s": float(elapsed),
             "history": json.dumps(history)}
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def write_curve(history: dict, png: Path, title: str = "") -> Path:
    """Training loss and validation recall against steps -> PNG (atomic)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    loss = np.array(history.get("loss", []), dtype=float).reshape(-1, 2)
    if len(loss):
        ax.plot(loss[:, 0], loss[:, 1], color="0.8", lw=0.6)
        win = max(1, min(50, len(loss) // 10))
        smooth = np.convolve(loss[:, 1], np.ones(win) / win, mode="valid")
        ax.plot(loss[win - 1:, 0], smooth, color="tab:gray", lw=1.2, label=f"training loss ({win}-step mean)")
    ax.set_xlabel("step")
    ax.set_ylabel("overlap loss")
    ax.set_yscale("log")
    ax2 = ax.twinx()
    val = history.get("val", [])
    if val:
        steps = [v["step"] for v in val]
        ks = sorted({v["k"] for v in val})
        ktxt = f"k={ks[0]}" if len(ks) == 1 else "k per texture"
        ax2.plot(steps, [v["R0"] for v in val], "o-", color="tab:blue", label=f"val R_0@{ktxt}")
        ax2.plot(steps, [v["R20"] for v in val], "s-", color="tab:orange", label=f"val R_20@{ktxt}")
    ax2.set_ylim(0, 1)
    ax2.set_ylabel("validation recall")
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    ax.legend(lines, labels, loc="center right", fontsize=8)
    ax.set_title(title or "DML training", fontsize=10)
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return png


# ----------------------------------------------------------------------------- main
def _distributed() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def resolve_conf(conf: dict, data: Path) -> dict:
    """Fill backbone defaults (embedding size, input size from the images' aspect ratio)."""
    from groundret.models.backbones import default_input_size, get_spec

    conf = {**DEFAULTS, **{k: v for k, v in conf.items() if v is not None}}
    spec = get_spec(conf["backbone"])
    if conf["embedding_dim"] is None:
        conf["embedding_dim"] = spec.embedding_dim
    if conf["input_size"] is None:
        dataset = load_dataset(data, conf["textures"], check_images=False)
        first = next(iter(dataset.textures.values()))
        conf["input_size"] = list(default_input_size(conf["backbone"], first.image_size))
    conf["input_size"] = [int(v) for v in conf["input_size"]]
    if conf["batch_size"] <= 0:
        raise InputError(None, f"--batch-size must be positive, got {conf['batch_size']}")
    if conf["weights"] is not None:
        conf["weights"] = str(conf["weights"])
    if conf["loss"] not in LOSSES:
        raise InputError(None, f"unknown loss {conf['loss']!r} (known: {', '.join(LOSSES)})")
    return conf


def main(conf: dict, data: Path, out: Path, resume: bool = False) -> Path:
    """Train (or continue training) and write the checkpoint ``out``.

    conf: the model/data keys of ``DEFAULTS`` (None = default) and the run keys ``steps``,
    ``minutes``, ``val_every``, ``checkpoint_every``, ``threads``, ``curve``, ``card``.
    """
    import torch

    from groundret.retrieval.embed import read_checkpoint
    from groundret.models.backbones import build_model

    run = {k: conf.get(k) for k in RUN_KEYS}
    model_conf = {k: v for k, v in conf.items() if k not in RUN_KEYS}
    rank, world = _distributed()
    if run["threads"]:
        torch.set_num_threads(int(run["threads"]))
    torch.use_deterministic_algorithms(True)
    raw = None
    if resume and out.exists():
        raw = read_checkpoint(out)
        stored = raw["config"]
        for key, value in model_conf.items():
            if value is not None and key in stored and _norm(value) != _norm(stored[key]):
                raise InputError(out, f"checkpoint was trained with {key} = {stored[key]!r}, not {value!r}; drop the option or start a new checkpoint")
        mconf = stored
    else:
        if resume and rank == 0:
            print(f"groundret: warning: {out} does not exist yet; starting a new run", file=sys.stderr)
        mconf = resolve_conf(model_conf, data)
    steps = int(run["steps"]) if run["steps"] is not None else (None if run["minutes"] is not None else DEFAULT_STEPS)
    budget = float(run["minutes"]) * 60.0 if run["minutes"] is not None else None
    val_every = int(run["val_every"] or 200)
    ckpt_every = int(run["checkpoint_every"] or val_every)

    device = torch.device("cpu")
    if world > 1:
        import torch.distributed as dist

        if torch.cuda.is_available():
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    elif torch.cuda.is_available() and os.environ.get("GROUNDRET_DEVICE", "") == "cuda":
        device = torch.device("cuda")

    textures, store, table, val_sets = build_data(mconf, data)
    digest = table.digest()
    torch.manual_seed(mconf["seed"])
    model = build_model(mconf["backbone"], mconf["embedding_dim"], mconf.get("weights")).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=mconf["lr"], weight_decay=mconf["weight_decay"])
    step, position, elapsed_before = 0, 0, 0.0
    history: dict = {"loss": [], "val": [], "pairs": len(table), "textures": [t.name for t in textures]}
    if raw is not None:
        if raw.get("pairs_digest") != digest:
            raise InputError(out, "the training pairs differ from those of the checkpoint (dataset or texture selection changed); cannot resume exactly")
        model.load_state_dict(raw["model"])
        optimizer.load_state_dict(raw["optimizer"])
        torch.set_rng_state(raw["rng_torch"])
        step, position, elapsed_before = int(raw["step"]), int(raw["position"]), float(raw["elapsed_s"])
        history = raw["history"]
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    aug = Augment(enabled=bool(mconf["augment"]), rotate_deg=float(mconf["rotate_deg"]))
    batch = int(mconf["batch_size"])
    order_cache: dict = {}
    loss_kind = mconf.get("loss", "pairs")  # checkpoints from before the option trained on pairs
    sampler = AllPairsSampler(table, int(mconf.get("group_size", 4))) if loss_kind == "allpairs" else None
    t_start = time.perf_counter()
    last_ckpt_step = step

    def checkpoint() -> None:
        nonlocal last_ckpt_step
        if rank == 0:
            save_checkpoint(out, model, optimizer, mconf, step, position, digest,
                            elapsed_before + time.perf_counter() - t_start, history)
        last_ckpt_step = step

    from tqdm import tqdm

    bar = tqdm(total=steps, initial=step, unit="step", disable=(rank != 0) or not sys.stderr.isatty(), dynamic_ncols=True)
    window_loss, window_n, window_t, window_pairs = 0.0, 0, time.perf_counter(), 0
    model.train()
    try:
        while True:
            stop = (steps is not None and step >= steps) or (budget is not None and time.perf_counter() - t_start >= budget)
            if world > 1:
                import torch.distributed as dist

                flag = torch.tensor([1 if stop else 0], device=device)
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)  # every rank stops at the same step
                stop = bool(flag.item())
            if stop:
                break
            if sampler is not None:
                ids, params = sampler.draw(mconf["seed"], step, batch, aug)
                shard = np.array_split(np.arange(len(ids)), world)[rank]  # each rank: the pairs within its shard
                x, o, m = make_allpairs_batch(store, sampler, ids[shard], params.take(shard))
                loss = train_step_allpairs(net, optimizer, x.to(device), o, m)
            else:
                ids = batch_ids(len(table), mconf["seed"], position, batch, order_cache)
                params = draw_augment(aug, np.random.default_rng([mconf["seed"], 11, step]), len(ids))
                shard = np.array_split(np.arange(len(ids)), world)[rank]
                x, o = make_batch(store, table, ids[shard], params.take(shard))
                loss = train_step(net, optimizer, x.to(device), o)
            step += 1
            position += batch
            history["loss"].append([step, loss])  # every step: the history is the same however the run was split
            window_loss, window_n, window_pairs = window_loss + loss, window_n + 1, window_pairs + len(ids)
            if step % 10 == 0 or step == steps:
                rate = window_pairs / max(time.perf_counter() - window_t, 1e-9)
                bar.set_postfix(loss=f"{window_loss / window_n:.4f}", pairs_s=f"{rate:.0f}")
                window_loss, window_n, window_t, window_pairs = 0.0, 0, time.perf_counter(), 0
            bar.update(1)
            if rank == 0 and bar.disable and step % 25 == 0:  # a log file gets a line now and then instead of a bar
                print(f"groundret train: step {step} loss {float(np.mean([l for _, l in history['loss'][-25:]])):.4f} "
                      f"{time.perf_counter() - t_start:.0f} s", file=sys.stderr, flush=True)
            if rank == 0 and step % val_every == 0 and val_sets:
                v = validate(model, store, val_sets, mconf["val_k"])
                model.train()
                ks = sorted({t["k"] for t in v["textures"].values()})
                history["val"].append({"step": step, "R0": v["R0"], "R20": v["R20"], "failures": v["failures"], "k": ks[0] if len(ks) == 1 else -1})
                recent = float(np.mean([l for _, l in history["loss"][-val_every:]]))
                print(f"groundret train: step {step} loss {recent:.4f} val R_0@k {v['R0']:.3f} R_20@k {v['R20']:.3f} "
                      f"failures {v['failures']} (k {ks}) {time.perf_counter() - t_start:.0f} s", file=sys.stderr, flush=True)
            if step % ckpt_every == 0:
                checkpoint()
    except KeyboardInterrupt:
        checkpoint()  # a stopped run keeps its progress and can --resume
        raise
    finally:
        bar.close()
    if step != last_ckpt_step or not out.exists():
        checkpoint()
    if rank == 0:
        if run["curve"]:
            write_curve(history, Path(run["curve"]), f"{mconf['backbone']} on {data.name}: {len(table)} pairs")
        if run["card"]:
            write_card(Path(run["card"]), out, mconf, history, elapsed_before + time.perf_counter() - t_start, step, data)
        print(f"groundret train: {step} steps, {(elapsed_before + time.perf_counter() - t_start) / 60:.1f} min -> {out}", file=sys.stderr)
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return out


def _norm(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def write_card(path: Path, ckpt: Path, conf: dict, history: dict, seconds: float, step: int, data: Path) -> Path:
    """The model card: command, time, data, configuration and last validation recall."""
    last = history["val"][-1] if history.get("val") else None
    card = {"checkpoint": ckpt.name, "command": "groundret train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else "",
            "training_minutes": round(seconds / 60.0, 2), "steps": step,
            # allpairs batches are images (every same-texture pair of them supervised); pairs batches are pairs
            ("images_seen" if conf.get("loss") == "allpairs" else "pairs_seen"): step * conf["batch_size"],
            "data": {"folder": str(data), "textures": history.get("textures"), "training_pairs": history.get("pairs")},
            "config": conf, "validation": last, "size_bytes": ckpt.stat().st_size if ckpt.exists() else None}
    return atomic_write_json(path, card)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from groundret.models.backbones import BACKBONES
    from groundret.models.netvlad import LOCAL_MODELS

    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    parser.add_argument("--out", type=Path, required=True, help="checkpoint file to write (and to continue with --resume)")
    parser.add_argument("--backbone", choices=list(BACKBONES) + list(LOCAL_MODELS),
                        help=f"network (default {DEFAULTS['backbone']}); sift_netvlad: a NetVLAD head per texture over "
                             "SIFT descriptors (groundret.models.netvlad)")
    parser.add_argument("--embedding-dim", type=int, help="embedding size (default: 1000 for torchvision backbones, 128 for smallcnn)")
    parser.add_argument("--input-size", help="WxH the images are downscaled to (default: backbone width, images' aspect)")
    parser.add_argument("--weights", type=Path, help="local ImageNet weights (state dict) for a torchvision backbone; never downloaded")
    parser.add_argument("--resume", action="store_true", help="continue the run stored in --out exactly where it stopped")
    parser.add_argument("--steps", type=int, help=f"stop at this total step count (default {DEFAULT_STEPS} unless --minutes)")
    parser.add_argument("--minutes", type=float, help="time budget of this invocation; stops cleanly and writes the checkpoint")
    parser.add_argument("--batch-size", type=int, help="per step, over all processes: images (allpairs) or pairs (pairs) (default 64)")
    parser.add_argument("--loss", choices=list(LOSSES), help="allpairs: overlap loss on every in-batch pair, positives and zeros balanced (default); pairs: the paper's pair list")
    parser.add_argument("--group-size", type=int, help="allpairs: an anchor and group-size - 1 of its positives per group (default 4)")
    parser.add_argument("--lr", type=float, help="Adam learning rate (default 1e-4)")
    parser.add_argument("--weight-decay", type=float, help="Adam weight decay (default 1e-5)")
    parser.add_argument("--seed", type=int, help="seed of pairs, data order, augmentation and initial weights (default 0)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all; one model for all)")
    parser.add_argument("--no-augment", action="store_true", help="no flips or rotations")
    parser.add_argument("--rotate-deg", type=float, help="rotation augmentation range +-degrees (default 45)")
    parser.add_argument("--val-every", type=int, help="validate every N steps (default 200)")
    parser.add_argument("--val-k", type=int, help="k of the validation recall (default: 100 per 2,014 references, as the benchmark)")
    parser.add_argument("--val-fraction", type=float, help="held-out tail of each training sequence (default 0.1)")
    parser.add_argument("--checkpoint-every", type=int, help="write the checkpoint every N steps (default: --val-every)")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--curve", type=Path, help="write the training curve (loss, validation recall) to this PNG")
    parser.add_argument("--card", type=Path, help="write a model card JSON (command, time, data, recall)")
    parser.add_argument("--clusters", type=int, help="sift_netvlad: NetVLAD clusters K (default 256)")
    parser.add_argument("--descriptors", type=int, help="sift_netvlad: strongest SIFT descriptors aggregated per image (default 500)")
    parser.add_argument("--reference-blur", help="sift_netvlad: comma-separated Gaussian sigmas (px) of the blurred "
                                                 "reference variants, or 'none' (default 1.5)")

# CNN-only options: refused with --backbone sift_netvlad rather than silently ignored
CNN_ONLY = ("embedding_dim", "input_size", "weights", "resume", "loss", "group_size", "weight_decay", "no_augment",
            "rotate_deg", "val_every", "val_k", "checkpoint_every", "curve")


def run_netvlad(args: argparse.Namespace) -> int:
    from groundret.models import netvlad

    for name in CNN_ONLY:
        if getattr(args, name) not in (None, False):
            raise InputError(None, f"--{name.replace('_', '-')} does not apply to --backbone {args.backbone}")
    blur = None
    if args.reference_blur is not None:
        text = args.reference_blur.strip().lower()
        try:
            blur = () if text in ("", "none") else tuple(float(v) for v in text.split(","))
        except ValueError:
            raise InputError(None, f"--reference-blur must be comma-separated numbers or 'none', got {args.reference_blur!r}") from None
    conf = netvlad.conf_with(reference_blur=blur, clusters=args.clusters, descriptors=args.descriptors, steps=args.steps,
                             batch_size=args.batch_size, lr=args.lr, seed=args.seed, val_fraction=args.val_fraction)
    command = "groundret train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else ""
    netvlad.main(conf, args.data, args.out, parse_name_list(args.textures), args.minutes, args.threads, args.card, command)
    print(args.out)
    return 0


def run(args: argparse.Namespace) -> int:
    from groundret.models.backbones import parse_size
    from groundret.models.netvlad import LOCAL_MODELS

    for name in ("steps", "batch_size", "group_size", "val_every", "checkpoint_every", "threads", "val_k", "clusters",
                 "descriptors"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise InputError(None, f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.minutes is not None and not args.minutes > 0:
        raise InputError(None, f"--minutes must be positive, got {args.minutes}")
    if args.backbone in LOCAL_MODELS:
        return run_netvlad(args)
    for name in ("clusters", "descriptors", "reference_blur"):
        if getattr(args, name) is not None:
            raise InputError(None, f"--{name.replace('_', '-')} applies only to --backbone {', '.join(LOCAL_MODELS)}")

    conf = {"backbone": args.backbone, "embedding_dim": args.embedding_dim,
            "input_size": list(parse_size(args.input_size)) if args.input_size else None,
            "weights": str(args.weights) if args.weights else None, "batch_size": args.batch_size, "lr": args.lr,
            "weight_decay": args.weight_decay, "seed": args.seed, "textures": parse_name_list(args.textures),
            "augment": False if args.no_augment else None, "rotate_deg": args.rotate_deg,
            "val_fraction": args.val_fraction, "val_k": args.val_k, "loss": args.loss, "group_size": args.group_size,
            "steps": args.steps, "minutes": args.minutes, "val_every": args.val_every,
            "checkpoint_every": args.checkpoint_every, "threads": args.threads,
            "curve": args.curve, "card": args.card}
    if args.weights is not None and not args.weights.is_file():
        raise InputError(args.weights, "weights file not found (weights are only read from a local file; nothing is downloaded)")
    main(conf, args.data, args.out, resume=args.resume)
    print(args.out)
    return 0
