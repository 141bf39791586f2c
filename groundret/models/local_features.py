"""Local features from OpenCV, by name: a small registry checked at load time.

``Extractor(conf)(image)`` returns the ``n`` strongest keypoints by detector response and their
descriptors. ``texture_features`` extracts every image of a list once and caches the result
keyed by the texture fingerprint and the feature configuration.
"""
from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, replace
from typing import Callable

import numpy as np

from groundret.cache import cached_arrays, make_key
from groundret.errors import InputError

LEARNED = "groundret:learned"  # the descriptor of groundret.models.learned_features, not OpenCV's
GRID = "groundret:grid"  # the learned feature's keypoints (learned_features.GridDetector)

# name -> (detector factories, descriptor factories, descriptor kind). A factory is a dotted
# name resolved in cv2 only when the feature is used; the first one found wins, since
# OpenCV 5 moved AKAZE and BRISK into the contrib module (cv2.xfeatures2d).
FEATURES: dict[str, tuple[tuple[str, ...], tuple[str, ...], str]] = {
    "sift": (("SIFT_create",), ("SIFT_create",), "float"),
    "akaze": (("AKAZE_create", "xfeatures2d.AKAZE_create"), ("AKAZE_create", "xfeatures2d.AKAZE_create"), "binary"),
    "orb": (("ORB_create",), ("ORB_create",), "binary"),
    "brisk": (("BRISK_create", "xfeatures2d.BRISK_create"), ("BRISK_create", "xfeatures2d.BRISK_create"), "binary"),
    # Descriptor-only extractors (opencv-contrib): detected with SIFT's detector.
    "latch": (("SIFT_create",), ("xfeatures2d.LATCH_create",), "binary"),
    "brief": (("SIFT_create",), ("xfeatures2d.BriefDescriptorExtractor_create",), "binary"),
    # Learned (``groundret.models.learned_features``): the cnn family's dense descriptors read on
    # a grid of keypoints.
    "learned": ((GRID,), (LEARNED,), "float"),
}
# Combined types: the localize stage runs every try of the first type, then, only where none
# found a pose or the pose is weak (``LocalizeConf.confirm_inliers``), every try of the next,
# each on its own map (``FeatureConf.parts``).
COMBINED: dict[str, tuple[str, ...]] = {"sift+learned": ("sift", "learned")}

# Detector arguments that lift the detectors' own caps: ORB keeps only ``nfeatures`` points
# (500 by default, split over pyramid levels, not the strongest overall), which would cut
# keypoints before our strongest-by-response selection.
EXTRACTION_VERSION = 3  # bump when extraction changes: part of every feature cache key

DETECTOR_KWARGS: dict[str, dict] = {
    "orb": {"nfeatures": 100_000},
}


NORMALIZATIONS = ("none", "stretch", "flatten", "denoise")
DENOISE_SIGMA_PX = 1.5  # the Gaussian of ``denoise``, in pixels of the image as detected


