"""Float descriptors projected onto their leading principal components, for big maps.

Micro-GPS (Zhang et al. 2019) matches 8-d PCA-projected SIFT against a map of 50 keypoints a
reference: a 16-d descriptor is 8x less to store and to compare than SIFT's 128, and a
kd-tree (``matcher flann``) searches so few dimensions well. The basis is fitted on the
map's own descriptors (a fixed-seed sample), so the same map gives the same projection.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from groundret.errors import InputError

FIT_SAMPLE = 200_000  # descriptors the covariance is estimated from (all, where fewer)


@dataclass(frozen=True)
class DescriptorProjection:
    """``(x - mean) @ basis``: mean (D,) float64, basis (D, d) float64, columns by falling variance."""

    mean: np.ndarray
    basis: np.ndarray

    @classmethod
    def fit(cls, descriptors: np.ndarray, dims: int, seed: int = 0) -> "DescriptorProjection":
        """The ``dims`` leading principal axes of (N, D) float descriptors (N >= 1, dims <= D)."""
        if descriptors.dtype == np.uint8:
            raise InputError(None, "--descriptor-dims applies to float descriptors (sift), not to binary ones")
        n, width = descriptors.shape
        if not 1 <= dims <= width:
            raise InputError(None, f"--descriptor-dims must be in 1..{width} for these descriptors, got {dims}")
        if n == 0:
            return cls(np.zeros(width), np.eye(width)[:, :dims])
        rows = descriptors
        if n > FIT_SAMPLE:
            rows = descriptors[np.sort(np.random.default_rng(seed).choice(n, FIT_SAMPLE, replace=False))]
        x = rows.astype(np.float64)
        mean = x.mean(axis=0)
        x -= mean
        values, vectors = np.linalg.eigh(x.T @ x)
        order = np.argsort(-values, kind="stable")[:dims]
        basis = vectors[:, order]
        basis *= np.where(basis[np.abs(basis).argmax(axis=0), np.arange(dims)] < 0, -1.0, 1.0)  # a fixed sign
        return cls(mean, basis)

    def __call__(self, descriptors: np.ndarray) -> np.ndarray:
        """(n, D) -> (n, dims) float32; empty in, empty out."""
        out = (descriptors.astype(np.float64) - self.mean) @ self.basis
        return np.ascontiguousarray(out, dtype=np.float32)
