"""The random baseline: k references drawn without replacement, seeded per texture and query."""
from __future__ import annotations

import argparse
import zlib
from dataclasses import dataclass

import numpy as np

from groundret.data.dataset import ImageSequence, Texture


@dataclass(frozen=True)
class Options:
    seed: int = 0  # the shared --seed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    pass  # uses the shared --seed


def describe(options: Options) -> dict:
    return {"seed": options.seed}


def retrieve_texture(texture: Texture, sequences: list[ImageSequence], k: int, options: Options) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    n = len(texture.database)
    out = {}
    for seq in sequences:
        rng = np.random.default_rng([options.seed, zlib.crc32(f"{texture.name}/{seq.name}".encode())])
        idx = np.stack([rng.permutation(n)[:k] for _ in seq.paths]) if len(seq) else np.zeros((0, k), np.int64)
        # Distance = rank / k: monotone in rank, as the TSV requires.
        dist = np.broadcast_to(np.arange(1, idx.shape[1] + 1) / max(k, 1), idx.shape).astype(np.float64)
        out[seq.name] = (dist.copy(), idx.astype(np.int64))
    return out
