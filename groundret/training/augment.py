"""Augmentation of training images that keeps the overlap target true (flips and rotations).

See ``groundret.training.cnn`` for why the overlap stays exact: a flip is shared by both
images of a pair (a mirrored world), a rotation re-derives the overlap from the ground each
rotated image actually shows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from groundret.training.pair_table import PairTable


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



def photometric(x: "Any", rng: np.random.Generator, scale: float = 1.0, wide: bool = False) -> "Any":
    """Condition augmentation of (B, 1, h, w) images in [0, 1] (a new tensor): per image, each with
    its own probability, Gaussian blur (sigma 0.5-2 px x ``scale``: motion blur, defocus), gamma
    0.6-1.6, an LED spot (radial falloff about a random centre: night), a flat occluding
    rectangle, and sensor noise. ``scale``: the images' width / 160, so the blur is the same
    share of the picture at any resolution. ``wide`` (the generalized model's training) adds,
    after those: a contrast change (x 0.4-1.4 about the mean), a dim frame (gain 0.15-0.5 with shot
    noise and 8-bit quantisation), a straight motion blur (3-9 px x ``scale``, any direction) and
    JPEG compression (quality 15-90). Geometry is untouched: overlaps stay true.
    """
    import torch

    from groundret.models.dense_cnn import gaussian_blur

    b, _, h, w = x.shape
    out = x.clone()
    yy, xx = torch.meshgrid(torch.arange(h, dtype=x.dtype), torch.arange(w, dtype=x.dtype), indexing="ij")
    for i in range(b):
        img = out[i:i + 1]
        if rng.random() < 0.3:
            sigma = float(rng.uniform(0.5, 2.0)) * scale
            img = gaussian_blur(img, sigma, max(1, int(math.ceil(2.5 * sigma))), "replicate")
        if rng.random() < 0.5:
            img = img.clamp(0, 1) ** float(rng.uniform(0.6, 1.6))
        if rng.random() < 0.3:
            cx, cy, spread = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.3, 0.8) * w
            img = img * torch.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * spread * spread))
        if rng.random() < 0.2:
            rw, rh = int(rng.uniform(0.1, 0.4) * w), int(rng.uniform(0.1, 0.4) * h)
            x0, y0 = int(rng.integers(0, w - rw + 1)), int(rng.integers(0, h - rh + 1))
            img = img.clone()
            img[..., y0:y0 + rh, x0:x0 + rw] = float(rng.uniform(0, 1))
        if rng.random() < 0.5:
            img = img + torch.from_numpy(rng.normal(0, rng.uniform(0.005, 0.04), img.shape).astype(np.float32)).to(x.dtype)
        if wide:
            img = _wide_conditions(img, rng, scale)
        out[i:i + 1] = img
    return out


def _wide_conditions(img: "Any", rng: np.random.Generator, scale: float) -> "Any":
    """The extra conditions of ``photometric(wide=True)`` on one (1, 1, h, w) image."""
    import cv2
    import torch

    a = img.clamp(0, 1)[0, 0].numpy().astype(np.float32)
    if rng.random() < 0.4:
        a = (a - a.mean()) * float(rng.uniform(0.4, 1.4)) + a.mean()
    if rng.random() < 0.25:
        gain = float(rng.uniform(0.15, 0.5))
        photons = 255.0 * gain * np.clip(a, 0, 1)
        a = np.round(rng.poisson(photons * 4.0) / 4.0) / (255.0 * gain)
    if rng.random() < 0.25:
        length = max(3, int(round(rng.uniform(3, 9) * scale)))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2] = 1.0 / length
        turn = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, turn, (length, length))
        a = cv2.filter2D(a, -1, kernel / max(kernel.sum(), 1e-6), borderType=cv2.BORDER_REPLICATE)
    if rng.random() < 0.3:
        ok, buf = cv2.imencode(".jpg", np.clip(a * 255 + 0.5, 0, 255).astype(np.uint8),
                               [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(15, 91))])
        a = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
    return torch.from_numpy(np.clip(a, 0, 1).astype(np.float32))[None, None].to(img.dtype)
