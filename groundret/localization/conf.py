"""Parameters of localization by local-feature matching: matching, voting and RANSAC."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from groundret.errors import InputError
from groundret.models.local_features import FeatureConf, check_feature

MATCHERS = ("bf", "flann")


@dataclass(frozen=True)
class LocalizeConf:
    """Parameters of matching, voting and RANSAC (pixels are map pixels)."""

    feature: FeatureConf = FeatureConf()
    matcher: str = "bf"          # bf: exact (faiss flat L2 / Hamming); flann: cv2 kd-tree (float) or LSH (binary)
    ratio: float = 0.8           # Lowe ratio against the nearest neighbour at another map location
    knn: int = 8                 # neighbours searched per query descriptor
    distinct_px: float = 6.0     # neighbours closer than this on the map are the same ground point
    cell_px: float = 40.0        # voting cell of the image centre, map pixels
    angle_bin_deg: float = 20.0  # voting bin of the orientation
    min_matches: int = 8
    min_votes: int = 6
    ransac_iters: int = 1000
    inlier_px: float = 4.0
    min_inliers: int = 10
    refine_iters: int = 3
    seed: int = 0
    flann_trees: int = 4
    flann_checks: int = 128

    def check(self) -> "LocalizeConf":
        check_feature(self.feature.name)
        if self.matcher not in MATCHERS:
            raise InputError(None, f"unknown matcher {self.matcher!r} (known: {', '.join(MATCHERS)})")
        if not 0 < self.ratio <= 1:
            raise InputError(None, f"--ratio must be in (0, 1], got {self.ratio}")
        if self.feature.max_keypoints <= 0:
            raise InputError(None, f"--keypoints must be a positive integer, got {self.feature.max_keypoints}")
        for name in ("cell_px", "angle_bin_deg", "inlier_px"):
            if not getattr(self, name) > 0:
                raise InputError(None, f"{name} must be positive, got {getattr(self, name)}")
        if self.knn < 2:
            raise InputError(None, f"knn must be at least 2, got {self.knn}")
        return self

    def describe(self) -> dict:
        d = asdict(self)
        d["feature"] = self.feature.key()
        return d


def make_conf(conf: dict) -> LocalizeConf:
    """A LocalizeConf from a stage conf dict: LocalizeConf field names, plus ``feature``
    (a name, a dict of FeatureConf fields, or a FeatureConf) and ``keypoints`` (max keypoints)."""
    feat = conf.get("feature", FeatureConf())
    if isinstance(feat, str):
        feat = FeatureConf(name=feat)
    elif isinstance(feat, dict):
        feat = FeatureConf(**feat)
    if conf.get("keypoints") is not None:
        feat = replace(feat, max_keypoints=int(conf["keypoints"]))
    names = {f.name for f in fields(LocalizeConf)} - {"feature"}
    return LocalizeConf(feature=feat, **{k: conf[k] for k in names if conf.get(k) is not None}).check()
