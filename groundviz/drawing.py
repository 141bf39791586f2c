"""Images for the viewer's panel and map: thumbnails with a region outlined, contact sheets, display colours."""
from __future__ import annotations

from typing import Sequence

import numpy as np


def gray_to_rgb(gray: np.ndarray) -> np.ndarray:
    """(H, W) gray -> (H, W, 3) RGB."""
    return np.repeat(gray[..., None], 3, axis=2)


def draw_region(image: np.ndarray, region: np.ndarray, width: int, caption: str | None = None,
                color: tuple[int, int, int] = (0, 220, 0)) -> np.ndarray:
    """(H, W) gray -> (h, width, 3) RGB thumbnail with ``region`` (V, 2 image px) outlined, a caption bar below."""
    import cv2

    f = width / image.shape[1]
    small = cv2.resize(image, (width, max(1, round(image.shape[0] * f))), interpolation=cv2.INTER_AREA)
    out = gray_to_rgb(small)
    if len(region) >= 3:
        pts = np.round(region * f * 8).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, color, thickness=max(2, width // 90), lineType=cv2.LINE_AA, shift=3)
    if caption:
        bar = np.full((max(18, width // 9), width, 3), 30, np.uint8)
        scale = bar.shape[0] / 36
        (tw, _), _ = cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        scale *= min(1.0, (width - 8) / max(tw, 1))  # the caption always fits
        cv2.putText(bar, caption, (4, bar.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, scale, (240, 240, 240), 1, cv2.LINE_AA)
        out = np.concatenate([out, bar], axis=0)
    return out


def contact_sheet(images: list[np.ndarray], columns: int = 2, gap: int = 4) -> np.ndarray:
    """Equal-width RGB thumbnails -> one (H, W, 3) grid, row-major, on a white background."""
    h = max(im.shape[0] for im in images)
    w = images[0].shape[1]
    rows = -(-len(images) // columns)
    out = np.full((rows * (h + gap) - gap, columns * (w + gap) - gap, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, columns)
        out[r * (h + gap):r * (h + gap) + im.shape[0], c * (w + gap):c * (w + gap) + im.shape[1]] = im
    return out


def srgb_to_linear(colors: Sequence[int] | np.ndarray) -> np.ndarray:
    """Viser's line colours are taken as linear and shown sRGB-encoded: pre-compensate so
    (255, 64, 38) is seen as (255, 64, 38), not as a pastel."""
    c = np.asarray(colors, dtype=np.float64) / 255.0
    return np.round(255.0 * c ** 2.2).astype(np.uint8)


def level_bounds(gray: np.ndarray) -> tuple[float, float] | None:
    """The 1st and 99th percentiles of the floor's gray levels (0 is "no floor"), None if there is none."""
    valid = gray[gray > 0]
    return None if valid.size == 0 else tuple(float(v) for v in np.percentile(valid, [1, 99]))


def display_levels(gray: np.ndarray, bounds: tuple[float, float] | None = None) -> np.ndarray:
    """Stretch the floor's gray levels into [25, 185]: contrast, and dark enough for coloured lines
    to stand out. ``bounds``: the levels mapped to 25 and 185 (default: ``level_bounds(gray)``;
    pass the whole map's to give its tiles one look)."""
    bounds = bounds if bounds is not None else level_bounds(gray)
    if bounds is None:
        return gray
    lo, hi = bounds
    out = 25 + (gray.astype(np.float32) - lo) * (160.0 / max(hi - lo, 1.0))
    return np.where(gray > 0, np.clip(out, 0, 255), 0).astype(np.uint8)


# Match colours: RANSAC inliers, matches in the winning vote that RANSAC rejected, the other ratio-tested matches.
INLIER_COLOR = (40, 230, 40)
VOTED_COLOR = (240, 200, 0)
OUTLIER_COLOR = (240, 40, 40)
KEYPOINT_COLOR = (0, 170, 255)


def match_colors(voted: np.ndarray, inlier: np.ndarray) -> np.ndarray:
    """(M, 3) uint8: inliers green, voted but rejected yellow, others red."""
    out = np.tile(np.array(OUTLIER_COLOR, np.uint8), (len(inlier), 1))
    out[np.asarray(voted, bool)] = VOTED_COLOR
    out[np.asarray(inlier, bool)] = INLIER_COLOR
    return out


def match_pair(query: np.ndarray, reference: np.ndarray, keypoints: np.ndarray, q_uv: np.ndarray, r_uv: np.ndarray,
               colors: np.ndarray, width: int, caption: str) -> np.ndarray:
    """Query (left) and reference (right) side by side, ``width`` px each, the query's keypoints as
    blue dots and each match (q_uv (M, 2) in the query, r_uv (M, 2) in the reference) as a line."""
    import cv2

    f = width / query.shape[1]
    g = width / reference.shape[1]
    left = gray_to_rgb(cv2.resize(query, (width, max(1, round(query.shape[0] * f))), interpolation=cv2.INTER_AREA))
    right = gray_to_rgb(cv2.resize(reference, (width, max(1, round(reference.shape[0] * g))), interpolation=cv2.INTER_AREA))
    h = max(left.shape[0], right.shape[0])
    out = np.full((h, 2 * width + 6, 3), 255, np.uint8)
    out[:left.shape[0], :width] = left
    out[:right.shape[0], width + 6:] = right
    for p in np.asarray(keypoints).reshape(-1, 2) * f:
        cv2.circle(out, (int(round(p[0])), int(round(p[1]))), 1, KEYPOINT_COLOR, -1, cv2.LINE_AA)
    order = np.argsort([tuple(c) == INLIER_COLOR for c in np.asarray(colors).tolist()], kind="stable")  # inliers on top
    for m in order:
        a = np.asarray(q_uv[m]) * f
        b = np.asarray(r_uv[m]) * g + (width + 6, 0)
        cv2.line(out, (int(round(a[0])), int(round(a[1]))), (int(round(b[0])), int(round(b[1]))),
                 tuple(int(v) for v in colors[m]), 1, cv2.LINE_AA)
    return np.concatenate([out, _caption_bar(caption, out.shape[1])], axis=0)


def _caption_bar(caption: str, width: int) -> np.ndarray:
    import cv2

    bar = np.full((22, width, 3), 30, np.uint8)
    cv2.putText(bar, caption, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (240, 240, 240), 1, cv2.LINE_AA)
    return bar
