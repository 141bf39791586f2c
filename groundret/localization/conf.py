"""Parameters of localization by local-feature matching: features, matching, voting and RANSAC.

One set of defaults works from 128x96 to 1288x964 pixels: every pixel parameter is a fraction
of the image width (``cell``, ``inlier``, ``distinct``) and the keypoint budget is a density
per image area, so ``for_image`` turns them into pixels for one texture's image size. An
explicit ``cell_px`` / ``inlier_px`` / ``distinct_px`` or ``feature.max_keypoints`` overrides
them. Features are detected on a contrast-stretched image with a low SIFT contrast threshold
(``groundret.models.local_features``): a dim, flat or blurred image keeps enough keypoints,
and the budget keeps only the strongest.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from groundret.errors import InputError
from groundret.models.local_features import COMBINED, NORMALIZATIONS, FeatureConf, check_feature

# bf: exact search on the fastest back end here (the bfloat16 screen where the CPU has
# bfloat16 matrix units; else a torch product for a top-k's few references, faiss flat for
# all); bf16 / torch / faiss: that back end whatever the size (timings side by side); flann:
# approximate kd-tree (float) or LSH (binary), as OpenCV's; ivf: approximate, faiss's inverted
# file (maps of millions of descriptors: a paper-scale texture against all its references).
MATCHERS = ("bf", "bf16", "torch", "faiss", "ivf", "flann")
# Settings of a top k's wider tries (rings, the whole map): against all references they do nothing.
TOP_K_ONLY = ("first_candidates", "expand_candidates", "retrieval_depth", "whole_map_fallback", "max_ring_fraction",
              "bounded_rings")
# The RANSAC inlier threshold is at least this many grid steps where the keypoints lie on a grid
# (``FeatureConf.grid``): a grid point's true match falls anywhere between the map's grid points.
GRID_INLIER = 0.75
# A reference keeps this share of its grid points, the strongest; the query keeps them all, since
# ``pose_estimation.subcell`` reads a match's grid neighbours on the query's side. Half the map's
# rows: half the matching time, and on the check photos and the demo floors' stressed queries no
# fewer localized.
GRID_REFERENCE_SHARE = 0.5
DEFAULT_FEATURE = FeatureConf("sift", max_keypoints=0, normalize="stretch", contrast_threshold=0.01, select="scale")


@dataclass(frozen=True)
class LocalizeConf:
    """Parameters of localization; pixel fields are map pixels (the image pixels of the poses).

    ``feature.max_keypoints`` 0 means a budget that grows with the square root of the image
    area, ``keypoints_at_320x240`` there (400 at 128x96, 2,000 at 640x480, 4,000 at 1288x964),
    at least ``min_keypoints``: matching cost grows with the product of the query's and the
    map's keypoints, so a linear law would make big images quadratically slower for little
    gain. References keep ``reference_keypoint_factor`` times as many. Keypoints are kept
    by octave of size (``select="scale"``), so that a blurred query's coarse keypoints are
    among the references'.
    """

    feature: FeatureConf = DEFAULT_FEATURE
    keypoints_at_320x240: int = 1000
    min_keypoints: int = 150
    reference_keypoint_factor: float = 1.0
    # A query that finds no pose is tried again with each of these normalizations in turn,
    # comma-separated: "flatten" its illumination flattened (an LED's spot, a vignette at night),
    # "denoise" smoothed first (a dim image's sensor noise); "none" turns the retries off.
    retry_normalize: str = "flatten,denoise"
    # A top k's first this many candidates (the retrieval's best) are tried alone first, at
    # every scale as the candidates are: where the retrieval ranks the place near the top, as
    # it does for most queries, the pose is found against a fraction of the rows; the others
    # go on to all k as before. 0: off; nothing where k is not more than it.
    first_candidates: int = 0
    # A query that finds no pose among its retrieved candidates is tried again against them and
    # every reference that overlaps them on the map, up to this many rings out (0: never).
    expand_candidates: int = 2
    # Then, where the retrievals file ranks more than k references, against its top
    # ``retrieval_depth`` x k (a retrieval that put the right place a little past k). 1 (the
    # default): never. At paper scale on wood, depth 5 took 3 of the 6 whole-map fallbacks of a
    # top 100 and cost the rest its own search: the same successes and mean time.
    retrieval_depth: int = 1
    # Then, as the last resort, against the whole map (a retrieval that found the wrong place:
    # the robot is still localized, at a whole-map search's cost). Its index is built once per
    # texture, when a query first needs it. Where it follows, a ring holding more than
    # ``max_ring_fraction`` of the map is not made: a ring is gathered and searched at full
    # resolution, the whole map's prebuilt index coarse first, so a big ring costs more than the
    # whole map (at paper scale a ring of 737 of 3,481 references took 742 ms of matching where
    # the whole map took 175).
    whole_map_fallback: bool = True
    max_ring_fraction: float = 0.1
    # Rings capped at ``max_ring_fraction`` of the map even without the whole-map fallback (a
    # feature store sets it: a query then never reads more than that share of the map).
    bounded_rings: bool = False
    # A first, coarse try: the query resized by this factor against the references' features at
    # the same scale (a quarter of the pixels: features and matching ~3x faster), with a budget
    # smaller by the same factor. Most queries find their pose there; the full-resolution tries
    # above run only for those that do not. 1: no coarse try; none either where the resized
    # image would be narrower than ``coarse_min_width`` pixels (too few keypoints to matter).
    coarse_scale: float = 0.5
    coarse_min_width: int = 160
    matcher: str = "bf"
    ratio: float = 0.85          # Lowe ratio against the nearest neighbour at another map location
    knn: int = 8                 # neighbours searched per query descriptor
    distinct: float = 0.02       # x width: neighbours closer than this on the map are the same ground point
    cell: float = 0.125          # x width: voting cell of the image centre
    angle_bin_deg: float = 20.0  # voting bin of the orientation
    min_matches: int = 5
    min_votes: int = 4
    ransac_iters: int = 1000
    inlier: float = 0.0125       # x width: RANSAC inlier threshold (at least 1.5 px)
    min_inliers: int = 6
    # A combined feature type (``sift+learned``): a pose of one part with fewer inliers than
    # this is weak (a few agreeing matches can be chance), so the next part is tried too, on
    # the candidate set that gave it, and the pose with more inliers kept. 0: the first part's
    # pose is always kept.
    confirm_inliers: int = 10
    refine_iters: int = 3
    seed: int = 0
    flann_trees: int = 4
    flann_checks: int = 128
    ivf_probe: int = 16          # matcher "ivf": inverted-file cells searched per descriptor
    # Keypoints of each reference in the map (its first, i.e. strongest by the selection, ones);
    # None: all. Fewer make a big map faster to search; Micro-GPS samples 50.
    map_keypoints: int | None = None
    # Float descriptors projected onto this many principal components of the map's own
    # (``descriptor_pca``; Micro-GPS matches 8-d ones) before matching; None: as extracted.
    descriptor_dims: int | None = None
    cell_px: float | None = None
    inlier_px: float | None = None
    distinct_px: float | None = None

    def check(self) -> "LocalizeConf":
        check_feature(self.feature.name, combined=True)
        if self.matcher not in MATCHERS:
            raise InputError(None, f"unknown matcher {self.matcher!r} (known: {', '.join(MATCHERS)})")
        if not 0 < self.ratio <= 1:
            raise InputError(None, f"ratio must be in (0, 1], got {self.ratio}")
        if self.feature.max_keypoints < 0:
            raise InputError(None, f"keypoints must be a positive integer (0: by image size), got {self.feature.max_keypoints}")
        for name in ("cell", "angle_bin_deg", "inlier", "distinct", "keypoints_at_320x240", "reference_keypoint_factor"):
            if not getattr(self, name) > 0:
                raise InputError(None, f"{name} must be positive, got {getattr(self, name)}")
        for name in ("cell_px", "inlier_px", "distinct_px"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise InputError(None, f"{name} must be positive, got {value}")
        for name in self.retry_normalize.split(","):
            if name not in NORMALIZATIONS:
                raise InputError(None, f"unknown retry normalization {name!r} (known: {', '.join(NORMALIZATIONS)})")
        if self.first_candidates < 0:
            raise InputError(None, f"first_candidates must be 0 (off) or more, got {self.first_candidates}")
        if self.expand_candidates < 0:
            raise InputError(None, f"expand_candidates must be 0 or more, got {self.expand_candidates}")
        if self.retrieval_depth < 1:
            raise InputError(None, f"retrieval_depth must be a positive integer (1: never), got {self.retrieval_depth}")
        if not 0 < self.max_ring_fraction <= 1:
            raise InputError(None, f"max_ring_fraction must be in (0, 1], got {self.max_ring_fraction}")
        if self.ivf_probe < 1:
            raise InputError(None, f"ivf_probe must be a positive integer, got {self.ivf_probe}")
        if self.map_keypoints is not None and self.map_keypoints < 1:
            raise InputError(None, f"map_keypoints must be a positive integer, got {self.map_keypoints}")
        if not 0 < self.coarse_scale <= 1:
            raise InputError(None, f"coarse_scale must be in (0, 1] (1: no coarse try), got {self.coarse_scale}")
        if self.coarse_min_width < 1:
            raise InputError(None, f"coarse_min_width must be a positive integer, got {self.coarse_min_width}")
        if self.descriptor_dims is not None and self.descriptor_dims < 1:
            raise InputError(None, f"descriptor_dims must be a positive integer, got {self.descriptor_dims}")
        if self.descriptor_dims is not None and self.feature.name in COMBINED:
            raise InputError(None, f"descriptor_dims projects one descriptor; {self.feature.name} has several")
        if self.feature.learned:
            from groundret.models.learned_features import load_trunk

            load_trunk(self.feature.model)  # a missing or foreign checkpoint: refused before any query
        if self.confirm_inliers < 0:
            raise InputError(None, f"confirm_inliers must be 0 (off) or more, got {self.confirm_inliers}")
        if self.knn < 2:
            raise InputError(None, f"knn must be at least 2, got {self.knn}")
        return self

    def query_keypoints(self, image_size: tuple[int, int]) -> int:
        if self.feature.max_keypoints:
            return int(self.feature.max_keypoints)
        grid = self.feature.grid(image_size)[1]
        if grid:  # every point of a keypoint grid (at most 48 x 36): subcell reads their neighbours
            return grid
        w, h = image_size
        return max(self.min_keypoints, int(round(self.keypoints_at_320x240 * math.sqrt(w * h / (320.0 * 240.0)))))

    def for_image(self, image_size: tuple[int, int]) -> "LocalizeConf":
        """This configuration in pixels for images of ``image_size`` (W, H)."""
        w = float(image_size[0])
        grid_step = self.feature.grid(image_size)[0]
        return replace(self, feature=replace(self.feature, max_keypoints=self.query_keypoints(image_size)),
                       cell_px=self.cell_px or self.cell * w,
                       inlier_px=self.inlier_px or max(1.5, self.inlier * w, GRID_INLIER * grid_step),
                       distinct_px=self.distinct_px or self.distinct * w)

    def coarse(self, image_size: tuple[int, int]) -> "LocalizeConf | None":
        """The configuration of the coarse first try for images of ``image_size`` (W, H), in
        pixels like ``for_image``'s (the pixel parameters are map pixels, the same at every
        scale); None where there is no coarse try."""
        if self.coarse_scale >= 1 or image_size[0] * self.feature.downscale * self.coarse_scale < self.coarse_min_width:
            return None
        full = self.for_image(image_size)
        budget = max(self.min_keypoints, int(round(full.feature.max_keypoints * self.coarse_scale)))
        feature = replace(full.feature, downscale=self.feature.downscale * self.coarse_scale, max_keypoints=budget)
        if not self.feature.max_keypoints and feature.on_grid:  # a grid's every point, as at full size
            feature = replace(feature, max_keypoints=feature.grid(image_size)[1])
        return replace(full, feature=feature, coarse_scale=1.0)

    def tries(self, image_size: tuple[int, int]) -> list[list["LocalizeConf"]]:
        """The configurations of a query's tries on images of ``image_size`` (W, H), pass by pass:
        a combined feature type's parts in turn (``FeatureConf.parts``), each at the coarse
        scale (where there is one) and then at full resolution, in pixels (``for_image``)."""
        out = []
        for feature in self.feature.parts():
            part = replace(self, feature=feature)
            out.append([c for c in (part.coarse(image_size), part.for_image(image_size)) if c is not None])
        return out

    def query_features(self) -> list[FeatureConf]:
        """The query's features, try by try: as detected, then with each retry normalization."""
        retries = [n for n in dict.fromkeys(self.retry_normalize.split(",")) if n not in ("none", self.feature.normalize)]
        return [self.feature] + [replace(self.feature, normalize=n) for n in retries]

    def reference_feature(self, image_size: tuple[int, int]) -> FeatureConf:
        """The features of the map's references: the query's, with ``reference_keypoint_factor`` x the budget
        (on a keypoint grid, ``GRID_REFERENCE_SHARE`` of it: the strongest points)."""
        n = self.query_keypoints(image_size)
        share = GRID_REFERENCE_SHARE if self.feature.on_grid else 1.0
        return replace(self.feature, max_keypoints=int(math.ceil(n * self.reference_keypoint_factor * share)))

    def describe(self) -> dict:
        d = asdict(self)
        d["feature"] = self.feature.key()
        if self.feature.learned:  # the checkpoint's digest is in the key; its file, for a rerun
            d["feature"]["model"] = self.feature.model
        return d


