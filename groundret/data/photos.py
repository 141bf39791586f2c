"""The real-photo check set: maps cut from real camera and microscope photographs (``groundret photos``).

The procedural generator makes every other dataset of this project, so its statistics are
the project's own. This set is not made by it: each texture is one real photograph that a
pip-installable package ships (scikit-image's ``moon``, ``hubble_deep_field`` and ``ihc``
by default; ``--set ground``: its ``brick``, ``grass`` and ``gravel``, photographs of real
ground, held out: added after the defaults were set; or any image files given), with real
sensor noise and fine texture. The photo
is the ground; a downward camera of ``image_size`` pixels sees it at known poses:

* ``database/``: a lawn-mower grid of ``grid`` references, axis-aligned, neighbours
  overlapping by ``1 - step``;
* query sequences along smooth robot paths inside the mapped area, each frame at any
  heading (bilinear resampling of the photo, as a real camera's optics and sensor would):
  ``test`` (normal), ``test_lowlight`` (the gain dropped ``low_light_gain`` times, with shot
  and read noise and 8-bit quantisation: a dim, grainy frame) and ``train`` (both
  conditions alternating in runs, for the learned methods).

Written in the Micro-GPS layout of SPEC section 1 (pose files, ``calibration.json``,
``splits.json``) plus ``photos.json`` naming the source and each sequence's condition.
Same sources and seed, same bytes.
"""
from __future__ import annotations

import argparse
import hashlib
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from groundret.errors import InputError

# Named sets: texture name -> file inside the installed ``skimage/data`` folder (shipped in the
# wheel). "check" is the set the project was measured on while it was built; "ground" (brick
# paving, grass, gravel: photographs of real ground) was added after, and nothing was tuned on
# it: a held-out check of how the defaults carry over to ground the project has not seen.
SKIMAGE_SETS: dict[str, dict[str, str]] = {
    "check": {"moon": "moon.png", "hubble": "hubble_deep_field.jpg", "ihc": "ihc.png"},
    "ground": {"brick": "brick.png", "grass": "grass.png", "gravel": "gravel.png"},
}


@dataclass(frozen=True)
class PhotoSetConf:
    """What a check-set texture holds (pixels are pixels of the source photograph)."""

    image_size: tuple[int, int] = (128, 96)
    grid: tuple[int, int] = (6, 5)        # references across, down: 30
    step: float = 0.5                      # grid step as a fraction of the image width / height
    mm_per_px: float = 0.25
    test_frames: int = 12
    lowlight_frames: int = 12
    train_frames: int = 40
    path_step: float = 0.18               # robot step between frames, fraction of the image width
    noise: float = 1.5                     # read noise (gray levels) of a normal frame
    low_light_gain: float = 0.25
    electrons_per_level: float = 16.0      # photons per gray level at normal exposure (a small, noisy sensor)
    seed: int = 0


def skimage_photo(name: str, photo_set: str = "check") -> Path:
    """The path of photograph ``name`` of the named set (``SKIMAGE_SETS``) that scikit-image
    ships in its wheel (no download)."""
    import importlib.util

    spec = importlib.util.find_spec("skimage")
    if spec is None or spec.origin is None:
        raise InputError(None, "scikit-image is not installed (pip install scikit-image): it ships the check-set photographs")
    path = Path(spec.origin).parent / "data" / SKIMAGE_SETS[photo_set][name]
    if not path.is_file():
        raise InputError(path, "photograph missing from the scikit-image installation")
    return path


def load_photo(path: Path) -> np.ndarray:
    """A photograph as (H, W) uint8 gray."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise InputError(path, "not a readable image")
    return image


def _pose(cx: float, cy: float, angle: float, w: int, h: int) -> np.ndarray:
    """Image pixels (origin top-left corner) -> photo pixels: the image centre on (cx, cy), turned by ``angle``."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, cx - (c * w / 2 - s * h / 2)], [s, c, cy - (s * w / 2 + c * h / 2)], [0.0, 0.0, 1.0]])


