"""Capture conditions and the image pipeline: what the camera sees under a pose.

Rendering one image: the axis-aligned bounding box of its footprint (plus a margin) is
rendered from the world function (``textures.render_patch``), warped into the camera with
the pose, then the capture condition, vignetting and sensor noise are applied in image
space and the result is quantised to 8 bits. Nothing depends on any other image, so
images render in any order, in parallel, and overlapping images show the same ground.
"""
from __future__ import annotations

import math

import numpy as np

from groundret.data.synth.textures import render_patch
from groundret.data.synth.world import FOOTPRINT_W_MM

CONDITIONS = ("normal", "otherday", "night", "occlusion", "blur")


def mixed_conditions(rng: np.random.Generator, frames: int) -> list[str]:
    """Conditions for a training sequence: runs of 8-24 frames, each run one condition."""
    out: list[str] = []
    probs = np.array([0.3, 0.175, 0.175, 0.175, 0.175])
    while len(out) < frames:
        cond = CONDITIONS[int(rng.choice(len(CONDITIONS), p=probs))]
        out.extend([cond] * int(rng.integers(8, 25)))
    return out[:frames]


# ----------------------------------------------------------------------------- image pipeline
def render_view(family: str, salt: int, pose: np.ndarray, width: int, height: int, mm_per_px: float) -> np.ndarray:
    """The ground under a pose as the camera sees it, float32 in [0, 1], before any effect."""
    import cv2

    pose = np.asarray(pose, dtype=np.float64)
    corners = pose[:2, :2] @ np.array([[0, width, width, 0], [0, 0, height, height]], float) + pose[:2, 2:3]
    margin = 3
    x0 = int(math.floor(corners[0].min())) - margin
    y0 = int(math.floor(corners[1].min())) - margin
    x1 = int(math.ceil(corners[0].max())) + margin
    y1 = int(math.ceil(corners[1].max())) + margin
    patch = render_patch(family, salt, x0, y0, x1 - x0, y1 - y0, mm_per_px)
    # image pixel (c, r) is centred on (c + .5, r + .5); patch pixel (j, i) on map (x0 + j + .5, y0 + i + .5)
    a = pose[:2, :2]
    t = a @ np.array([0.5, 0.5]) + pose[:2, 2] - np.array([x0 + 0.5, y0 + 0.5])
    m = np.concatenate([a, t[:, None]], 1)
    return cv2.warpAffine(patch, m, (width, height), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def _low_frequency(rng: np.random.Generator, width: int, height: int, cells: int = 4) -> np.ndarray:
    """A smooth random field over the image, about unit std."""
    import cv2

    g = rng.standard_normal((cells, cells + 1)).astype(np.float32)
    return cv2.resize(g, (width, height), interpolation=cv2.INTER_CUBIC)


def _radius2(width: int, height: int, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    """Squared distance from (cx, cy) (in half-diagonals, from the centre), 1 at the corners."""
    half = math.hypot(width, height) / 2
    u = (np.arange(width, dtype=np.float32) + 0.5 - width / 2) / half - cx
    v = (np.arange(height, dtype=np.float32) + 0.5 - height / 2) / half - cy
    return u[None, :] ** 2 + v[:, None] ** 2


def motion_kernel(length_px: float, angle: float) -> np.ndarray:
    """A normalised line kernel of ``length_px`` along ``angle`` (image x to y, radians)."""
    import cv2

    r = int(math.ceil(length_px / 2)) + 1
    size = 2 * r + 1
    k = np.zeros((size, size), np.uint8)
    dx, dy = 0.5 * length_px * math.cos(angle), 0.5 * length_px * math.sin(angle)
    sc = 16
    p0 = (int(round((r - dx) * sc)), int(round((r - dy) * sc)))
    p1 = (int(round((r + dx) * sc)), int(round((r + dy) * sc)))
    cv2.line(k, p0, p1, 255, 1, cv2.LINE_AA, 4)
    k = k.astype(np.float32)
    return k / max(float(k.sum()), 1e-6)


def _leaf(img: np.ndarray, rng: np.random.Generator, mm_per_px: float) -> None:
    import cv2

    h, w = img.shape
    length = rng.uniform(35, 90) / mm_per_px
    width = length * rng.uniform(0.3, 0.5)
    t = np.linspace(0, 1, 40)
    half = 0.5 * width * np.sin(np.pi * t) ** 0.8 * (1 + 0.06 * np.sin(9 * np.pi * t + rng.uniform(0, 6)))
    xs = (t - 0.5) * length
    outline = np.concatenate([np.stack([xs, half], 1), np.stack([xs[::-1], -half[::-1]], 1)])
    ang = rng.uniform(0, 2 * math.pi)
    rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    centre = np.array([rng.uniform(0, w), rng.uniform(0, h)])
    pts = outline @ rot.T + centre
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round(pts * 16).astype(np.int32)], 255, cv2.LINE_AA, 4)
    m = mask.astype(np.float32) / 255
    # shadow under the leaf, then the leaf with a lighter midrib and side veins
    shadow = cv2.GaussianBlur(np.roll(m, (3, 3), (0, 1)), (0, 0), 3)
    img *= 1 - 0.35 * shadow
    tone = rng.uniform(0.15, 0.75)
    leaf = np.full((h, w), tone, np.float32) * (1 + 0.08 * _low_frequency(rng, w, h, 6))
    veins = np.zeros((h, w), np.uint8)
    a0, a1 = pts[0], pts[len(t) - 1]
    cv2.line(veins, tuple(int(v * 16) for v in a0), tuple(int(v * 16) for v in a1), 255, 1, cv2.LINE_AA, 4)
    for k in range(3, 37, 5):
        base = np.array([xs[k], 0.0])
        tip_up = np.array([xs[min(k + 4, 39)], half[min(k + 4, 39)] * 0.8])
        tip_dn = np.array([xs[min(k + 4, 39)], -half[min(k + 4, 39)] * 0.8])
        for tip in (tip_up, tip_dn):
            p0 = base @ rot.T + centre
            p1 = tip @ rot.T + centre
            cv2.line(veins, tuple(int(v * 16) for v in p0), tuple(int(v * 16) for v in p1), 160, 1, cv2.LINE_AA, 4)
    leaf += (0.12 if tone < 0.45 else -0.12) * veins.astype(np.float32) / 255
    img += (leaf - img) * m


