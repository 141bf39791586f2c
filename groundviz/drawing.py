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


def display_levels(gray: np.ndarray) -> np.ndarray:
    """Stretch the floor's gray levels into [25, 185]: contrast, and dark enough for coloured lines to stand out."""
    valid = gray[gray > 0]
    if valid.size == 0:
        return gray
    lo, hi = np.percentile(valid, [1, 99])
    out = 25 + (gray.astype(np.float32) - lo) * (160.0 / max(hi - lo, 1.0))
    return np.where(gray > 0, np.clip(out, 0, 255), 0).astype(np.uint8)