@dataclass(frozen=True)
class FeatureConf:
    """What to extract: feature type and the number of strongest keypoints kept.

    ``normalize``: ``stretch`` maps the image's 0.5th to 99.5th intensity percentiles onto
    0-255 before detection, so that a dim or flat image (night, a 4x gain drop, a worn floor)
    gives its detector the same contrast as a bright one; ``flatten`` first divides the image by
    its own low-pass (``flatten_illumination``: a spot light or vignette); ``denoise`` smooths it
    by a Gaussian of ``DENOISE_SIGMA_PX`` before flattening, for dim images whose sensor noise
    outweighs the texture's finest detail; ``none`` detects on the image as it is. ``contrast_threshold``: SIFT's (and the SIFT detector's of latch/brief) contrast
    threshold, None for OpenCV's default (0.04); a lower one finds the weaker keypoints of
    blurred or low-contrast images, and ``max_keypoints`` still keeps only the strongest.
    ``select``: ``response`` keeps the strongest keypoints overall (rows strongest first);
    ``scale`` keeps the same share of every octave of keypoint size, strongest first within
    each, so that coarse keypoints, the ones a blurred image still has, are kept beside the
    fine ones that dominate by response (rows in that balanced order).
    """

    name: str = "sift"
    max_keypoints: int = 1000
    downscale: float = 1.0  # extract on an image resized by this factor; keypoints in full-res pixels
    normalize: str = "none"
    contrast_threshold: float | None = None
    select: str = "response"
    model: str = ""  # the learned descriptor's cnn checkpoint ("": the shipped one); other types ignore it

    @property
    def learned(self) -> bool:
        """Whether this type reads the learned descriptor (``learned`` alone or combined)."""
        return any(LEARNED in FEATURES.get(p, ((), (), ""))[1] for p in COMBINED.get(self.name, (self.name,)))

    def parts(self) -> list["FeatureConf"]:
        """The types a combined type tries in turn (``COMBINED``), each with these settings;
        ``[self]`` for any other type."""
        return [replace(self, name=p) for p in COMBINED[self.name]] if self.name in COMBINED else [self]

    @property
    def on_grid(self) -> bool:
        """Whether the detector places the keypoints on a grid (``learned``: ``GridDetector``)."""
        return FEATURES.get(self.name, ((), (), ""))[0] == (GRID,)

    def grid(self, image_size: tuple[int, int]) -> tuple[float, int]:
        """Where the detector places keypoints on a grid (``on_grid``), on full-resolution images
        of ``image_size`` (W, H): (its spacing in full-resolution pixels, its number of points);
        (0.0, 0) for the detectors that find their keypoints in the image."""
        if not self.on_grid:
            return 0.0, 0
        from groundret.models.learned_features import grid_layout

        size = (max(1, int(round(image_size[0] * self.downscale))), max(1, int(round(image_size[1] * self.downscale))))
        xs, ys, step = grid_layout(self.model, size)
        return step / self.downscale, len(xs) * len(ys)

    def key(self) -> dict:
        d = asdict(self)
        # Fields at their defaults stay out of the key: caches made before they existed stay valid.
        for name, default in (("normalize", "none"), ("contrast_threshold", None), ("select", "response")):
            if d[name] == default:
                del d[name]
        del d["model"]
        if self.learned:  # the network's weights, not its file name, decide the descriptors
            from groundret.models.learned_features import descriptor_digest

            d["descriptor_model"] = descriptor_digest(self.model)
        return d


def _resolve(path: str):
    import cv2

    obj = cv2
    for part in path.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return None
    return obj


def _factory(paths: tuple[str, ...] | str) -> Callable:
    """The first of ``paths`` this OpenCV has; an InputError naming the fix where none is."""
    import cv2

    paths = (paths,) if isinstance(paths, str) else paths
    if paths == (LEARNED,):
        from groundret.models.learned_features import LearnedDescriptor

        return LearnedDescriptor
    if paths == (GRID,):
        from groundret.models.learned_features import GridDetector

        return GridDetector
    for path in paths:
        obj = _resolve(path)
        if obj is not None:
            return obj
    raise InputError(None, f"this OpenCV ({cv2.__version__}) has no {' or '.join('cv2.' + p for p in paths)}; "
                     "install opencv-contrib-python-headless (the same version, in place of opencv-python-headless) for it")


def check_feature(name: str, combined: bool = False) -> str:
    """Validate a feature name against the registry and the installed OpenCV. ``combined``: a
    combined type (``COMBINED``, each of its parts checked) is accepted; only the localize stage,
    which tries the parts in turn, takes one. Elsewhere one is refused as unknown."""
    if name in COMBINED:
        if not combined:
            raise InputError(None, f"unknown feature type {name!r} here: it tries {' then '.join(COMBINED[name])} in turn, "
                                   f"which only localize does (known: {', '.join(FEATURES)})")
        for part in COMBINED[name]:
            check_feature(part)
        return name
    if name not in FEATURES:
        known = (*FEATURES, *COMBINED) if combined else FEATURES
        raise InputError(None, f"unknown feature type {name!r} (known: {', '.join(known)})")
    det, desc, _ = FEATURES[name]
    _factory(det)
    _factory(desc)
    return name


def available_features() -> list[str]:
    out = []
    for name in (*FEATURES, *COMBINED):
        try:
            check_feature(name, combined=True)
        except InputError:
            continue
        out.append(name)
    return out


def is_binary(name: str) -> bool:
    return FEATURES[name][2] == "binary"


