"""Query-like views made from a map alone, for adapting a model to a new floor (``groundret train --from-map``).

A user who has just mapped a floor has its reference images and their poses, and no query
sequence. The references overlap, and their poses say exactly where every pixel lies on the
floor, so new views at new poses can be composed from them: a view's pose is a reference's
pose moved by up to half a footprint and turned by any angle, and each of its pixels is read
from the reference that overlaps the view most among those that see that spot (bilinear). A
view that straddles two or four references is what a real query between them would see, with
the seams of the map where their exposures differ. The view's pose is known, so its overlap
with every reference and its pixel correspondences are exact, as for a posed query.

Training adds the query conditions on top (rotation, blur, lighting, noise, JPEG:
``groundret.training.augment``); the held-out views used for validation get one fixed draw of
them so that validation is not a copy of the map.
"""
from __future__ import annotations

import numpy as np

from groundret.errors import InputError

COVERED = 0.97  # share of a view's pixels that the map must supply; views at the map's rim are drawn again


def input_pixel_frame(scale: float) -> np.ndarray:
    """(3, 3) map from input-size pixel coordinates to full-resolution ones (pixel centres kept)."""
    return np.array([[scale, 0.0, 0.5 * scale - 0.5], [0.0, scale, 0.5 * scale - 0.5], [0.0, 0.0, 1.0]])


def check_map(ref_poses: np.ndarray, image_wh: tuple[int, int], where: object) -> np.ndarray:
    """The (R, R) overlap matrix of a map's references; an InputError naming ``where`` unless at
    least two references overlap (views cannot be composed, nor pairs drawn, from a map without)."""
    from groundret.geometry.overlap import overlap_matrix

    ov = overlap_matrix(ref_poses, ref_poses, image_wh).toarray()
    np.fill_diagonal(ov, 0.0)
    if len(ref_poses) < 2 or not (ov > 0).any():
        raise InputError(where, f"--from-map needs a map in which at least two references overlap "
                                f"({len(ref_poses)} reference(s), none overlapping another)")
    return ov


def view_poses(ref_poses: np.ndarray, image_wh: tuple[int, int], n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) candidate view poses: a random reference's pose, shifted by up to half the
    footprint along each of its axes and turned by a uniform angle about the image centre."""
    w, h = float(image_wh[0]), float(image_wh[1])
    base = ref_poses[rng.integers(0, len(ref_poses), n)]
    dx, dy = rng.uniform(-0.5, 0.5, n) * w, rng.uniform(-0.5, 0.5, n) * h
    angle = rng.uniform(-np.pi, np.pi, n)
    c, s = np.cos(angle), np.sin(angle)
    move = np.repeat(np.eye(3)[None], n, axis=0)
    # turn about the image centre, then shift: pixel p of the view is pixel R (p - ctr) + ctr + d of the reference
    move[:, 0, 0], move[:, 0, 1], move[:, 1, 0], move[:, 1, 1] = c, -s, s, c
    move[:, 0, 2] = w / 2 + dx - (c * w / 2 - s * h / 2)
    move[:, 1, 2] = h / 2 + dy - (s * w / 2 + c * h / 2)
    return base @ move


def render_views(ref_pixels: np.ndarray, ref_poses: np.ndarray, poses: np.ndarray, image_wh: tuple[int, int],
                 scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Compose views from the references.

    Args:
        ref_pixels: (R, h, w) uint8 references at input size.
        ref_poses: (R, 3, 3) and poses (V, 3, 3): full-resolution pixels -> map.
        image_wh: full-resolution (W, H); scale: full-resolution pixels per input pixel.
    Returns:
        (V, h, w) uint8 views (pixels no reference sees: the view's mean) and (V,) the share of
        each view's pixels that the references supplied.
    """
    import cv2

    from groundret.geometry.overlap import overlap_matrix

    v = len(poses)
    h, w = ref_pixels.shape[1:]
    out = np.zeros((v, h, w), np.uint8)
    covered = np.zeros(v)
    if v == 0:
        return out, covered
    ov = overlap_matrix(poses, ref_poses, image_wh).tocsr()
    frame = input_pixel_frame(scale)
    inv_frame = np.linalg.inv(frame)
    ones = np.ones((h, w), np.uint8)
    for i in range(v):
        row = ov.getrow(i)
        order = row.indices[np.argsort(-row.data, kind="stable")]
        acc = np.zeros((h, w), np.float32)
        filled = np.zeros((h, w), bool)
        for j in order:
            # view input pixel -> view full-res -> map -> reference full-res -> reference input pixel
            m = inv_frame @ np.linalg.solve(ref_poses[j], poses[i]) @ frame
            img = cv2.warpPerspective(ref_pixels[j], m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            seen = cv2.warpPerspective(ones, m, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
            new = seen & ~filled
            acc[new] = img[new]
            filled |= new
            if filled.all():
                break
        covered[i] = filled.mean()
        if not filled.all():
            acc[~filled] = acc[filled].mean() if filled.any() else 127.0
        out[i] = np.clip(np.rint(acc), 0, 255).astype(np.uint8)
    return out, covered


def map_views(ref_pixels: np.ndarray, ref_poses: np.ndarray, image_wh: tuple[int, int], scale: float, n: int,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` views that the map covers (at least ``COVERED`` of their pixels): (n, h, w) uint8
    and their (n, 3, 3) poses. Fewer where the map is too small to cover that many after a few draws."""
    pix, pos = [], []
    got = 0
    for _ in range(8):
        if got >= n:
            break
        cand = view_poses(ref_poses, image_wh, 2 * (n - got) + 4, rng)
        img, cov = render_views(ref_pixels, ref_poses, cand, image_wh, scale)
        keep = np.flatnonzero(cov >= COVERED)[: n - got]
        pix.append(img[keep])
        pos.append(cand[keep])
        got += len(keep)
    h, w = ref_pixels.shape[1:]
    return (np.concatenate(pix) if pix else np.zeros((0, h, w), np.uint8),
            np.concatenate(pos) if pos else np.zeros((0, 3, 3)))
