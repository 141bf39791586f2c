"""Contact sheets of a synthetic dataset: one reference and one query image per family.

    python -m groundret.data.synth.figures DATA_DIR ASSETS_DIR [--mosaic TEXTURE]

writes ``ASSETS_DIR/textures_reference.png`` (the reference image nearest the middle of
each texture's map) and ``ASSETS_DIR/textures_query.png`` (a query image of each texture,
each from a different capture condition where the dataset has condition sequences), and
with ``--mosaic`` also ``ASSETS_DIR/map_mosaic.png`` (references pasted by their poses).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from groundret.data.synth.textures import FAMILIES

# which query sequence to show for each family (first that exists is used)
_PNG = [16, 9]  # cv2.IMWRITE_PNG_COMPRESSION, 9

QUERY_CHOICE = {
    "carpet": ("test_night", "test"),
    "coarse_asphalt": ("test_blur", "test"),
    "concrete": ("test_occlusion", "test"),
    "fine_asphalt": ("test_otherday", "test"),
    "tiles": ("test", ),
    "wood": ("test_occlusion", "test"),
}


def _label(image: np.ndarray, text: str, bar: int = 22) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    out = np.full((h + bar, w), 32, np.uint8)
    out[bar:] = image
    scale = 0.45 if w >= 240 else 0.35
    cv2.putText(out, text, (6, bar - 7), cv2.FONT_HERSHEY_SIMPLEX, scale, 235, 1, cv2.LINE_AA)
    return out


def _sheet(tiles: list[np.ndarray], columns: int = 3, gap: int = 4) -> np.ndarray:
    h = max(t.shape[0] for t in tiles)
    w = max(t.shape[1] for t in tiles)
    rows = (len(tiles) + columns - 1) // columns
    out = np.full((rows * h + (rows + 1) * gap, columns * w + (columns + 1) * gap), 255, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        y, x = gap + r * (h + gap), gap + c * (w + gap)
        out[y:y + t.shape[0], x:x + t.shape[1]] = t
    return out


def _middle_reference(tex) -> int:
    poses = tex.database.poses
    w, h = tex.image_size
    centres = poses[:, :2, :2] @ np.array([w / 2, h / 2]) + poses[:, :2, 2]
    mid = 0.5 * (centres.min(0) + centres.max(0))
    return int(np.argmin(np.hypot(*(centres - mid).T)))


def reference_sheet(ds) -> np.ndarray:
    tiles = []
    for name in [f for f in FAMILIES if f in ds.textures] + [f for f in ds.textures if f not in FAMILIES]:
        tex = ds.textures[name]
        i = _middle_reference(tex)
        tiles.append(_label(tex.load_image(tex.database.paths[i]), f"{name}  reference {tex.database.paths[i]}"))
    return _sheet(tiles)


def query_sheet(ds) -> np.ndarray:
    tiles = []
    for name in [f for f in FAMILIES if f in ds.textures] + [f for f in ds.textures if f not in FAMILIES]:
        tex = ds.textures[name]
        choice = [s for s in QUERY_CHOICE.get(name, ("test",)) if s in tex.sequences] or list(tex.sequences)
        seq = tex.sequences[choice[0]]
        rel = seq.paths[len(seq.paths) // 2]
        cond = seq.name.replace("test_", "") if seq.name.startswith("test_") else "normal"
        tiles.append(_label(tex.load_image(rel), f"{name}  query ({cond})"))
    return _sheet(tiles)


def mosaic(tex, size_mm: tuple[float, float] = (900.0, 700.0), scale: float = 0.5) -> np.ndarray:
    """References pasted into one canvas by their poses: a ``size_mm`` block of the map's corner."""
    import cv2

    w, h = tex.image_size
    poses = tex.database.poses
    centres = poses[:, :2, :2] @ np.array([w / 2, h / 2]) + poses[:, :2, 2]
    lo = centres.min(0)
    box = np.array(size_mm) / tex.mm_per_px
    order = np.flatnonzero(((centres - lo) <= box).all(1))
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    pts = np.concatenate([(poses[i] @ corners)[:2].T for i in order])
    lo, hi = pts.min(0), pts.max(0)
    size = (int(np.ceil((hi[0] - lo[0]) * scale)), int(np.ceil((hi[1] - lo[1]) * scale)))
    canvas = np.zeros((size[1], size[0]), np.float32)
    weight = np.zeros_like(canvas)
    shift = np.array([[scale, 0, -lo[0] * scale], [0, scale, -lo[1] * scale], [0, 0, 1]])
    for i in order:
        img = tex.load_image(tex.database.paths[i]).astype(np.float32)
        m = (shift @ poses[i])[:2]
        canvas += cv2.warpAffine(img, m, size, flags=cv2.INTER_AREA)
        weight += cv2.warpAffine(np.ones_like(img), m, size, flags=cv2.INTER_AREA)
    return np.clip(canvas / np.maximum(weight, 1e-3), 0, 255).astype(np.uint8)


def main(argv: list[str] | None = None) -> int:
    from groundret.data.dataset import load_dataset
    from groundret.errors import InputError
    from groundret.io import write_image

    parser = argparse.ArgumentParser(prog="python -m groundret.data.synth.figures", description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, help="a dataset (e.g. made by groundret synth --preset demo)")
    parser.add_argument("assets", type=Path, help="folder for the PNGs")
    parser.add_argument("--mosaic", metavar="TEXTURE", default=None, help="also write map_mosaic.png of this texture")
    args = parser.parse_args(argv)
    try:
        ds = load_dataset(args.data)
        written = [write_image(args.assets / "textures_reference.png", reference_sheet(ds), _PNG),
                   write_image(args.assets / "textures_query.png", query_sheet(ds), _PNG)]
        if args.mosaic:
            if args.mosaic not in ds.textures:
                raise InputError(args.data, f"no texture named {args.mosaic!r}")
            written.append(write_image(args.assets / "map_mosaic.png", mosaic(ds.textures[args.mosaic]), _PNG))
    except InputError as exc:
        print(f"figures: error: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(f"{path} ({path.stat().st_size // 1024} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