class Extractor:
    """A configured OpenCV detector + descriptor. Not thread-safe; make one per worker."""

    def __init__(self, conf: FeatureConf) -> None:
        if conf.name in COMBINED:
            raise ValueError(f"{conf.name} is tried part by part: make an Extractor of each of conf.parts()")
        check_feature(conf.name)
        det, desc, _ = FEATURES[conf.name]
        self.conf = conf
        if conf.select not in ("response", "scale"):
            raise InputError(None, f"unknown keypoint selection {conf.select!r} (known: response, scale)")
        if conf.normalize not in NORMALIZATIONS:
            raise InputError(None, f"unknown normalization {conf.normalize!r} (known: {', '.join(NORMALIZATIONS)})")
        kwargs = dict(DETECTOR_KWARGS.get(conf.name, {}))
        if conf.contrast_threshold is not None and det != (GRID,):  # the grid has no threshold
            if det != ("SIFT_create",):
                raise InputError(None, f"a contrast threshold applies to SIFT detection, not to {conf.name}")
            kwargs["contrastThreshold"] = float(conf.contrast_threshold)
        # Detect generously, then keep the strongest: detectors' own caps are not by response.
        self.detector = _factory(det)(conf.model) if det == (GRID,) else _factory(det)(**kwargs)
        if desc == (LEARNED,):
            self.descriptor = _factory(desc)(conf.model)
        else:
            self.descriptor = self.detector if desc == det else _factory(desc)()
        # (D, dtype) of the descriptors, so that empty results concatenate with full ones.
        self.descriptor_dim = int(self.descriptor.descriptorSize())
        self.descriptor_dtype = np.float32 if not is_binary(conf.name) else np.uint8

    def _order(self, kps: list) -> np.ndarray:
        """Keypoint indices in selection order (see ``FeatureConf.select``)."""
        response = np.array([k.response for k in kps], np.float64)
        if self.conf.select != "scale" or len(kps) == 0:
            return np.argsort(-response, kind="stable")
        band = np.floor(np.log2(np.maximum([k.size for k in kps], 1e-3))).astype(np.int64)
        order = np.lexsort((-response, band))  # by band, strongest first within it
        sorted_band = band[order]
        starts = np.searchsorted(sorted_band, sorted_band, side="left")
        ends = np.searchsorted(sorted_band, sorted_band, side="right")
        share = (np.arange(len(order)) - starts + 0.5) / (ends - starts)  # position within the band, 0..1
        rank = np.empty(len(order))
        rank[order] = share
        return np.lexsort((-response, rank))

    def empty(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((0, 4), np.float32), np.zeros((0, self.descriptor_dim), self.descriptor_dtype)

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints and descriptors of one (H, W) uint8 image.

        Returns:
            keypoints (n, 4) float32: x, y (full-resolution pixels), response, angle (degrees);
            descriptors (n, D): float32 (SIFT) or uint8 (binary). n <= conf.max_keypoints.
            Rows are sorted by response, strongest first.
        """
        import cv2

        scale = self.conf.downscale
        work = image if scale == 1.0 else cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        work = normalized(work, self.conf.normalize)
        n = self.conf.max_keypoints
        kps = self.detector.detect(work, None)
        # A separate descriptor drops keypoints near the border: describe a margin more, then cut.
        want = n if self.descriptor is self.detector else 2 * n
        if len(kps) > want:
            order = self._order(kps)[:want]
            kps = [kps[i] for i in order]
        if not kps:
            return self.empty()
        kps, desc = self.descriptor.compute(work, kps)
        if desc is None or not kps:
            return self.empty()
        # In selection order, always: the first m rows of an image are then the m it would keep.
        order = self._order(kps)[:n]
        kps, desc = [kps[i] for i in order], desc[order]
        pts = np.array([(k.pt[0] / scale, k.pt[1] / scale, k.response, k.angle) for k in kps], dtype=np.float32)
        return pts, desc


def normalized(image: np.ndarray, normalize: str) -> np.ndarray:
    """(H, W) uint8 -> the image a detector sees under ``normalize`` (NORMALIZATIONS; see
    ``FeatureConf``): uint8, except ``none``, which returns ``image`` itself."""
    import cv2

    if normalize == "stretch":
        return stretch_contrast(image)
    if normalize == "flatten":
        return stretch_contrast(flatten_illumination(image))
    if normalize == "denoise":
        return stretch_contrast(flatten_illumination(cv2.GaussianBlur(image.astype(np.float32), (0, 0), DENOISE_SIGMA_PX)))
    return image


def image_contrast(image: np.ndarray, low: float = 0.5, high: float = 99.5) -> float:
    """The spread of an image's intensities: its ``high``-th minus its ``low``-th percentile (gray levels)."""
    lo, hi = np.percentile(image, (low, high))
    return float(hi - lo)


def flatten_illumination(image: np.ndarray, scale: float = 0.125) -> np.ndarray:
    """(H, W) uint8 divided by its own low-pass (a Gaussian of ``scale`` x the width): an LED's
    spot or a vignette becomes flat, the texture's local contrast stays. float32 result."""
    import cv2

    img = image.astype(np.float32)
    low = cv2.GaussianBlur(img, (0, 0), max(1.0, scale * image.shape[1]))
    return img / np.maximum(low, 1.0)


def stretch_contrast(image: np.ndarray, low: float = 0.5, high: float = 99.5) -> np.ndarray:
    """(H, W) uint8 with its ``low``-th to ``high``-th intensity percentiles mapped onto 0-255."""
    lo, hi = np.percentile(image, (low, high))
    if hi <= lo:
        return np.clip(image, 0, 255).astype(np.uint8)
    scaled = (image.astype(np.float32) - float(lo)) * (255.0 / float(hi - lo))
    return np.clip(scaled + 0.5, 0, 255).astype(np.uint8)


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


def extraction_threads(jobs: int) -> int:
    """Threads for ``jobs`` independent feature extractions: one more than the cores (OpenCV's own
    parallel sections leave a core idle between them; 3 threads on 2 cores: benchmarks, section bow)."""
    import os

    return max(1, min(jobs, (os.cpu_count() or 1) + 1, 8))


def extract_images(load: Callable[[str], np.ndarray], paths: list[str] | tuple[str, ...], conf: FeatureConf,
                   desc: str = "features", threads: int | None = None) -> FeatureSet:
    """Extract features of every image in ``paths`` (loaded by ``load``), in order.

    ``threads``: extractions run side by side (one extractor per thread; OpenCV releases the
    GIL); None: ``extraction_threads``. The result does not
    depend on it.
    """
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    local = threading.local()

    def one(rel: str) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(local, "extractor"):
            local.extractor = Extractor(conf)
        return local.extractor(load(rel))

    empty_k, empty_d = Extractor(conf).empty()
    kps, descs, counts = [], [], [0]
    with ThreadPoolExecutor(threads or extraction_threads(len(paths))) as pool:
        for k, d in tqdm(pool.map(one, paths), total=len(paths), desc=desc, unit="img", disable=not sys.stderr.isatty(), leave=False):
            kps.append(k)
            descs.append(d)
            counts.append(len(k))
    return FeatureSet(
        np.concatenate(kps) if kps else empty_k,
        np.concatenate(descs) if descs else empty_d,
        np.cumsum(counts).astype(np.int64),
    )


class _NotCached(Exception):
    pass


def texture_features(texture, paths: list[str] | tuple[str, ...] | None = None, conf: FeatureConf = FeatureConf(),
                     blur_sigma: float = 0.0, only_cached: bool = False) -> FeatureSet | None:
    """Cached features of ``paths`` of a texture (default: its reference images).

    ``blur_sigma`` > 0: of the images after a Gaussian blur of that standard deviation (pixels),
    for the blurred reference variants of ``groundret.models.netvlad``. ``only_cached``: None
    where the cache does not hold them (nothing is extracted).
    """
    import cv2

    paths = tuple(texture.database.paths if paths is None else paths)
    blur = {"blur_sigma": float(blur_sigma)} if blur_sigma > 0 else {}
    key = make_key(kind="features", version=EXTRACTION_VERSION, texture=texture.files_fingerprint(paths), paths=paths,
                   conf=conf.key(), opencv=cv2.__version__, **blur)

    def load(rel: str) -> np.ndarray:
        image = texture.load_image(rel)
        return cv2.GaussianBlur(image, (0, 0), float(blur_sigma)) if blur_sigma > 0 else image

    def compute() -> dict[str, np.ndarray]:
        if only_cached:
            raise _NotCached
        fs = extract_images(load, paths, conf, desc=f"{conf.name} {texture.name}")
        return {"keypoints": fs.keypoints, "descriptors": fs.descriptors, "offsets": fs.offsets}

    try:
        arrays = cached_arrays("features", key, compute)
    except _NotCached:
        return None
    return FeatureSet(arrays["keypoints"], arrays["descriptors"], arrays["offsets"])
