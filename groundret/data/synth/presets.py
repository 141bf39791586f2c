"""Dataset presets: frozen descriptions of what ``groundret synth`` generates.

Per texture (the footprint is always 200 mm wide, so ``mm_per_px = 200 / W``):

- ``tiny`` (tests): 160x120, all six, 0.26 m^2, 4x4 = 16 references, ``train`` (30,
  mixed conditions) and ``test`` (16, normal). About 4 s of CPU for all six.
- ``demo``: 320x240, all six, 2.5 m^2, 15x15 = 225 references (40 % overlap),
  ``train_a`` (150, normal) and ``train_b`` (150, mixed), ``test`` (40) and ``test_otherday``,
  ``test_night``, ``test_occlusion``, ``test_blur`` (20 each). About 100 s of CPU for all
  six, run on 2 processes by default.
- ``microgps``: 640x480 by default (``--resolution 1288x964`` for the real camera), the
  real database's sizes: 12.75 to 41.76 m^2 and 2,014 to 4,043 references per texture (the
  grid overlap follows from area and count: 42-55 %), a 500-image ``test`` sequence, 100
  images per condition test and 2 x 500 training images. About 60 ms of CPU an image at
  640x480 (some 30 CPU minutes for all six).
- ``warehouse``: 160x120, concrete, 1,000 m^2 with ~41,000 references (10 % overlap),
  ``train`` (200) and ``test`` (100). About 8 ms of CPU an image; memory stays flat (only
  poses are held, images stream to disk).
"""
from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field

from groundret.errors import InputError
from groundret.data.synth.textures import FAMILIES

PRESET_NAMES = ("tiny", "demo", "microgps", "warehouse")


@dataclass(frozen=True)
class SequenceSpec:
    """A query sequence: its name, length, capture condition and split.

    ``condition`` is one of normal, otherday, night, occlusion, blur, or ``mixed`` (runs of
    frames, each run a random condition; used for training sequences).
    """

    name: str
    frames: int
    condition: str
    split: str  # "train" or "test"


@dataclass(frozen=True)
class TextureSize:
    """The mapped area of a texture and, optionally, the reference count it must hold
    (which then fixes the grid overlap instead of the preset's ``overlap``)."""

    area_m2: float
    references: int | None = None


@dataclass(frozen=True)
class Preset:
    name: str
    resolution: tuple[int, int]
    textures: tuple[str, ...]
    sizes: tuple[tuple[str, TextureSize], ...]
    sequences: tuple[SequenceSpec, ...]
    overlap: float = 0.35          # reference grid: neighbour overlap (where no count is given)
    step_mm: float = 60.0          # query frames: distance between consecutive centres
    jitter_mm: float = 1.5         # reference grid: position jitter (std)
    jitter_deg: float = 0.3        # reference grid: heading jitter (std)
    jobs: int = 1
    area_override: float | None = field(default=None)

    def size_of(self, texture: str) -> TextureSize:
        return dict(self.sizes)[texture]


def _same(area: float, refs: int | None = None) -> tuple[tuple[str, TextureSize], ...]:
    return tuple((name, TextureSize(area, refs)) for name in FAMILIES)


def _conditions(n: int) -> tuple[SequenceSpec, ...]:
    return tuple(SequenceSpec(f"test_{c}", n, c, "test") for c in ("otherday", "night", "occlusion", "blur"))


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny", resolution=(160, 120), textures=FAMILIES, sizes=_same(0.26), overlap=0.35,
        sequences=(SequenceSpec("train", 30, "mixed", "train"), SequenceSpec("test", 16, "normal", "test")),
    ),
    "demo": Preset(
        name="demo", resolution=(320, 240), textures=FAMILIES, sizes=_same(2.5), overlap=0.40,
        sequences=(SequenceSpec("train_a", 150, "normal", "train"), SequenceSpec("train_b", 150, "mixed", "train"),
                   SequenceSpec("test", 40, "normal", "test")) + _conditions(20),
        jobs=2,
    ),
    "microgps": Preset(
        name="microgps", resolution=(640, 480), textures=FAMILIES,
        sizes=(("carpet", TextureSize(12.75, 2014)), ("coarse_asphalt", TextureSize(20.6, 2580)),
               ("concrete", TextureSize(41.76, 4043)), ("fine_asphalt", TextureSize(24.8, 2890)),
               ("tiles", TextureSize(33.3, 3460)), ("wood", TextureSize(17.2, 2330))),
        sequences=(SequenceSpec("train_a", 500, "normal", "train"), SequenceSpec("train_b", 500, "mixed", "train"),
                   SequenceSpec("test", 500, "normal", "test")) + _conditions(100),
        jobs=2,
    ),
    "warehouse": Preset(
        name="warehouse", resolution=(160, 120), textures=("concrete",), sizes=_same(1000.0), overlap=0.10,
        sequences=(SequenceSpec("train", 200, "mixed", "train"), SequenceSpec("test", 100, "normal", "test")),
        jobs=2,
    ),
}


def parse_resolution(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not match:
        raise InputError(None, f"--resolution {text!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    w, h = int(match.group(1)), int(match.group(2))
    if not (32 <= w <= 8192 and 24 <= h <= 8192):
        raise InputError(None, f"--resolution {text!r}: width must be 32..8192 and height 24..8192 pixels")
    return w, h


def parse_textures(text: str | list[str] | tuple[str, ...] | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = [t.strip() for t in (text.split(",") if isinstance(text, str) else text) if t.strip()]
    if not names:
        raise InputError(None, "--textures: no texture named (choose from " + ", ".join(FAMILIES) + ")")
    for name in names:
        if name not in FAMILIES:
            raise InputError(None, f"--textures: unknown texture {name!r} (choose from {', '.join(FAMILIES)})")
    return tuple(dict.fromkeys(names))


def resolve(preset: str, textures=None, resolution=None, area_m2: float | None = None, jobs: int | None = None,
            **unknown) -> Preset:
    """The preset ``preset`` with command-line overrides applied (all validated)."""
    if unknown:
        raise TypeError(f"unknown preset overrides: {', '.join(sorted(unknown))}")
    if preset not in PRESETS:
        raise InputError(None, f"unknown preset {preset!r} (choose from {', '.join(PRESET_NAMES)})")
    p = PRESETS[preset]
    changes: dict = {}
    names = parse_textures(textures)
    if names is not None:
        changes["textures"] = names
    if resolution is not None:
        changes["resolution"] = parse_resolution(resolution) if isinstance(resolution, str) else tuple(int(v) for v in resolution)
    if area_m2 is not None:
        area = float(area_m2)
        if not (0.0 < area <= 1e6) or area != area:
            raise InputError(None, f"--area-m2 {area_m2}: must be a positive number of square metres (at most 1e6)")
        changes["area_override"] = area
    if jobs is not None:
        if int(jobs) < 1:
            raise InputError(None, f"--jobs {jobs}: must be at least 1")
        changes["jobs"] = int(jobs)
    return dataclasses.replace(p, **changes)
