"""The NetVLAD head: soft assignment of local descriptors to K centroids, intra-normalised
residual sums, signed square root, L2 normalisation and a learned scale. Shared by the SIFT
NetVLAD family (``groundret.models.netvlad``) and the cnn family's dense descriptors
(``groundret.models.dense_cnn``); torch is imported when a head is made."""
from __future__ import annotations

import math

DESCRIPTOR_DIM = 128  # SIFT's


def _head_class():
    import torch
    import torch.nn.functional as F
    from torch import nn

    class NetVladHead(nn.Module):
        """One texture's head: (B, N, D) descriptors + (B, N) mask -> (B, K * D) embeddings (D = ``dim``,
        128 for SIFT; the dense CNN family of ``groundret.models.dense_cnn`` uses its own)."""

        def __init__(self, clusters: int, alpha: float = 300.0, variants: int = 1, dim: int = DESCRIPTOR_DIM) -> None:
            super().__init__()
            # squared-distance penalty of each reference variant (sharp first); fitted, not trained
            self.register_buffer("variant_penalty", torch.zeros(variants))
            self.centroids = nn.Parameter(torch.zeros(clusters, dim))
            self.projection = nn.Parameter(torch.eye(dim))
            self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha)))
            self.log_scale = nn.Parameter(torch.tensor(0.0))

        @property
        def embedding_dim(self) -> int:
            return int(self.centroids.shape[0]) * int(self.centroids.shape[1])

        def forward(self, x: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
            """weight: (B, N) optional non-negative weight of each descriptor's assignments."""
            x, assign = self.assignments(x, mask, weight)
            return self.pool(x, assign)

        def assignments(self, x: torch.Tensor, mask: torch.Tensor,
                        weight: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
            """(B, N, D) descriptors, (B, N) mask (and weights) -> the projected, normalised
            descriptors (B, N, D) and their weighted soft assignments (B, N, K), padding rows 0."""
            m = mask.to(x.dtype)[..., None]                                   # (B, N, 1)
            x = F.normalize(x @ self.projection, dim=-1) * m                  # (B, N, D)
            c = self.centroids                                                # (K, D)
            alpha = self.log_alpha.exp()
            logits = alpha * (2.0 * x @ c.T - (c * c).sum(1))                 # -alpha |x - c|^2 + const(x)
            assign = torch.softmax(logits, dim=-1) * m                        # (B, N, K)
            if weight is not None:
                assign = assign * weight[..., None]
            return x, assign

        def pool(self, x: torch.Tensor, assign: torch.Tensor) -> torch.Tensor:
            """(B, N, D) descriptors and (B, N, K) assignments of ``assignments`` -> (B, K * D)."""
            c = self.centroids
            resid = assign.transpose(1, 2) @ x - assign.sum(1)[..., None] * c  # (B, K, D)
            v = F.normalize(resid, dim=2).flatten(1)
            v = torch.sign(v) * torch.sqrt(v.abs() + 1e-12)
            return F.normalize(v, dim=1) * self.log_scale.exp()

    return NetVladHead


_HEAD: list = []


def NetVladHead(clusters: int, alpha: float = 300.0, variants: int = 1, dim: int = DESCRIPTOR_DIM):  # noqa: N802 (factory named as the class: torch imported lazily)
    """A NetVLAD head over ``dim``-dimensional descriptors (see ``_head_class``)."""
    if not _HEAD:
        _HEAD.append(_head_class())
    return _HEAD[0](clusters, alpha, variants, dim)
