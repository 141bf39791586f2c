"""Map whitening: a PCA whitening fitted on one map's own reference vectors, no poses, no training.

A network trained on other floors spreads a new floor's vectors along the directions that told
its training floors apart; what tells this floor's places apart is often a few weak directions
that plain L2 distance drowns. Centring the vectors on the map's mean and whitening them along
the map's principal directions (Jegou and Chum, "Negative evidences and co-occurrences in image
retrieval", ECCV 2012) gives those directions their weight back. It is fitted on the reference
vectors alone, so a floor mapped a minute ago gets it, and it is deterministic: the same map
and model always give the same transform.

``fit_paths(paths, rows)`` picks the references a fit reads (whole references evenly spaced over
the map, at most ``FIT_ROWS`` rows: a map of any size costs at most that many embeddings);
``fit_map_whitening(rows, dims) -> MapWhitening`` fits on their (n, R, D) rows (an array or
``CodedVectors``: reconstructions, as searched); ``MapWhitening.apply(x)`` maps (..., D) vectors
to (..., d) float32 vectors of unit length, d = min(dims, D) for every map of a model (past a
small map's rank, zeros). Query and reference rows both go through it; region models still rank
by best pair. The transform is the compact projection's whitening (``groundret.models.compact``:
power ``POWER``, shrinkage ``SHRINKAGE``). ``MapWhitening.digest`` names it (a vector database
keeps a floor's rows under it, so rows of two whitenings never mix).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from groundret.models.compact import DecodedOnRead, Projection, fit_projection

DIMS = 1024        # outputs kept (retrieve --map-whitening); fewer where the map has fewer directions
POWER = 0.5        # 0: plain PCA, 1: full whitening
SHRINKAGE = 0.1    # added to each eigenvalue, in units of their mean: small ones are not blown up
FIT_ROWS = 16384   # rows the fit reads at most (the map's cost stays bounded)


@dataclass(frozen=True)
class MapWhitening:
    """One map's whitening: ``projection`` (D -> d, mean and whitened components)."""

    projection: Projection

    @property
    def dims(self) -> int:
        return self.projection.dims

    @property
    def input_dim(self) -> int:
        return self.projection.input_dim

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(..., D) float -> (..., d) float32, centred, whitened, of unit L2 length (empty in, empty out).

        (N, R, D) rows (images of R vectors) are multiplied an image at a time, other shapes a
        row at a time, so an image's values are the same to the bit in any batch (the whole map, a
        vector database's write batch, one query)."""
        x = np.asarray(x, np.float32)
        if x.shape[-1] != self.input_dim:
            raise ValueError(f"map whitening expects vectors of {self.input_dim}, got {x.shape}")
        p = self.projection
        flat = x.reshape(-1, x.shape[-1])
        per = max(x.shape[1], 1) if x.ndim == 3 else 1  # rows an image (other shapes: a row an image); an image a product
        out = np.empty((len(flat), self.dims), np.float32)
        for a in range(0, len(flat) // per):
            lo, hi = a * per, (a + 1) * per
            y = (flat[lo:hi] - p.mean) @ p.components.T
            y /= np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)
            out[lo:hi] = y
        return out.reshape(x.shape[:-1] + (self.dims,))

    @property
    def digest(self) -> str:
        """32 hex digits naming the transform (its mean and components)."""
        h = hashlib.sha256()
        for a in (self.projection.mean, self.projection.components):
            h.update(np.ascontiguousarray(a, np.float32).tobytes())
        return h.hexdigest()[:32]

    def arrays(self) -> dict[str, np.ndarray]:
        p = self.projection
        return {"mean": p.mean, "components": p.components, "block_of": p.block_of}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "MapWhitening":
        return cls(Projection(np.asarray(arrays["mean"], np.float32), np.asarray(arrays["components"], np.float32),
                              np.asarray(arrays["block_of"], np.int64), 1))


def fit_paths(paths: list[str], rows: int) -> list[str]:
    """The references a fit reads: whole references spaced evenly over ``paths`` (in map order),
    at most ``FIT_ROWS`` rows of ``rows`` each (all of a smaller map)."""
    n = len(paths)
    take = max(1, min(n, FIT_ROWS // max(int(rows), 1)))
    picked = np.unique(np.linspace(0, n - 1, take).round().astype(np.int64)) if n else np.zeros(0, np.int64)
    return [paths[i] for i in picked]


def fit_map_whitening(rows: Any, dims: int = DIMS) -> MapWhitening | None:
    """The whitening fitted on all of (n, R, D) reference rows (``fit_paths``' references), or
    None for ``dims`` 0 or no rows. A single row gives a transform to zeros (one reference: any
    order is the order)."""
    n, r, d = rows.shape
    if dims <= 0 or n * r == 0:
        return None
    width = min(int(dims), d)  # every map of one model gets as many outputs: zeros past a small map's rank
    x = np.asarray(rows[:], np.float32).reshape(-1, d)
    if len(x) < 2:
        return MapWhitening(Projection(x.mean(0), np.zeros((width, d), np.float32), np.zeros(width, np.int64), 1))
    proj = fit_projection(x, int(dims), 1, POWER, SHRINKAGE)
    pad = width - proj.dims
    if pad > 0:
        proj = Projection(proj.mean, np.concatenate([proj.components, np.zeros((pad, d), np.float32)]),
                          np.concatenate([proj.block_of, np.zeros(pad, np.int64)]), 1, None, proj.info)
    return MapWhitening(proj)


class WhitenedRows(DecodedOnRead):
    """(N, R, d) whitened views of (N, R, D) rows kept as they are (``CodedVectors`` stay codes):
    ``rows[items]`` whitens the items it reads, so a search reading a block at a time holds only
    the block's whitened values."""

    def __init__(self, rows: Any, whitening: MapWhitening) -> None:
        self.rows, self.whitening = rows, whitening
        n, r, _ = rows.shape
        self.shape = (n, r, whitening.dims)

    def __getitem__(self, items: Any) -> np.ndarray:
        return self.whitening.apply(np.asarray(self.rows[items], np.float32))