def _dirt(img: np.ndarray, rng: np.random.Generator, mm_per_px: float) -> None:
    import cv2

    h, w = img.shape
    mask = np.zeros((h, w), np.uint8)
    cx, cy = rng.uniform(0, w), rng.uniform(0, h)
    spread = rng.uniform(15, 45) / mm_per_px
    for _ in range(int(rng.integers(20, 80))):
        x, y = rng.normal(cx, spread), rng.normal(cy, spread * 0.7)
        r = max(0.6, rng.gamma(1.5, 1.2 / mm_per_px))
        cv2.ellipse(mask, (int(x * 16), int(y * 16)), (int(r * 16), int(r * rng.uniform(0.5, 1) * 16)),
                    rng.uniform(0, 180), 0, 360, int(rng.integers(120, 256)), -1, cv2.LINE_AA, 4)
    smear = np.exp(-((np.arange(w)[None, :] - cx) ** 2 + (np.arange(h)[:, None] - cy) ** 2) / (2 * (1.3 * spread) ** 2))
    m = np.clip(mask.astype(np.float32) / 255 + 0.5 * smear.astype(np.float32) * (0.5 + 0.5 * _low_frequency(rng, w, h, 8)), 0, 1)
    dark = rng.uniform() < 0.75
    tone = rng.uniform(0.05, 0.25) if dark else rng.uniform(0.6, 0.85)
    img += (tone - img) * m * rng.uniform(0.6, 0.95)


