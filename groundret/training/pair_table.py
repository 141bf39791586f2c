"""The CNN family's training data: every pair of every texture as rows into one image store.

``build_data`` decodes every image once (``groundret.data.images``) into one global uint8
store, builds the pair table of all textures (``groundret.training.pairs.texture_pairs``,
minus the pairs whose query is a held-out validation image) and the validation sets. The
data order is a pure function of (seed, stream position): see ``batch_ids``.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from groundret.data.dataset import Texture, load_dataset
from groundret.errors import InputError
from groundret.training.validation import ValSet, split_validation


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



def build_data(conf: dict, data: Path) -> tuple[list[Texture], "Any", PairTable, list[ValSet]]:
    """Textures, the global uint8 image store (N, h, w) torch tensor, pairs and validation sets."""
    import torch

    from groundret.data.images import texture_images
    from groundret.training.pairs import texture_pairs
    from groundret.geometry.overlap import overlap_matrix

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

