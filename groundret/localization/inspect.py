"""The matches behind one query's pose, for inspection (groundviz): keypoints, ratio-tested
matches, the winning vote and the RANSAC inliers, recomputed in-process.

It composes the public steps of ``pose_estimation`` (``match``, ``propose``, ``vote``,
``ransac_rigid``, ``refine``) in the order and with the tries of the ``localize`` stage (at
the coarse scale, then at full resolution the query as detected, then with its illumination flattened, then against the candidates and
the references that overlap them, ring after ring, then against the whole map), with the same per-query RANSAC seed, so
that the pose it finds is the one the stage wrote to details.tsv. It keeps what the stage
throws away: which query keypoint matched which reference keypoint, and which survived.
"""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field, replace

import numpy as np

from groundret.data.dataset import Texture
from groundret.localization.conf import LocalizeConf, make_conf
from groundret.localization.pose_estimation import match, propose, ransac_rigid, refine, vote
from groundret.localization.query_tries import CandidateSet, candidate_sets, try_plan
from groundret.localization.texture_map import Matcher, ReferenceMap, TextureMap, to_spec_pixels


@dataclass
class MatchExplanation:
    """One query against its candidates (the last try the stage would make).

    keypoints: (n, 2) query keypoints, SPEC image px. For each ratio-tested match m:
    ``query_kp[m]`` its query keypoint, ``reference[m]`` its reference index, ``ref_uv[m]`` the
    matched keypoint in that reference's image px, ``map_xy[m]`` in map px, ``voted[m]`` in the
    winning vote's neighbourhood, ``inlier[m]`` a final RANSAC inlier.
    """

    keypoints: np.ndarray
    query_kp: np.ndarray
    reference: np.ndarray
    ref_uv: np.ndarray
    map_xy: np.ndarray
    voted: np.ndarray
    inlier: np.ndarray
    pose: np.ndarray | None
    reason: str
    candidates: np.ndarray                       # the references matched against in that try
    tries: int = 1
    times_ms: dict[str, float] = field(default_factory=dict)

    @property
    def matches(self) -> int:
        return len(self.query_kp)

    @property
    def inliers(self) -> int:
        return int(self.inlier.sum())

    def best_references(self, n: int = 2) -> list[int]:
        """The ``n`` references with most inliers (then most matches), best first."""
        if not len(self.reference):
            return []
        refs = np.unique(self.reference)
        inl = np.array([int(np.sum(self.inlier[self.reference == r])) for r in refs])
        cnt = np.array([int(np.sum(self.reference == r)) for r in refs])
        order = np.lexsort((refs, -cnt, -inl))
        return [int(refs[i]) for i in order[:n]]