def _water(img: np.ndarray, rng: np.random.Generator, mm_per_px: float) -> None:
    import cv2

    h, w = img.shape
    field = _low_frequency(rng, w, h, 3) + 0.35 * _low_frequency(rng, w, h, 7)
    level = rng.uniform(0.5, 1.4)
    m = np.clip((field - level) * 3.0, 0.0, 1.0)
    m = cv2.GaussianBlur(m, (0, 0), 1.5)
    wet = img * rng.uniform(0.5, 0.75)
    wet = wet.mean() + (wet - wet.mean()) * 0.7
    glare = np.exp(-_radius2(w, h, rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4)) / rng.uniform(0.02, 0.08))
    wet = wet + rng.uniform(0.1, 0.35) * glare.astype(np.float32)
    img += (wet - img) * m
    # the puddle's rim catches the light
    rim = np.clip(1 - np.abs(m - 0.5) * 4, 0, 1)
    img += 0.06 * rim


def apply_condition(img: np.ndarray, condition: str, rng: np.random.Generator, mm_per_px: float) -> tuple[np.ndarray, float]:
    """Lighting and occluders of a capture condition (not blur; see ``capture``).

    Returns the image and the sensor-noise multiplier.
    """
    h, w = img.shape
    if condition == "otherday":
        gain = rng.uniform(0.88, 1.12)
        contrast = rng.uniform(0.85, 1.15)
        gamma = rng.uniform(0.9, 1.1)
        field = 1 + 0.07 * _low_frequency(rng, w, h, 3)
        mean = float(img.mean())
        img = ((img - mean) * contrast + mean) * gain * field
        return np.clip(img, 0, 1) ** gamma, 1.0
    if condition == "night":
        gamma = rng.uniform(1.3, 1.7)
        gain = rng.uniform(0.65, 0.9)
        r2 = _radius2(w, h, rng.uniform(-0.12, 0.12), rng.uniform(-0.12, 0.12))
        r0 = rng.uniform(0.55, 0.8)
        vignette = 1.0 / (1.0 + r2 / (r0 * r0)) ** 2
        img = np.clip(img, 0, 1) ** gamma * gain * vignette * 1.6
        return img, 3.0
    if condition == "occlusion":
        img = img.copy()
        kinds = ["leaf", "dirt", "water"]
        picks = rng.choice(3, size=int(rng.integers(1, 4)), replace=True)
        for k in picks:
            kind = kinds[int(k)]
            if kind == "leaf":
                for _ in range(int(rng.integers(1, 4))):
                    _leaf(img, rng, mm_per_px)
            elif kind == "dirt":
                _dirt(img, rng, mm_per_px)
            else:
                _water(img, rng, mm_per_px)
        return img, 1.0
    return img, 1.0


def capture(family: str, salt: int, pose: np.ndarray, width: int, height: int, condition: str, seed: int,
            travel_in_image: float = 0.0) -> np.ndarray:
    """One 8-bit gray image: world, condition, vignetting, sensor noise, quantisation.

    ``travel_in_image``: the direction of motion in image coordinates (radians), for blur.
    Deterministic in its arguments.
    """
    import cv2

    rng = np.random.default_rng(seed)
    mm_per_px = FOOTPRINT_W_MM / width
    if condition == "blur":
        length = rng.uniform(0.01, 0.03) * width
        k = motion_kernel(length, travel_in_image)
        pad = k.shape[0] // 2 + 1
        shift = np.array([[1.0, 0.0, -pad], [0.0, 1.0, -pad], [0.0, 0.0, 1.0]])
        big = render_view(family, salt, np.asarray(pose) @ shift, width + 2 * pad, height + 2 * pad, mm_per_px)
        img = cv2.filter2D(big, -1, k, borderType=cv2.BORDER_REFLECT)[pad:pad + height, pad:pad + width]
        noise_mult = 1.0
    else:
        img = render_view(family, salt, pose, width, height, mm_per_px)
        img, noise_mult = apply_condition(img, condition, rng, mm_per_px)
    # the camera: mild vignetting, shot + read noise
    img = np.clip(img, 0, 1) * (1.0 - 0.12 * _radius2(width, height))
    dn = img * 255.0
    sigma = np.sqrt(1.2 ** 2 + 0.02 * dn) * noise_mult
    dn = dn + sigma * rng.standard_normal(dn.shape, dtype=np.float32)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)
