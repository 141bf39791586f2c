"""Harder queries for a map that exists (``groundret stress``): strong motion blur and a dim light.

A robot relocalizes when it most needs to: after braking hard (a long motion blur) or under a
dim lamp (few photons, much noise). The synthetic and photo sets' own ``test_blur`` /
``test_night`` / ``test_lowlight`` sequences are mild; this command makes a copy of a dataset
whose evaluation sequences are its own (linked) and its ``sequence`` (default ``test``) frames
degraded harder, at the same poses, so that any method is scored on them with the usual
commands:

* ``stress_blur``: a linear motion blur of ``blur`` (low, high) x the image width, uniform in
  that range, in a random direction, then read noise;
* ``stress_dark``: the exposure divided by ``1 / dark`` (uniform in the range), with Poisson
  shot noise of ``electrons_per_level`` photons a gray level at normal exposure, read noise and
  8-bit quantisation (the photo sets' sensor model, ``photos.expose``).

The references are linked (hard links, else copies), not changed. Each texture is written to a
temporary folder and renamed into place when complete; a texture already there is kept (the
command resumes; a folder made from other data or settings is refused). Same data and seed, same
bytes.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundret.errors import InputError

SEQUENCES = ("stress_blur", "stress_dark")


@dataclass(frozen=True)
class StressConf:
    sequence: str = "test"
    blur: tuple[float, float] = (0.04, 0.08)      # blur length, x the image width
    dark: tuple[float, float] = (0.06, 0.12)      # exposure gain
    read_noise: float = 1.5                        # gray levels
    electrons_per_level: float = 16.0
    seed: int = 0

    def check(self) -> "StressConf":
        lo, hi = self.blur
        if not 0 <= lo <= hi <= 0.5:
            raise InputError(None, f"--blur wants 0 <= LOW <= HIGH <= 0.5 (x the width), got {lo},{hi}")
        lo, hi = self.dark
        if not 0 < lo <= hi <= 1:
            raise InputError(None, f"--dark wants 0 < LOW <= HIGH <= 1 (exposure gain), got {lo},{hi}")
        if self.read_noise < 0 or self.electrons_per_level <= 0:
            raise InputError(None, "read noise must be 0 or more and electrons a level positive")
        return self


def blurred(image: np.ndarray, length_px: float, angle: float, rng: np.random.Generator, read_noise: float) -> np.ndarray:
    """(H, W) uint8 under a linear motion blur of ``length_px`` along ``angle`` (radians), then
    read noise and quantisation."""
    import cv2

    from groundret.data.synth.capture import motion_kernel

    img = cv2.filter2D(image.astype(np.float32), -1, motion_kernel(length_px, angle), borderType=cv2.BORDER_REFLECT)
    return np.clip(np.rint(img + rng.normal(0.0, read_noise, img.shape)), 0, 255).astype(np.uint8)


def _rng(conf: StressConf, texture: str, sequence: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{texture}/{sequence}".encode()).digest()
    return np.random.default_rng([conf.seed, int.from_bytes(digest[:8], "little")])


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def stress_texture(texture, out: Path, conf: StressConf) -> Path:
    """Write ``out`` (a texture folder): ``texture``'s references and evaluation sequences
    (linked), and its ``conf.sequence`` degraded into the ``SEQUENCES``."""
    from groundret.data.photos import expose
    from groundret.data.pose_files import write_image_list, write_pose_file
    from groundret.io import atomic_write_json, write_image

    seq = texture.sequences.get(conf.sequence)
    if seq is None or not seq.has_poses:
        raise InputError(texture.root, f"no sequence {conf.sequence!r} with poses to degrade "
                                       f"(sequences: {', '.join(sorted(texture.sequences)) or 'none'})")
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    for rel in texture.database.paths:
        _link(texture.root / rel, tmp / rel)
    kept = [n for n in texture.test_sequences if n not in SEQUENCES]
    for name in kept:  # the texture's own evaluation sequences, linked as they are
        for rel in texture.sequences[name].paths:
            _link(texture.root / rel, tmp / rel)
        for suffix in (".txt", ".test"):
            if (texture.root / f"{name}{suffix}").is_file():
                _link(texture.root / f"{name}{suffix}", tmp / f"{name}{suffix}")
    w = texture.image_size[0]
    for name in SEQUENCES:
        rng = _rng(conf, texture.name, name)
        paths = []
        for i, rel in enumerate(seq.paths):
            image = texture.load_image(rel)
            if name == "stress_blur":
                image = blurred(image, rng.uniform(*conf.blur) * w, rng.uniform(-math.pi, math.pi), rng, conf.read_noise)
            else:
                image = expose(image.astype(np.float64), rng, rng.uniform(*conf.dark), conf.read_noise,
                               conf.electrons_per_level)
            paths.append(f"{name}/{i:06d}.png")
            write_image(tmp / paths[-1], image)
        write_pose_file(tmp / f"{name}.txt", paths, seq.poses)
        write_image_list(tmp / f"{name}.test", paths)
    atomic_write_json(tmp / "calibration.json", {"mm_per_px": texture.mm_per_px})
    atomic_write_json(tmp / "splits.json", {"train": [], "test": kept + list(SEQUENCES)})
    write_pose_file(tmp / "database.txt", list(texture.database.paths), texture.database.poses)
    os.replace(tmp, out)
    return out


def main(conf: StressConf, data: Path, out: Path, textures: list[str] | None = None) -> Path:
    """The stressed copy of the dataset ``data`` under ``out`` (one texture folder each)."""
    from groundret.data.dataset import load_dataset
    from groundret.io import atomic_write_json

    conf = conf.check()
    out = Path(out)
    if out.resolve() == Path(data).resolve():
        raise InputError(out, "the output folder must not be the dataset itself")
    dataset = load_dataset(data, textures)
    record = {"generator": "groundret stress", "source": str(data),
              "conf": {**conf.__dict__, "blur": list(conf.blur), "dark": list(conf.dark)}}
    made = out / "stress.json"
    if made.is_file() and json.loads(made.read_text(encoding="utf-8")) != record:
        raise InputError(made, "this folder was made from another dataset or with other settings; give another --out")
    out.mkdir(parents=True, exist_ok=True)
    for texture in dataset.select(textures):
        if not (out / texture.name / "database.txt").is_file():
            stress_texture(texture, out / texture.name, conf)
    atomic_write_json(made, record)
    return out


def _pair(text: str, flag: str) -> tuple[float, float]:
    try:
        values = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise InputError(None, f"{flag} wants LOW,HIGH numbers, got {text!r}") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2:
        raise InputError(None, f"{flag} wants LOW,HIGH numbers, got {text!r}")
    return values[0], values[1]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = StressConf()
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    parser.add_argument("--out", type=Path, required=True, help="output dataset folder")
    parser.add_argument("--sequence", default=d.sequence, help=f"the sequence to degrade (default {d.sequence})")
    parser.add_argument("--blur", default=f"{d.blur[0]},{d.blur[1]}",
                        help=f"motion-blur length range, x the image width (default {d.blur[0]},{d.blur[1]})")
    parser.add_argument("--dark", default=f"{d.dark[0]},{d.dark[1]}",
                        help=f"exposure-gain range of the dim frames (default {d.dark[0]},{d.dark[1]})")
    parser.add_argument("--textures", default=None, help="comma-separated texture names (default: all)")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"noise and blur seed (default {d.seed})")


def run(args: argparse.Namespace) -> int:
    from groundret.data.dataset import parse_name_list

    conf = StressConf(sequence=args.sequence, blur=_pair(args.blur, "--blur"), dark=_pair(args.dark, "--dark"),
                      seed=args.seed)
    print(main(conf, args.data, args.out, parse_name_list(args.textures)))
    return 0