class Inspector:
    """One texture's reference keypoints (``ReferenceMap``: loaded from the localize stage's
    cache, else extracted as queries need them) and the query extractors. Thread-safe:
    explanations may run side by side."""

    def __init__(self, texture: Texture, conf: dict | LocalizeConf | None = None) -> None:
        import threading

        from groundret.geometry.overlap import overlap_matrix

        lconf = conf if isinstance(conf, LocalizeConf) else make_conf(dict(conf or {}))
        self.texture = texture
        self.conf = lconf.for_image(texture.image_size)
        t0 = time.perf_counter()
        self.map = ReferenceMap(texture, self.conf)
        # The stage's coarse first try (``LocalizeConf.coarse``): its own scale's keypoints.
        self.coarse_conf = lconf.coarse(texture.image_size)
        self.coarse_map = None if self.coarse_conf is None else ReferenceMap(texture, self.coarse_conf)
        # The scales in the order the stage tries them: (conf, reference keypoints, projection).
        self.levels = [(c, m, self._fit_projection(m)) for c, m in ((self.coarse_conf, self.coarse_map),
                                                                   (self.conf, self.map)) if m is not None]
        self.build_ms = (time.perf_counter() - t0) * 1e3
        self.local = threading.local()  # extractors are not thread-safe: one set per thread
        self.neighbours = overlap_matrix(texture.database.poses, texture.database.poses, texture.image_size).tocsr()
        self.seed = lconf.seed

    def _fit_projection(self, refmap: ReferenceMap) -> tuple | None:
        """The stage's descriptor projection, fitted as it fits it (on the scale's whole map), and
        that map projected once; None without ``descriptor_dims``."""
        if self.conf.descriptor_dims is None:
            return None
        from groundret.localization.descriptor_pca import DescriptorProjection

        whole = refmap.subset(np.arange(len(self.texture.database)))
        projection = DescriptorProjection.fit(whole.descriptors, self.conf.descriptor_dims, self.conf.seed)
        return projection, replace(whole, descriptors=projection(whole.descriptors))

    def extractors(self, level: int) -> list:
        """The query extractors of the ``level``-th scale (``levels``), this thread's."""
        from groundret.models.local_features import Extractor

        if not hasattr(self.local, "extractors"):
            self.local.extractors = [[Extractor(f) for f in c.query_features()] for c, _, _ in self.levels]
        return self.local.extractors[level]

    def warm(self, stop=None) -> None:
        """Every reference's keypoints in memory, at each scale the tries use (``ReferenceMap.warm``)."""
        for _, refmap, _ in self.levels:
            if not (stop is not None and stop.is_set()):
                refmap.warm(stop)

    def candidate_sets(self, refs: np.ndarray | None, deeper: np.ndarray | None = None) -> list[CandidateSet]:
        """The reference sets the stage's tries search (``query_tries.candidate_sets``)."""
        return candidate_sets(refs, len(self.texture.database), self.conf, lambda: self.neighbours, deeper)

    def explain(self, image: np.ndarray, refs: np.ndarray | None, query: str = "",
                deeper: np.ndarray | None = None) -> MatchExplanation:
        """The tries of the stage for ``image`` (named ``query`` for its RANSAC seed) against
        ``refs`` (None: every reference; ``deeper``: the retrieval's ranking past them, as the
        stage cuts it), in the stage's order (``query_tries.localize_query``): the first try
        that finds a pose, else the last."""
        times: dict[str, float] = {}
        out = None
        tries = 0
        sets = self.candidate_sets(refs, deeper)
        features: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        for si, li, coarse in try_plan(sets, len(self.levels)):
            conf, refmap, projected = self.levels[li]
            cands = sets[si].refs
            t0 = time.perf_counter()
            tmap = refmap.subset(cands) if projected is None else projected[1].subset(cands)
            times["map"] = times.get("map", 0.0) + (time.perf_counter() - t0) * 1e3
            matcher = Matcher(tmap.descriptors, self.conf)
            for e, extractor in enumerate(self.extractors(li)[:1] if coarse else self.extractors(li)):
                if (li, e) not in features:
                    t0 = time.perf_counter()
                    kps, desc = extractor(image)
                    features[li, e] = (to_spec_pixels(kps, conf.feature), desc if projected is None else projected[0](desc))
                    times["features"] = times.get("features", 0.0) + (time.perf_counter() - t0) * 1e3
                tries += 1
                t0 = time.perf_counter()
                out = self.one_try(features[li, e][0], features[li, e][1], tmap, matcher, cands, query)
                times["matching"] = times.get("matching", 0.0) + (time.perf_counter() - t0) * 1e3
                if out.pose is not None:
                    out.tries, out.times_ms = tries, times
                    return out
        out.tries, out.times_ms = tries, times
        return out

    def one_try(self, kps: np.ndarray, desc: np.ndarray, tmap: TextureMap, matcher: Matcher, cands: np.ndarray,
                query: str) -> MatchExplanation:
        """Matching, voting, RANSAC and least squares of one try against ``tmap`` (the rows of
        ``cands``, in their order, as the stage's rows of them), every intermediate kept."""
        conf, size = self.conf, self.texture.image_size
        empty = np.zeros(0, np.int64)

        def result(q, r, voted, inlier, pose, reason):
            refs = tmap.ref_of[r] if len(r) else empty
            uv = np.zeros((len(r), 2))
            if len(r):
                inv = np.linalg.inv(self.texture.database.poses[refs])
                h = np.concatenate([tmap.xy[r], np.ones((len(r), 1))], axis=1)
                uv = np.einsum("nij,nj->ni", inv, h)[:, :2]
            return MatchExplanation(kps[:, :2].astype(np.float64), q, refs, uv, tmap.xy[r] if len(r) else np.zeros((0, 2)),
                                    voted, inlier, pose, reason, np.asarray(cands, np.int64))

        none = np.zeros(0, bool)
        if len(cands) == 0 or tmap.xy.shape[0] == 0:
            return result(empty, empty, none, none, None, "no candidates")
        if len(kps) < conf.min_matches:
            return result(empty, empty, none, none, None, "too few keypoints")
        q, r = match(kps, desc, tmap, matcher, None, conf)
        false = np.zeros(len(q), bool)
        if len(q) < conf.min_matches:
            return result(q, r, false, false, None, "too few matches")
        centre = np.array([size[0] / 2.0, size[1] / 2.0])
        theta, c = propose(kps, q, r, tmap, conf.feature.name, centre)
        mask, votes = vote(theta, c, conf)
        if votes < conf.min_votes:
            return result(q, r, mask, false, None, "no consistent vote")
        src, dst = kps[q, :2].astype(np.float64), tmap.xy[r]
        rng = np.random.default_rng([self.seed, zlib.crc32(f"{self.texture.name}/{query}".encode())])
        T, inl = ransac_rigid(src[mask], dst[mask], conf, rng)
        if T is None:
            return result(q, r, mask, false, None, "too few inliers")
        T, inl = refine(src, dst, T, conf)
        if int(inl.sum()) < conf.min_inliers:
            return result(q, r, mask, inl, None, "too few inliers")
        return result(q, r, mask, inl, T, "")
