"""Local features from OpenCV, by name: a small registry checked at load time.

``extract(image, conf)`` returns the ``n`` strongest keypoints by detector response and their
descriptors. ``texture_features`` extracts every image of a list once and caches the result
keyed by the texture fingerprint and the feature configuration.
"""
from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, replace
from typing import Callable

import numpy as np

from .cache import cached_arrays, make_key
from .errors import InputError

# name -> (detector factory name, descriptor factory name, descriptor kind)
# A factory name is resolved in cv2 (or cv2.xfeatures2d) only when the feature is used.
FEATURES: dict[str, tuple[str, str, str]] = {
    "sift": ("SIFT_create", "SIFT_create", "float"),
    "akaze": ("AKAZE_create", "AKAZE_create", "binary"),
    "orb": ("ORB_create", "ORB_create", "binary"),
    "brisk": ("BRISK_create", "BRISK_create", "binary"),
    # Descriptor-only extractors (opencv-contrib): detected with SIFT's detector.
    "latch": ("SIFT_create", "xfeatures2d.LATCH_create", "binary"),
    "brief": ("SIFT_create", "xfeatures2d.BriefDescriptorExtractor_create", "binary"),
}


@dataclass(frozen=True)
class FeatureConf:
    """What to extract: feature type and the number of strongest keypoints kept."""

    name: str = "sift"
    max_keypoints: int = 1000
    downscale: float = 1.0  # extract on an image resized by this factor; keypoints in full-res pixels

    def key(self) -> dict:
        return asdict(self)


def _factory(path: str) -> Callable:
    import cv2

    obj = cv2
    for part in path.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise InputError(None, f"this OpenCV ({cv2.__version__}) has no {path}; install opencv-contrib-python-headless for it")
    return obj


def check_feature(name: str) -> str:
    """Validate a feature name against the registry and the installed OpenCV."""
    if name not in FEATURES:
        raise InputError(None, f"unknown feature type {name!r} (known: {', '.join(FEATURES)})")
    det, desc, _ = FEATURES[name]
    _factory(det)
    _factory(desc)
    return name


def available_features() -> list[str]:
    out = []
    for name in FEATURES:
        try:
            check_feature(name)
        except InputError:
            continue
        out.append(name)
    return out


def is_binary(name: str) -> bool:
    return FEATURES[name][2] == "binary"


class Extractor:
    """A configured OpenCV detector + descriptor. Not thread-safe; make one per worker."""

    def __init__(self, conf: FeatureConf) -> None:
        check_feature(conf.name)
        det, desc, _ = FEATURES[conf.name]
        self.conf = conf
        # Detect generously, then keep the strongest: detectors' own caps are not by response.
        self.detector = _factory(det)()
        self.descriptor = self.detector if desc == det else _factory(desc)()

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints and descriptors of one (H, W) uint8 image.

        Returns:
            keypoints (n, 4) float32: x, y (full-resolution pixels), response, angle (degrees);
            descriptors (n, D): float32 (SIFT) or uint8 (binary). n <= conf.max_keypoints.
        """
        import cv2

        scale = self.conf.downscale
        work = image if scale == 1.0 else cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        kps = self.detector.detect(work, None)
        if len(kps) > self.conf.max_keypoints:
            order = np.argsort([-k.response for k in kps], kind="stable")[: self.conf.max_keypoints]
            kps = [kps[i] for i in order]
        if not kps:
            return _empty(self.conf.name)
        kps, desc = self.descriptor.compute(work, kps)
        if desc is None or not kps:
            return _empty(self.conf.name)
        pts = np.array([(k.pt[0] / scale, k.pt[1] / scale, k.response, k.angle) for k in kps], dtype=np.float32)
        return pts, desc


def _empty(name: str) -> tuple[np.ndarray, np.ndarray]:
    dim, dtype = (128, np.float32) if not is_binary(name) else (32, np.uint8)
    return np.zeros((0, 4), np.float32), np.zeros((0, dim), dtype)


@dataclass(frozen=True)
class FeatureSet:
    """Features of many images, concatenated.

    Attributes:
        keypoints: (N, 4) float32 x, y, response, angle for all images.
        descriptors: (N, D).
        offsets: (M + 1,) int64: image i owns rows offsets[i]:offsets[i+1].
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def image(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.offsets[i], self.offsets[i + 1]
        return self.keypoints[a:b], self.descriptors[a:b]


def extract_images(load: Callable[[str], np.ndarray], paths: list[str] | tuple[str, ...], conf: FeatureConf,
                   desc: str = "features") -> FeatureSet:
    """Extract features of every image in ``paths`` (loaded by ``load``), in order."""
    from tqdm import tqdm

    extractor = Extractor(conf)
    kps, descs, counts = [], [], [0]
    for rel in tqdm(paths, desc=desc, unit="img", disable=not sys.stderr.isatty(), leave=False):
        k, d = extractor(load(rel))
        kps.append(k)
        descs.append(d)
        counts.append(len(k))
    empty_k, empty_d = _empty(conf.name)
    return FeatureSet(
        np.concatenate(kps) if kps else empty_k,
        np.concatenate(descs) if descs else empty_d,
        np.cumsum(counts).astype(np.int64),
    )


def texture_features(texture, paths: list[str] | tuple[str, ...] | None = None, conf: FeatureConf = FeatureConf()) -> FeatureSet:
    """Cached features of ``paths`` of a texture (default: its reference images)."""
    import cv2

    paths = tuple(texture.database.paths if paths is None else paths)
    key = make_key(kind="features", texture=texture.fingerprint(), paths=paths, conf=conf.key(), opencv=cv2.__version__)

    def compute() -> dict[str, np.ndarray]:
        fs = extract_images(texture.load_image, paths, conf, desc=f"{conf.name} {texture.name}")
        return {"keypoints": fs.keypoints, "descriptors": fs.descriptors, "offsets": fs.offsets}

    arrays = cached_arrays("features", key, compute)
    return FeatureSet(arrays["keypoints"], arrays["descriptors"], arrays["offsets"])


def with_keypoints(conf: FeatureConf, n: int) -> FeatureConf:
    return replace(conf, max_keypoints=int(n))
