"""Rigid 2-D geometry in the SPEC pose convention.

A pose ``T`` (3, 3) maps homogeneous image pixels ``(u, v, 1)`` (u the column, v the row,
y down) to map pixels. Angles are ``atan2(T[1,0], T[0,0])``: in this y-down frame a positive
angle turns the image clockwise on screen. Everything here is numpy only.
"""
from __future__ import annotations

import numpy as np


def rotation(theta_rad: float | np.ndarray) -> np.ndarray:
    """(2, 2) rotation matrix (or (..., 2, 2) for an array of angles)."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def rigid_matrix(theta_rad: float, tx: float, ty: float) -> np.ndarray:
    """(3, 3) homogeneous rigid transform: rotate by theta, then translate by (tx, ty)."""
    T = np.eye(3)
    T[:2, :2] = rotation(theta_rad)
    T[:2, 2] = (tx, ty)
    return T


def from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(3)
    T[:2, :2] = R
    T[:2, 2] = t
    return T


def apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map (N, 2) points through a (3, 3) transform (affine part; no perspective divide)."""
    pts = np.asarray(pts, dtype=np.float64)
    return pts @ T[:2, :2].T + T[:2, 2]


def angle_deg(T: np.ndarray) -> float:
    """Orientation of a pose in degrees, (-180, 180]."""
    return float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))


def wrap_deg(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap angles to [-180, 180)."""
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def compose(*Ts: np.ndarray) -> np.ndarray:
    """``compose(A, B, C) = A @ B @ C`` (C applied first)."""
    out = np.eye(3)
    for T in Ts:
        out = out @ T
    return out


def fit_rigid(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rotation + translation (no scale) with ``dst ~ R @ src + t``.

    Closed form (Kabsch/Umeyama without scale, 2-D): the optimal angle is
    ``atan2(sum w (x' y'_d - y' x'_d), sum w (x' x'_d + y' y'_d))`` on centred points.

    Args:
        src, dst: (N, 2) corresponding points, N >= 2 (N = 1 gives the pure translation).
        weights: optional (N,) non-negative weights.
    Returns:
        (3, 3) transform.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    wsum = w.sum()
    cs = (w[:, None] * src).sum(0) / wsum
    cd = (w[:, None] * dst).sum(0) / wsum
    a, b = src - cs, dst - cd
    dot = np.sum(w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    cross = np.sum(w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    theta = np.arctan2(cross, dot) if (dot or cross) else 0.0
    R = rotation(theta)
    return from_rt(R, cd - R @ cs)


def fit_rigid_pairs(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised 2-point rigid fits, one per hypothesis.

    Args:
        src, dst: (H, 2, 2) point pairs: hypothesis h maps src[h, j] -> dst[h, j].
    Returns:
        R (H, 2, 2) and t (H, 2), the least-squares rigid transform of each pair.
    """
    a = src[:, 1] - src[:, 0]
    b = dst[:, 1] - dst[:, 0]
    theta = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])
    R = rotation(theta)
    cs = src.mean(1)
    cd = dst.mean(1)
    t = cd - np.einsum("hij,hj->hi", R, cs)
    return R, t


def pose_errors(T_est: np.ndarray, T_true: np.ndarray, image_size: tuple[int, int], mm_per_px: float) -> tuple[float, float]:
    """SPEC section 2 errors: (translation mm at the image centre, absolute wrapped angle deg)."""
    centre = np.array([[image_size[0] / 2.0, image_size[1] / 2.0]])
    d = apply(T_est, centre)[0] - apply(T_true, centre)[0]
    trans = float(np.hypot(d[0], d[1]) * mm_per_px)
    rot = float(abs(wrap_deg(angle_deg(T_est) - angle_deg(T_true))))
    return trans, rot
