"""Balanced training pairs (SPEC section 2): positives with overlap >= 0.20, negatives with 0.

A pair is (an image of a training sequence, a reference image of the same texture). For
each texture every positive is kept and as many negatives are drawn uniformly from the
zero-overlap pairs; the list is shuffled. Everything is reproducible from ``seed``.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundret.data.dataset import Dataset, Texture, load_dataset, parse_name_list
from groundret.io import atomic_write
from groundret.geometry.overlap import overlap_matrix

POSITIVE_MIN_OVERLAP = 0.20


@dataclass(frozen=True)
class PairSet:
    """Training pairs of one texture.

    Attributes:
        texture: texture name.
        query_paths: (P,) relative paths of the training-sequence images.
        reference_index: (P,) index into ``Texture.database``.
        overlap: (P,) true overlap o(query, reference) in [0, 1].
    """

    texture: str
    query_paths: np.ndarray
    reference_index: np.ndarray
    overlap: np.ndarray

    def __len__(self) -> int:
        return len(self.overlap)

    @property
    def positives(self) -> int:
        return int(np.sum(self.overlap >= POSITIVE_MIN_OVERLAP))

    @property
    def negatives(self) -> int:
        return int(np.sum(self.overlap == 0))


def training_images(texture: Texture) -> tuple[list[str], np.ndarray]:
    """Paths and poses (N, 3, 3) of every posed image of the texture's training sequences."""
    paths: list[str] = []
    poses = []
    for name in texture.train_sequences:
        seq = texture.sequences[name]
        if seq.poses is None:
            continue
        paths.extend(seq.paths)
        poses.append(seq.poses)
    return paths, (np.concatenate(poses) if poses else np.zeros((0, 3, 3)))


def texture_pairs(texture: Texture, seed: int = 0, positive_min_overlap: float = POSITIVE_MIN_OVERLAP,
                  max_positives: int | None = None) -> PairSet:
    """Balanced, shuffled pairs of one texture (empty where it has no posed training images)."""
    paths, poses = training_images(texture)
    rng = np.random.default_rng([seed, _stable_int(texture.name)])
    if not paths:
        return PairSet(texture.name, np.array([], dtype=object), np.zeros(0, np.int64), np.zeros(0))
    ov = overlap_matrix(poses, texture.database.poses, texture.image_size).tocoo()
    pos_mask = ov.data >= positive_min_overlap
    pos_q, pos_r, pos_o = ov.row[pos_mask], ov.col[pos_mask], ov.data[pos_mask]
    if max_positives is not None and len(pos_q) > max_positives:
        pick = rng.choice(len(pos_q), max_positives, replace=False)
        pos_q, pos_r, pos_o = pos_q[pick], pos_r[pick], pos_o[pick]
    n_neg = len(pos_q)
    n_refs = len(texture.database)
    touching = set(zip(ov.row.tolist(), ov.col.tolist()))
    n_zero = len(paths) * n_refs - len(touching)
    n_neg = min(n_neg, n_zero)
    neg_q = np.empty(0, np.int64)
    neg_r = np.empty(0, np.int64)
    # Rejection sampling: overlapping pairs are a small fraction of all pairs.
    while len(neg_q) < n_neg:
        want = (n_neg - len(neg_q)) * 2 + 16
        cq = rng.integers(0, len(paths), want)
        cr = rng.integers(0, n_refs, want)
        ok = np.fromiter(((a, b) not in touching for a, b in zip(cq.tolist(), cr.tolist())), bool, count=want)
        neg_q = np.concatenate([neg_q, cq[ok]])[:n_neg]
        neg_r = np.concatenate([neg_r, cr[ok]])[:n_neg]
    q = np.concatenate([pos_q, neg_q]).astype(np.int64)
    r = np.concatenate([pos_r, neg_r]).astype(np.int64)
    o = np.concatenate([pos_o, np.zeros(len(neg_q))])
    order = rng.permutation(len(q))
    return PairSet(texture.name, np.asarray(paths, dtype=object)[q[order]], r[order], o[order])


def _stable_int(text: str) -> int:
    import zlib

    return zlib.crc32(text.encode())


def dataset_pairs(dataset: Dataset, textures: list[str] | None = None, seed: int = 0, **kwargs) -> dict[str, PairSet]:
    return {t.name: texture_pairs(t, seed=seed, **kwargs) for t in dataset.select(textures)}


# ----------------------------------------------------------------------------- stage / CLI
def main(conf: dict, data: Path, out: Path | None = None) -> Path | None:
    """Count (and with ``out`` write as TSV) the balanced training pairs per texture."""
    dataset = load_dataset(data, conf.get("textures"))
    pairs = dataset_pairs(dataset, seed=conf.get("seed", 0))
    print(f"{'texture':<24} {'positives':>10} {'negatives':>10}")
    for name, ps in pairs.items():
        print(f"{name:<24} {ps.positives:>10} {ps.negatives:>10}")
    if out is None:
        return None
    with atomic_write(out) as handle:
        handle.write("texture\tquery\treference\toverlap\n")
        for name, ps in pairs.items():
            refs = dataset[name].database.paths
            for qp, ri, o in zip(ps.query_paths, ps.reference_index, ps.overlap):
                handle.write(f"{name}\t{qp}\t{refs[ri]}\t{o:.6f}\n")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the negative pairs' draw and of the shuffle (default 0)")
    parser.add_argument("--out", type=Path, help="write the pairs as TSV here")


def run(args: argparse.Namespace) -> int:
    main({"textures": parse_name_list(args.textures), "seed": args.seed}, args.data, args.out)
    return 0
