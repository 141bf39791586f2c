"""The overlap loss (SPEC section 2, after Sánchez-Belenguer et al.).

``L = (d(q, r) - (1 - o(q, r)))^2`` with ``d = ||e_q - e_r||_2``: the embedding distance of
a pair is trained to equal one minus its overlap, so a small distance means a large overlap.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    import torch

# Inside the square root: keeps the gradient finite for identical embeddings (d = 0).
DISTANCE_EPS = 1e-12


def pair_distance(emb_q: "torch.Tensor", emb_r: "torch.Tensor") -> "torch.Tensor":
    """L2 distances of paired embeddings: (P, D), (P, D) -> (P,)."""
    import torch

    return torch.sqrt(((emb_q - emb_r) ** 2).sum(dim=1) + DISTANCE_EPS)


def overlap_loss(emb_q: "torch.Tensor", emb_r: "torch.Tensor", overlap: "torch.Tensor", reduction: str = "mean") -> "torch.Tensor":
    """Overlap loss of P pairs.

    Args:
        emb_q: (P, D) embeddings of the query images.
        emb_r: (P, D) embeddings of the reference images.
        overlap: (P,) true overlaps o(q, r) in [0, 1].
        reduction: "mean" (scalar), "sum" (scalar) or "none" ((P,) per-pair losses).
    Returns:
        The reduced loss; a mean over zero pairs is 0 (not NaN).
    """
    if emb_q.shape != emb_r.shape or emb_q.ndim != 2 or overlap.shape != emb_q.shape[:1]:
        raise ValueError(f"shapes {tuple(emb_q.shape)}, {tuple(emb_r.shape)}, {tuple(overlap.shape)}: expected (P,D), (P,D), (P,)")
    per_pair = (pair_distance(emb_q, emb_r) - (1.0 - overlap.to(emb_q.dtype))) ** 2
    if reduction == "none":
        return per_pair
    if reduction == "sum":
        return per_pair.sum()
    if reduction == "mean":
        return per_pair.sum() / max(1, per_pair.numel())
    raise ValueError(f"unknown reduction {reduction!r}")
