"""Inputs of the dense CNN training (``groundret.training.dense``): images, poses, overlaps and
the exact pixel correspondences the poses give.

A texture's loss queries are its training images (the posed training sequences minus their
held-out tail) and then every reference, as in the SIFT NetVLAD training; their overlaps with
the references are exact (``groundret.geometry.overlap``). Images come from the texture's
image store at the model's input size, which is the images' own size unless it is wider than
``MAX_INPUT_WIDTH``; then it is divided by the smallest integer that brings it under.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from groundret.data.dataset import Texture
from groundret.models.dense_cnn import MAX_INPUT_WIDTH, STRIDE, input_size  # noqa: F401 (input_size: re-exported)
from groundret.training.validation import split_validation

@dataclass
class DenseData:
    """One texture's training inputs.

    Attributes:
        pixels: (N, h, w) uint8 images at input size (the whole texture's store).
        ref_rows: (R,) rows of the references; query_rows: (Q,) rows of the loss queries
            (training images, then every reference); val_rows: (V,) held-out images.
        ref_poses (R, 3, 3), query_poses (Q, 3, 3): poses in full-resolution pixels.
        overlap: (Q, R) float32; val_overlap: (V, R) CSR.
        image_wh: full-resolution (W, H); scale: full-resolution pixels per input pixel.
        training_images: how many of the queries are training images.
    """

    pixels: np.ndarray
    ref_rows: np.ndarray
    query_rows: np.ndarray
    val_rows: np.ndarray
    ref_poses: np.ndarray
    query_poses: np.ndarray
    overlap: np.ndarray
    val_overlap: Any
    image_wh: tuple[int, int]
    scale: float
    training_images: int


def dense_data(texture: Texture, size: tuple[int, int], val_fraction: float) -> DenseData:
    """The training inputs of ``texture`` at input ``size`` (see ``DenseData``)."""
    from groundret.data.images import texture_images
    from groundret.geometry.overlap import overlap_matrix

    held = split_validation(texture, val_fraction, 1000)
    train: tuple[list[str], list[np.ndarray]] = ([], [])
    val: tuple[list[str], list[np.ndarray]] = ([], [])
    for name in texture.train_sequences:
        seq = texture.sequences[name]
        if seq.poses is None:
            continue
        for path, pose in zip(seq.paths, seq.poses):
            part = val if path in held else train
            part[0].append(path)
            part[1].append(pose)
    refs = texture.database
    wh = texture.image_size
    store = texture_images(texture, size)

    def poses(p: list[np.ndarray]) -> np.ndarray:
        return np.asarray(p, np.float64).reshape(-1, 3, 3)

    ref_poses = np.asarray(refs.poses, np.float64)
    ov_train = overlap_matrix(poses(train[1]), ref_poses, wh).toarray()
    ov_refs = overlap_matrix(ref_poses, ref_poses, wh).toarray()
    ref_rows = store.rows(refs.paths)
    return DenseData(store.pixels, ref_rows, np.concatenate([store.rows(train[0]), ref_rows]), store.rows(val[0]),
                     ref_poses, np.concatenate([poses(train[1]), ref_poses]),
                     np.concatenate([ov_train, ov_refs]).astype(np.float32),
                     overlap_matrix(poses(val[1]), ref_poses, wh), (int(wh[0]), int(wh[1])),
                     float(wh[0]) / float(size[0]), len(train[0]))


MAP_VIEWS_PER_REFERENCE = 2  # training views composed per reference (--from-map)
MAP_VIEWS_MAX = 2_000
MAP_VAL_VIEWS = (8, 100)  # held-out views: a quarter of the references, within these bounds


def dense_data_from_map(texture: Texture, size: tuple[int, int], seed: int) -> DenseData:
    """The training inputs of ``texture`` from its map alone (``groundret train --from-map``): the
    references, and views composed from them at new poses (``groundret.training.map_views``) in
    place of training images; held-out views, with one fixed draw of the query conditions, in
    place of the held-out tail. Training sequences, if any, are not read. An InputError where no
    two references overlap."""
    import torch

    from groundret.data.images import texture_images
    from groundret.geometry.overlap import overlap_matrix
    from groundret.training.augment import photometric
    from groundret.training.map_views import check_map, map_views

    refs = texture.database
    wh = (int(texture.image_size[0]), int(texture.image_size[1]))
    ref_poses = np.asarray(refs.poses, np.float64).reshape(-1, 3, 3)
    check_map(ref_poses, wh, texture.root / "database.txt")
    store = texture_images(texture, size)
    ref_pixels = store.pixels[store.rows(refs.paths)]
    scale = float(wh[0]) / float(size[0])
    rng = np.random.default_rng([seed, 31])
    n_train = min(MAP_VIEWS_MAX, MAP_VIEWS_PER_REFERENCE * len(ref_poses))
    n_val = int(np.clip(len(ref_poses) // 4, *MAP_VAL_VIEWS))
    views, poses = map_views(ref_pixels, ref_poses, wh, scale, n_train + n_val, rng)
    n_val = min(n_val, len(views) // 2)
    val_pix = views[len(views) - n_val:]
    if n_val:  # validation sees the query conditions too, one fixed draw
        x = torch.from_numpy(val_pix.astype(np.float32) / 255.0).unsqueeze(1)
        val_pix = (photometric(x, np.random.default_rng([seed, 37]), size[0] / 160.0)[:, 0].clamp(0, 1).numpy() * 255
                   ).round().astype(np.uint8)
    train_pix, train_poses, val_poses = views[: len(views) - n_val], poses[: len(views) - n_val], poses[len(views) - n_val:]
    r = len(ref_pixels)
    pixels = np.concatenate([ref_pixels, train_pix, val_pix])
    ref_rows = np.arange(r)
    train_rows = r + np.arange(len(train_pix))
    val_rows = r + len(train_pix) + np.arange(n_val)
    ov_train = overlap_matrix(train_poses, ref_poses, wh).toarray()
    ov_refs = overlap_matrix(ref_poses, ref_poses, wh).toarray()
    return DenseData(pixels, ref_rows, np.concatenate([train_rows, ref_rows]), val_rows, ref_poses,
                     np.concatenate([train_poses, ref_poses]), np.concatenate([ov_train, ov_refs]).astype(np.float32),
                     overlap_matrix(val_poses, ref_poses, wh), wh, scale, len(train_pix))


def correspondences(pose_q: np.ndarray, pose_r: np.ndarray, grid_hw: tuple[int, int], scale: float,
                    frame_q: np.ndarray | None, image_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The descriptor-grid points of a query that the poses place inside a reference.

    Grid point (i, j) of a stride-4 descriptor map sits at input pixel centre (4 j + 0.5,
    4 i + 0.5), i.e. full-resolution (4 j + 0.5) * scale; ``T_r^-1 T_q`` maps it into the
    reference, and back to the reference's grid coordinates.

    Args:
        pose_q, pose_r: (3, 3) poses (full-resolution pixels -> map).
        grid_hw: (h, w) of the descriptor maps.
        scale: full-resolution pixels per input pixel.
        frame_q: for a rotated query, the (3, 3) map from its pixels to the unrotated image's
            (``T^-1 T'``): points outside that image (the filled corners) are dropped. None: none.
        image_wh: full-resolution (W, H).
    Returns:
        flat indices (P,) into the query's h x w grid and (P, 2) reference grid coordinates
        (column, row), both for the points that fall inside the reference's grid.
    """
    h, w = grid_hw
    ii, jj = np.mgrid[0:h, 0:w]
    full = np.stack([(STRIDE * jj.ravel() + 0.5) * scale, (STRIDE * ii.ravel() + 0.5) * scale, np.ones(h * w)])
    keep = np.ones(h * w, bool)
    if frame_q is not None:
        orig = frame_q @ full
        orig = orig[:2] / orig[2]
        keep &= (orig[0] >= 0) & (orig[0] <= image_wh[0]) & (orig[1] >= 0) & (orig[1] <= image_wh[1])
    mapped = np.linalg.solve(pose_r, pose_q) @ full
    mapped = mapped[:2] / mapped[2]
    gx = (mapped[0] / scale - 0.5) / STRIDE
    gy = (mapped[1] / scale - 0.5) / STRIDE
    keep &= (gx >= 0) & (gx <= w - 1) & (gy >= 0) & (gy <= h - 1)
    idx = np.flatnonzero(keep)
    return idx, np.stack([gx[idx], gy[idx]], 1)


def sample_grid(desc: "Any", points: np.ndarray) -> "Any":
    """Bilinear samples of a (D, h, w) descriptor map at (P, 2) grid coordinates (column, row) -> (P, D),
    re-normalised to unit length."""
    import torch
    import torch.nn.functional as F

    _, h, w = desc.shape
    norm = torch.from_numpy(np.stack([2 * points[:, 0] / max(w - 1, 1) - 1, 2 * points[:, 1] / max(h - 1, 1) - 1], 1)
                            .astype(np.float32)).to(desc.dtype)
    out = F.grid_sample(desc[None], norm.view(1, 1, -1, 2), mode="bilinear", align_corners=True)  # (1, D, 1, P)
    return F.normalize(out[0, :, 0].T, dim=1)