def feature_defaults(name: str) -> FeatureConf:
    """The localization's feature defaults for a feature type: contrast-stretched, budget by image
    size, and SIFT's low contrast threshold where the type detects with SIFT."""
    from groundret.models.local_features import FEATURES

    check_feature(name, combined=True)
    sift_detector = any(FEATURES[part][0] == ("SIFT_create",) for part in COMBINED.get(name, (name,)))
    return replace(DEFAULT_FEATURE, name=name, contrast_threshold=DEFAULT_FEATURE.contrast_threshold if sift_detector else None)


def make_conf(conf: dict) -> LocalizeConf:
    """A LocalizeConf from a stage conf dict: LocalizeConf field names, plus ``feature``
    (a name, a dict of FeatureConf fields, or a FeatureConf), ``keypoints`` (max keypoints) and
    ``feature_model`` (the learned descriptor's checkpoint)."""
    feat = conf.get("feature", DEFAULT_FEATURE)
    if isinstance(feat, str):
        feat = feature_defaults(feat)
    elif isinstance(feat, dict):  # a FeatureConf's fields, or its describe()d record
        feat = FeatureConf(**{k: v for k, v in feat.items() if k != "descriptor_model"})
    if conf.get("keypoints") is not None:
        feat = replace(feat, max_keypoints=int(conf["keypoints"]))
    if conf.get("feature_model"):
        if not feat.learned:
            raise InputError(None, f"a feature model is for the learned feature types, not {feat.name}")
        feat = replace(feat, model=str(conf["feature_model"]))
    names = {f.name for f in fields(LocalizeConf)} - {"feature"}
    return LocalizeConf(feature=feat, **{k: conf[k] for k in names if conf.get(k) is not None}).check()


def stage_conf(conf: dict) -> LocalizeConf:
    """The LocalizeConf the localize stage runs with (``make_conf``), and with ``rerank`` no
    coarse try unless ``coarse_scale`` is given: re-ranking orders the candidates by their
    inliers, and the coarse try's half-resolution ones order them worse (demo, NetVLAD's top
    33: R_0@11 62.7 % against 67.1 % at full resolution), and no first try of the first
    candidates alone (``first_candidates``: the others would have no inliers to order by)."""
    lconf = make_conf(conf)
    return for_rerank(lconf, conf.get("coarse_scale") is not None) if conf.get("rerank") else lconf


def for_rerank(lconf: LocalizeConf, coarse_given: bool) -> LocalizeConf:
    """``lconf`` for re-ranking (``--rerank``): no coarse try unless ``coarse_given``, and no first
    try of the first candidates alone (every candidate's inliers are wanted, not the first pose)."""
    if not coarse_given:
        lconf = replace(lconf, coarse_scale=1.0)
    return replace(lconf, first_candidates=0)
