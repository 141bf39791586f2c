"""Held-out validation of a model during training: which images are held out, and their recall.

Validation uses the one R_x@k of ``groundret.metrics`` (SPEC section 2) with an
exact search, at the benchmark's k (``val_k``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from groundret.data.dataset import Texture
from groundret.metrics import recall_at_k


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



def validate(model: Any, store: Any, val_sets: list[ValSet], k_conf: int | None) -> dict:
    """Mean R_0@k, R_20@k and failures over the textures' held-out queries (brute-force index)."""
    from groundret.retrieval.embed import embed_pixels
    from groundret.nn.index import build_index

    pixels = store.numpy()
    per = {}
    for vs in val_sets:
        refs = embed_pixels(model, pixels[vs.reference_rows])
        queries = embed_pixels(model, pixels[vs.query_rows])
        k = val_k(k_conf, len(refs))
        _, idx = build_index("brute", refs).search(queries, k)
        rec, fail = recall_at_k(vs.overlap, idx)
        per[vs.texture] = {"k": k, "queries": len(queries), "R0": rec[0], "R20": rec[20], "failures": fail}
    mean = {m: float(np.nanmean([p[m] for p in per.values()])) if per else float("nan") for m in ("R0", "R20")}
    return {"textures": per, "R0": mean["R0"], "R20": mean["R20"], "failures": int(sum(p["failures"] for p in per.values()))}


def val_k(k_conf: int | None, n_refs: int) -> int:
    # The benchmark's rule: the paper's k / R = 100 / 2,014 (Micro-GPS carpet), at most 100.
    k = k_conf if k_conf else min(100, max(1, round(n_refs * 100 / 2014)))
    return max(1, min(k, n_refs))

