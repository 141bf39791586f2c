"""The plain OpenCV localization pipeline, kept as an honest baseline beside the project's.

For one query image:

1. features: SIFT (``contrast_threshold``) on the min-max normalised image;
2. matching: FLANN kd-trees over every candidate reference's SIFT descriptors, whose
   keypoints are placed in map pixels through the reference poses; k = 2 neighbours and
   Lowe's ratio test (a plain one: a second neighbour that is the same ground point seen in
   another reference rejects the match, which is what the project's matcher avoids);
3. ransac: ``cv2.estimateAffinePartial2D`` (rotation, translation and scale) from query
   pixels to map pixels, RANSAC with ``ransac_px`` map pixels; the pose is that 2x3 matrix
   as a 3x3 (image -> map). No voting, no minimum inlier count beyond OpenCV's own.

No state beyond one texture: ``OpenCVBaseline`` is built from the texture's reference images
and answers queries against all references or against a candidate list.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from groundret.data.dataset import Texture
from groundret.errors import InputError
from groundret.localization.pose_estimation import QueryOutcome
from groundret.localization.texture_map import KEYPOINT_OFFSET

FLANN_KDTREE = 1  # cv2 FLANN algorithm id of randomised kd-trees
# The kd-trees draw from OpenCV's per-thread RNG (``cv::theRNG``) when they are built; it is seeded
# at every build, so that a query's result depends on nothing else that ran in the process before
# it (other queries, other tests, another worker's history).
FLANN_SEED = 0


@dataclass(frozen=True)
class BaselineConf:
    """Parameters of the plain pipeline (pixels are map pixels)."""

    contrast_threshold: float = 0.01  # SIFT; OpenCV's default 0.04 finds too few points on smooth ground
    ratio: float = 0.85               # Lowe ratio, nearest over second-nearest
    flann_trees: int = 4
    flann_checks: int = 64
    ransac_px: float = 5.0            # RANSAC reprojection threshold
    min_matches: int = 3              # fewer ratio-tested matches: no RANSAC

    def check(self) -> "BaselineConf":
        if not 0 < self.ratio <= 1:
            raise InputError(None, f"ratio must be in (0, 1], got {self.ratio}")
        for name in ("contrast_threshold", "ransac_px", "flann_trees", "flann_checks"):
            if not getattr(self, name) > 0:
                raise InputError(None, f"{name} must be positive, got {getattr(self, name)}")
        if self.min_matches < 2:
            raise InputError(None, f"min_matches must be at least 2, got {self.min_matches}")
        return self

    def describe(self) -> dict:
        return {"pipeline": "opencv", **asdict(self)}


def normalise(image: np.ndarray) -> np.ndarray:
    """(H, W) image -> (H, W) uint8 stretched to [0, 255] (a constant image becomes zeros)."""
    lo, hi = float(image.min()), float(image.max())
    scaled = (image.astype(np.float32) - lo) * (255.0 / max(hi - lo, 1e-6))
    return np.clip(scaled, 0, 255).astype(np.uint8)


class OpenCVBaseline:
    """One texture's reference SIFT features in map pixels and a FLANN index over all of them.

    Attributes:
        descriptors: (N, 128) float32, every reference's descriptors stacked.
        xy: (N, 2) float64 map positions of their keypoints.
        ref_of: (N,) int64 reference index of each row.
        offsets: (R + 1,) int64, reference r owns rows offsets[r]:offsets[r+1].
        build_ms: time to extract the references' features (``features_ms``) and build the index (``index_ms``).
    """

    def __init__(self, texture: Texture, conf: BaselineConf | None = None) -> None:
        import cv2

        self.conf = (conf or BaselineConf()).check()
        self.image_size = texture.image_size
        self._sift = cv2.SIFT_create(contrastThreshold=self.conf.contrast_threshold)
        t0 = time.perf_counter()
        xy, desc, counts = [], [], []
        for rel, T in zip(texture.database.paths, texture.database.poses):
            uv, d = self.features(texture.load_image(rel))
            xy.append(uv @ T[:2, :2].T + T[:2, 2])
            desc.append(d)
            counts.append(len(uv))
        t1 = time.perf_counter()
        self.xy = np.concatenate(xy) if xy else np.zeros((0, 2))
        self.descriptors = np.concatenate(desc) if desc else np.zeros((0, 128), np.float32)
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.ref_of = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
        self._index = self._flann(self.descriptors)
        self.build_ms = {"features_ms": (t1 - t0) * 1e3, "index_ms": (time.perf_counter() - t1) * 1e3}

    def features(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SIFT of a (H, W) image: (keypoints (n, 2) float64 in SPEC pixels, descriptors (n, 128) float32)."""
        kps, desc = self._sift.detectAndCompute(normalise(image), None)
        if desc is None or not kps:
            return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
        # OpenCV's pixel-centre coordinates to SPEC corner-origin pixels (measured, see texture_map).
        uv = np.array([kp.pt for kp in kps], np.float64) + KEYPOINT_OFFSET["sift"]
        return uv, desc.astype(np.float32)

    def _flann(self, descriptors: np.ndarray):
        import cv2

        if len(descriptors) == 0:
            return None
        cv2.setRNGSeed(FLANN_SEED)
        matcher = cv2.FlannBasedMatcher(dict(algorithm=FLANN_KDTREE, trees=self.conf.flann_trees),
                                        dict(checks=self.conf.flann_checks))
        matcher.add([descriptors])
        matcher.train()
        return matcher

    def rows(self, refs: np.ndarray) -> np.ndarray:
        """Map rows (M,) int64 of the references ``refs`` (K,), in their order."""
        parts = [np.arange(self.offsets[r], self.offsets[r + 1]) for r in np.asarray(refs, np.int64)]
        return np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64)

    def localize(self, image: np.ndarray, candidates: np.ndarray | None = None) -> QueryOutcome:
        """Pose of one (H, W) query image against all references or the ``candidates`` (K,) int.

        ``times`` holds ``features``, ``matching`` (with a per-query index over the
        candidates' rows) and ``ransac`` in ms; a failure's ``reason`` is one of
        pose_estimation's REASONS. Never raises on bad luck.
        """
        import cv2

        times = {"features": 0.0, "matching": 0.0, "ransac": 0.0}
        n_refs = len(self.offsets) - 1 if candidates is None else len(candidates)
        out = QueryOutcome(None, "", candidates=n_refs, times=times)
        t0 = time.perf_counter()
        uv, desc = self.features(image)
        t1 = time.perf_counter()
        times["features"] = (t1 - t0) * 1e3
        if candidates is None:
            rows, index = None, self._index
        else:
            rows = self.rows(candidates)
            index = self._flann(self.descriptors[rows])
        if n_refs == 0 or index is None:
            out.reason = "no candidates"
            return out
        out.keypoints = len(uv)
        if len(uv) < 2:
            out.reason = "too few keypoints"
            return out
        pairs = index.knnMatch(desc, k=2)
        good = [(a.queryIdx, a.trainIdx) for a, b in (p for p in pairs if len(p) == 2) if a.distance < self.conf.ratio * b.distance]
        q = np.array([g[0] for g in good], np.int64)
        r = np.array([g[1] for g in good], np.int64)
        if rows is not None:
            r = rows[r]
        t2 = time.perf_counter()
        times["matching"] = (t2 - t1) * 1e3
        out.matches = len(q)
        refs, counts = np.unique(self.ref_of[r], return_counts=True)
        out.ref_matches = dict(zip(refs.tolist(), counts.tolist()))
        if len(q) < self.conf.min_matches:
            out.reason = "too few matches"
            return out
        A, inl = cv2.estimateAffinePartial2D(uv[q], self.xy[r], method=cv2.RANSAC,
                                             ransacReprojThreshold=self.conf.ransac_px)
        times["ransac"] = (time.perf_counter() - t2) * 1e3
        if A is None:
            out.reason = "too few inliers"
            return out
        mask = inl.ravel().astype(bool)
        out.inliers = int(mask.sum())
        out.pose = np.vstack([A, [0.0, 0.0, 1.0]])
        refs, counts = np.unique(self.ref_of[r[mask]], return_counts=True)
        out.ref_inliers = dict(zip(refs.tolist(), counts.tolist()))
        return out