def render(photo: np.ndarray, pose: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """What a camera at ``pose`` sees of ``photo``: bilinear, float32 gray levels (h, w)."""
    import cv2

    # OpenCV samples at pixel indices; SPEC pixels have their origin at the top-left corner:
    # index i is coordinate i + 0.5 on both sides.
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    m = (np.linalg.inv(shift) @ pose @ shift)[:2]
    return cv2.warpAffine(photo.astype(np.float32), m, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


def expose(image: np.ndarray, rng: np.random.Generator, gain: float, read_noise: float,
           electrons_per_level: float = 16.0) -> np.ndarray:
    """Sensor model: the photo's gray levels are a normal exposure (its shot noise already in
    it); a dimmer one (``gain`` < 1) collects ``gain`` x as many photons, with Poisson shot
    noise. Then read noise (gray levels) and 8-bit quantisation."""
    e = float(electrons_per_level)
    signal = rng.poisson(np.clip(image, 0, None) * gain * e) / e if gain < 1 else image
    return np.clip(np.rint(signal + rng.normal(0.0, read_noise, image.shape)), 0, 255).astype(np.uint8)


def _path(rng: np.random.Generator, n: int, box: tuple[float, float, float, float], step: float) -> np.ndarray:
    """A smooth robot path of ``n`` (x, y, heading) inside ``box`` = (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = box
    out = np.zeros((n, 3))
    x, y, heading = rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-math.pi, math.pi)
    for i in range(n):
        out[i] = x, y, heading
        heading += rng.normal(0.0, 0.35)
        nx, ny = x + step * math.cos(heading), y + step * math.sin(heading)
        if not (x0 <= nx <= x1 and y0 <= ny <= y1):  # turn back into the mapped area
            heading = math.atan2((y0 + y1) / 2 - y, (x0 + x1) / 2 - x) + rng.normal(0.0, 0.3)
            nx, ny = x + step * math.cos(heading), y + step * math.sin(heading)
        x, y = float(np.clip(nx, x0, x1)), float(np.clip(ny, y0, y1))
    return out


def _seed(conf: PhotoSetConf, name: str, photo: np.ndarray) -> np.random.Generator:
    digest = hashlib.sha256(name.encode() + photo.tobytes()).digest()
    return np.random.default_rng([conf.seed, int.from_bytes(digest[:8], "little")])


def build_texture(root: Path, name: str, photo: np.ndarray, conf: PhotoSetConf) -> dict:
    """Write one texture folder cut from ``photo``; returns its ``photos.json`` entry."""
    from groundret.data.pose_files import write_image_list, write_pose_file
    from groundret.io import atomic_write_json, write_image

    w, h = conf.image_size
    nx, ny = conf.grid
    sx, sy = conf.step * w, conf.step * h
    map_w, map_h = w + (nx - 1) * sx, h + (ny - 1) * sy
    radius = math.hypot(w, h) / 2
    if photo.shape[1] < map_w or photo.shape[0] < map_h:
        raise InputError(None, f"{name}: photograph {photo.shape[1]}x{photo.shape[0]} is smaller than the "
                               f"{map_w:.0f}x{map_h:.0f} px map of {nx}x{ny} references")
    ox, oy = (photo.shape[1] - map_w) / 2, (photo.shape[0] - map_h) / 2
    rng = _seed(conf, name, photo)
    db_paths, db_poses = [], []
    for j in range(ny):
        cols = range(nx) if j % 2 == 0 else reversed(range(nx))  # lawn-mower order
        for i in cols:
            pose = _pose(ox + i * sx + w / 2, oy + j * sy + h / 2, 0.0, w, h)
            rel = f"database/{len(db_paths):06d}.png"
            write_image(root / rel, expose(render(photo, pose, (w, h)), rng, 1.0, conf.noise))
            db_paths.append(rel)
            db_poses.append(pose)
    # query centres stay where the whole rotated frame lies on mapped ground
    inset = min(radius, map_w / 2 - 1, map_h / 2 - 1) * 0.6
    box = (ox + inset, oy + inset, ox + map_w - inset, oy + map_h - inset)
    sequences = {"train": ("mixed", conf.train_frames, "train"), "test": ("normal", conf.test_frames, "test"),
                 "test_lowlight": ("lowlight", conf.lowlight_frames, "test")}
    entry = {"source": None, "sequences": {}}
    for seq, (condition, frames, split) in sequences.items():
        path = _path(rng, frames, box, conf.path_step * w)
        paths, poses, conditions = [], [], []
        for k, (cx, cy, heading) in enumerate(path):
            low = condition == "lowlight" or (condition == "mixed" and (k // 5) % 2 == 1)
            pose = _pose(cx, cy, heading, w, h)
            image = expose(render(photo, pose, (w, h)), rng, conf.low_light_gain if low else 1.0, conf.noise,
                           conf.electrons_per_level)
            rel = f"{seq}/{k:06d}.png"
            write_image(root / rel, image)
            paths.append(rel)
            poses.append(pose)
            conditions.append("lowlight" if low else "normal")
        write_pose_file(root / f"{seq}.txt", paths, np.array(poses))
        write_image_list(root / f"{seq}.test", paths)
        entry["sequences"][seq] = {"split": split, "condition": condition, "frames": frames,
                                   "conditions": conditions if condition == "mixed" else None}
    atomic_write_json(root / "calibration.json", {"mm_per_px": conf.mm_per_px})
    atomic_write_json(root / "splits.json", {"train": ["train"], "test": ["test", "test_lowlight"]})
    write_pose_file(root / "database.txt", db_paths, np.array(db_poses))  # last: a texture without it is unfinished
    return entry


def main(conf: PhotoSetConf, sources: dict[str, Path] | None, out: Path, photo_set: str = "check") -> Path:
    """Build the check set under ``out`` from ``sources`` (texture name -> photo; default: the
    scikit-image photographs of ``photo_set``, a name of ``SKIMAGE_SETS``)."""
    from groundret.io import atomic_write_json

    out = Path(out)
    named = None if sources else photo_set
    if not sources and photo_set not in SKIMAGE_SETS:
        raise InputError(None, f"unknown photo set {photo_set!r} (known: {', '.join(SKIMAGE_SETS)})")
    sources = sources or {name: skimage_photo(name, photo_set) for name in SKIMAGE_SETS[photo_set]}
    described = {}
    for name, path in sources.items():
        entry = build_texture(out / name, name, load_photo(Path(path)), conf)
        entry["source"] = Path(path).name
        described[name] = entry
    atomic_write_json(out / "photos.json", {"generator": "groundret photos", "set": named, "conf": asdict(conf),
                                            "textures": described})
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="output dataset folder (texture folders inside)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--set", dest="photo_set", choices=sorted(SKIMAGE_SETS), default="check",
                       help="scikit-image's photographs to cut maps from: " + "; ".join(
                           f"{name}: {', '.join(files)}" for name, files in SKIMAGE_SETS.items())
                       + " (default check; ground is for held-out evaluation only)")
    which.add_argument("--images", help="comma-separated NAME=FILE photographs to cut maps from, instead of a --set")
    parser.add_argument("--seed", type=int, default=0, help="path and noise seed (default 0)")


def run(args: argparse.Namespace) -> int:
    sources = None
    if args.images:
        sources = {}
        for item in args.images.split(","):
            name, sep, file = item.partition("=")
            if not sep or not name.strip() or not file.strip():
                raise InputError(None, f"--images wants NAME=FILE items, got {item!r}")
            if not Path(file).is_file():
                raise InputError(Path(file), "image not found")
            sources[name.strip()] = Path(file.strip())
    print(main(PhotoSetConf(seed=args.seed), sources, args.out, args.photo_set))
    return 0
