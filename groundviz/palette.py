"""The colours groundviz draws with, shared by the Rerun recording and the Viser viewer so both read alike."""
from __future__ import annotations

import numpy as np

QUERY_COLOR = (0, 200, 255)
TRUTH_COLOR = (255, 255, 255)
ESTIMATE_COLOR = (255, 140, 0)
MISSED_COLOR = (230, 0, 230)
REFERENCE_COLOR = (90, 130, 170, 110)
REGION_COLOR = (0, 230, 0)


def overlap_colors(overlaps: np.ndarray) -> np.ndarray:
    """(k,) overlaps in [0, 1] (NaN unknown) -> (k, 3) uint8: red at 0 through yellow to green at 1."""
    o = np.nan_to_num(np.asarray(overlaps, dtype=np.float64), nan=0.0).clip(0, 1)
    red = np.where(o < 0.5, 1.0, 2.0 * (1.0 - o))
    green = np.where(o < 0.5, 0.25 + 1.5 * o, 1.0)
    out = np.stack([red, green, 0.15 * np.ones_like(o)], axis=1) * 255
    out[np.asarray(overlaps) != np.asarray(overlaps)] = (150, 150, 150)
    return out.astype(np.uint8)


def overlap_text(o: float) -> str:
    """An overlap as the labels print it: two decimals, ``?`` where it is unknown (an upload)."""
    return f"{o:.2f}" if np.isfinite(o) else "?"
