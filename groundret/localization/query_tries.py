"""One query's tries in the localize stage, and the per-texture state they share.

A try is one scale's features of the query matched against one candidate set (steps 2-4 in
``pose_estimation``). ``level_state`` makes a scale's map, search and extractors once per
texture; ``localize_query`` runs a query's tries in order until one finds a pose.
"""
from __future__ import annotations

import time
import zlib
from dataclasses import replace
from typing import Any, Callable, NamedTuple

import numpy as np

from groundret.data.dataset import Texture
from groundret.localization.conf import LocalizeConf
from groundret.localization.pose_estimation import QueryOutcome, localize_features
from groundret.localization.texture_map import Matcher, StoredMap, TextureMap, shared_searches, to_spec_pixels


def map_neighbours(state: dict[str, Any], tex: Texture) -> Any:
    """(R, R) CSR of the texture's reference-reference overlaps, computed once per texture."""
    if "neighbours" not in state:
        from groundret.geometry.overlap import overlap_matrix

        state["neighbours"] = overlap_matrix(tex.database.poses, tex.database.poses, tex.image_size).tocsr()
    return state["neighbours"]


def candidate_rings(refs: np.ndarray, rings: int, neighbours: Callable[[], Any],
                    max_size: int | None = None) -> list[np.ndarray]:
    """The candidates, then ring after ring of the references that overlap them on the map (up
    to ``rings``; fewer where a ring adds none or would hold more than ``max_size`` references).
    ``neighbours()``: the (R, R) CSR of reference overlaps, asked for only when a ring is made."""
    sets = [np.asarray(refs, np.int64)]
    for _ in range(rings if len(refs) else 0):
        last = sets[-1]
        near = np.unique(neighbours()[last].indices)
        wider = np.concatenate([last, np.setdiff1d(near, last)])
        if len(wider) == len(last) or (max_size is not None and len(wider) > max_size):
            break
        sets.append(wider)
    return sets


def covers_map(refs: np.ndarray, n_refs: int) -> bool:
    """Whether ``refs`` holds every one of the map's ``n_refs`` references."""
    return len(refs) >= n_refs and len(np.unique(refs)) == n_refs


class CandidateSet(NamedTuple):
    """One reference set a query's tries search: its references (R,) and what made it:
    ``first`` (the top k's first ``first_candidates``), ``candidates`` (the top k), ``ring`` (they and the references overlapping them),
    ``deeper`` (the retrieval's ranks past k) or ``map`` (every reference)."""

    refs: np.ndarray
    kind: str


def candidate_sets(refs: np.ndarray | None, n_refs: int, conf: LocalizeConf,
                   neighbours: Callable[[], Any], deeper: np.ndarray | None = None) -> list[CandidateSet]:
    """The reference sets a query's tries search, in order: every reference where ``refs`` is
    None; else the first ``first_candidates`` of them where it is fewer than all, its
    candidates, their rings (``expand_candidates``), the retrieval's deeper
    ranking ``deeper`` (its top ``retrieval_depth`` x k, where it adds a reference the sets
    before lack) and, with ``whole_map_fallback``, the whole map (rings then at most
    ``max_ring_fraction`` of it, as with ``bounded_rings``), unless a set before already holds
    every reference."""
    if refs is None:
        return [CandidateSet(np.arange(n_refs, dtype=np.int64), "map")]
    fallback = conf.whole_map_fallback
    limit = int(conf.max_ring_fraction * n_refs) if fallback or conf.bounded_rings else None
    rings = candidate_rings(refs, conf.expand_candidates, neighbours, limit)
    # a ring that grew to every reference (no size limit without the whole map after) is the map,
    # tried as the map is: coarse first
    sets = [CandidateSet(r, "candidates" if i == 0 else "map" if covers_map(r, n_refs) else "ring")
            for i, r in enumerate(rings)]
    if 0 < conf.first_candidates < len(refs):
        sets.insert(0, CandidateSet(np.asarray(refs[:conf.first_candidates], np.int64), "first"))
    if deeper is not None and conf.retrieval_depth > 1 and not covers_map(sets[-1].refs, n_refs):
        # where the ranking holds every reference and the whole map follows, the whole map's
        # prebuilt search is the cheaper way to try them
        if len(np.setdiff1d(deeper, sets[-1].refs)) and not (fallback and covers_map(deeper, n_refs)):
            sets.append(CandidateSet(deeper, "deeper"))
    if fallback and not covers_map(sets[-1].refs, n_refs):
        sets.append(CandidateSet(np.arange(n_refs, dtype=np.int64), "map"))
    return sets


def try_plan(sets: list[CandidateSet], levels: int) -> list[tuple[int, int, bool]]:
    """(set index, level index, coarse) of each set-and-scale a query is tried at, in order:
    the first candidates, the candidates, the deeper ranking and the whole map at every scale,
    coarse first (one try there, the query as detected); a ring at full resolution only."""
    plan = []
    for si, cands in enumerate(sets):
        for li in range(levels):
            coarse = li < levels - 1
            if cands.kind != "ring" or not coarse:
                plan.append((si, li, coarse))
    return plan


def level_state(tex: Texture, tconf: LocalizeConf, candidates: list | None, store: Any = None) -> dict[str, Any]:
    """One scale's map of a texture, its search (all references: one matcher; a top-k: one
    bfloat16 copy of the map that the searches share, where that is the back end) and the
    query extractors (as detected, then the retry's normalization). With a feature ``store``
    (``models.feature_store.FeatureStore``) the map is a ``StoredMap``: each try reads its
    candidates' features and searches them alone."""
    from groundret.models.local_features import Extractor

    if store is not None:
        return {"tconf": tconf, "tmap": StoredMap(store, tex, tconf), "stored": True, "matcher": None, "screen": None,
                "torch_search": None, "extractors": [Extractor(f) for f in tconf.query_features()],
                "projection": None, "build_ms": 0.0}

    tmap = TextureMap.build(tex, tconf)
    if tconf.map_keypoints is not None:
        tmap = tmap.first_keypoints(tconf.map_keypoints)
    t0 = time.perf_counter()
    projection = None
    if tconf.descriptor_dims is not None:
        from groundret.localization.descriptor_pca import DescriptorProjection

        projection = DescriptorProjection.fit(tmap.descriptors, tconf.descriptor_dims, tconf.seed)
        tmap = replace(tmap, descriptors=projection(tmap.descriptors))
    full = Matcher(tmap.descriptors, tconf) if candidates is None else None
    # a top-k's searches share one copy of the map (the bfloat16 screen, or torch's float32 rows
    # and norms under SMALL_MAP_ROWS rows; a bigger one's matcher resolves to faiss)
    screen, torch_search = shared_searches(tmap.descriptors, tconf) if candidates is not None else (None, None)
    build_ms = (time.perf_counter() - t0) * 1e3  # the nearest-neighbour index alone, not the features
    extractors = [Extractor(f) for f in tconf.query_features()]
    return {"tconf": tconf, "tmap": tmap, "matcher": full, "screen": screen, "torch_search": torch_search,
            "extractors": extractors,
            "projection": projection, "build_ms": build_ms}


def whole_map_matcher(level: dict[str, Any]) -> Matcher:
    """The scale's matcher of every reference: the all-references search's, or for a top k
    built on the first query that falls back to it (its time added to ``fallback_build_ms``)."""
    if level["matcher"] is None:
        t0 = time.perf_counter()
        level["matcher"] = Matcher(level["tmap"].descriptors, level["tconf"])
        level["fallback_build_ms"] = level.get("fallback_build_ms", 0.0) + (time.perf_counter() - t0) * 1e3
    return level["matcher"]


def localize_query(state: dict[str, Any], tex: Texture, query: str, image: np.ndarray, refs: np.ndarray,
                  against_all: bool, seed: int, deeper: np.ndarray | None = None, trace: bool = False) -> QueryOutcome:
    """This project's pipeline on one query image, in tries, each only where the ones before
    found no pose (``try_plan`` over ``candidate_sets``): at the coarse scale (``coarse_scale``),
    the query as detected against the candidates; then at full resolution, the candidates with
    the query as detected, then as each of ``retry_normalize`` makes it (flattened, denoised), then all again
    against the candidates and every reference that overlaps them (``expand_candidates`` rings:
    a retrieval that found the right neighbourhood but few of its references), ring after ring;
    then against the retrieval's ranking ``deeper`` (its top ``retrieval_depth`` x k, every
    scale: a retrieval that ranked the right place a little past k); last, the whole map as the
    all-references search tries it (``whole_map_fallback``: a retrieval that found the wrong
    place). A combined feature type (``sift+learned``) runs that plan with each of its parts in
    turn (``state["passes"]``: the levels of each), the next only where the one before found no
    pose or a weak one (fewer inliers than ``confirm_inliers``); a weak pose is tried again only
    on the candidate set that gave it, and of the two poses the one with more inliers is kept:
    a query that the first part localizes with enough inliers keeps its pose. Times add up; the
    outcome of the try that found the kept pose is returned (else the last try's), with
    ``whole_map`` set where it searched every reference and ``deeper`` where the deeper ranking
    was searched. ``trace``: the outcome's ``trace`` explains that try
    (``pose_estimation.MatchExplanation``, with the number of tries and the times of them all)."""
    n_refs = len(tex.database)
    tconf = state["tconf"]
    sets = candidate_sets(None if against_all else refs, n_refs, tconf, lambda: map_neighbours(state, tex),
                          None if against_all else deeper)
    spent: dict[str, float] = {}
    passes = state["passes"]
    features: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, float]] = {}
    res = QueryOutcome(None, "no candidates")
    tries = 0
    held: tuple[QueryOutcome, int] | None = None  # a weak pose and its candidate set, for the next part to beat
    for pi, levels in enumerate(passes):
        plan = try_plan(sets, len(levels))
        if held is not None:  # a weak pose is checked on the candidates that gave it, not searched for elsewhere
            plan = [step for step in plan if step[0] == held[1]]
        for si, li, coarse in plan:
            res, ran = _try(tex, query, image, levels[li], (pi, li), sets, si, coarse, seed, trace, features, spent)
            tries += ran
            if res.pose is not None:
                break
        if res.pose is not None:
            if held is not None and held[0].inliers >= res.inliers:
                res, si = held
            held = res, si
            if pi == len(passes) - 1 or res.inliers >= tconf.confirm_inliers:
                return _finished(res, spent, tries)
    return _finished(held[0] if held is not None else res, spent, tries)


def _try(tex: Texture, query: str, image: np.ndarray, level: dict[str, Any], key: tuple[int, int],
         sets: list[CandidateSet], si: int, coarse: bool, seed: int, trace: bool,
         features: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, float]],
         spent: dict[str, float]) -> tuple[QueryOutcome, int]:
    """One step of ``localize_query``'s plan: the query's features of ``level`` (extracted once,
    then kept in ``features``; at full resolution as detected and then as each retry
    normalization makes them, the first that finds a pose kept) against candidate set ``si``.
    Returns the outcome and the number of tries; adds the times to ``spent``."""
    n_refs = len(tex.database)
    cands = sets[si].refs
    lconf, tmap = level["tconf"], level["tmap"]
    whole = covers_map(cands, n_refs)
    if level.get("stored"):  # the candidates' features read as they are needed, searched alone
        t1 = time.perf_counter()
        tmap, rows = tmap.subset(cands), None
        if level["projection"] is not None:  # fitted on the whole map (the Inspector's; a store has none)
            tmap = replace(tmap, descriptors=level["projection"](tmap.descriptors))
        matcher = Matcher(tmap.descriptors, lconf)
        spent["matching"] = spent.get("matching", 0.0) + (time.perf_counter() - t1) * 1e3  # reading + index
    elif whole:  # every reference: the prebuilt search (its build is index time, not the query's), rows as they are
        matcher, rows = whole_map_matcher(level), None
    else:
        t1 = time.perf_counter()
        rows = tmap.rows(cands)
        matcher = Matcher(tmap.descriptors, lconf, screen=level["screen"], rows=rows,
                          torch_search=level["torch_search"])
        spent["matching"] = spent.get("matching", 0.0) + (time.perf_counter() - t1) * 1e3  # gathering + index
    res, tries = QueryOutcome(None, "no candidates"), 0
    for e, extractor in enumerate(level["extractors"][:1] if coarse else level["extractors"]):
        fkey = (*key, e)
        if fkey not in features:
            t0 = time.perf_counter()
            qkps, qdesc = extractor(image)
            if level["projection"] is not None:
                qdesc = level["projection"](qdesc)
            features[fkey] = (to_spec_pixels(qkps, lconf.feature), qdesc, (time.perf_counter() - t0) * 1e3)
            spent["features"] = spent.get("features", 0.0) + features[fkey][2]
        qkps, qdesc, _ = features[fkey]
        # RANSAC seeded per query: a query's result does not depend on what else runs.
        rng = np.random.default_rng([seed, zlib.crc32(f"{tex.name}/{query}".encode())])
        res = localize_features(qkps, qdesc, tex.image_size, tmap, matcher, rows, lconf, rng, len(cands),
                                (cands, tex.database.poses) if trace else None)
        tries += 1
        # a fallback, not candidates that were every reference
        res.whole_map = whole and si > 0 and sets[si].kind != "candidates"
        res.deeper = any(s.kind == "deeper" for s in sets[:si + 1])
        for step, ms in res.times.items():
            spent[step] = spent.get(step, 0.0) + ms
        if res.pose is not None:
            break
    return res, tries


def _finished(res: QueryOutcome, spent: dict[str, float], tries: int) -> QueryOutcome:
    """The query's outcome with the times of all its tries (and, traced, their count)."""
    res.times = spent
    if res.trace is not None:
        res.trace.tries, res.trace.times_ms = tries, dict(spent)
    return res


class Inspector:
    """The localize stage's tries for single queries (the viewer's explanations): one texture's
    reference keypoints at each scale (``ReferenceMap``: loaded from the stage's cache, else
    extracted as queries need them), the stage's descriptor projection where it has one, and
    ``explain``, which is ``localize_query`` with its trace. Thread-safe: explanations may run
    side by side (query extractors are one set per thread)."""

    def __init__(self, texture: Texture, conf: dict | LocalizeConf | None = None) -> None:
        import threading

        from groundret.localization.conf import make_conf
        from groundret.localization.texture_map import ReferenceMap

        lconf = conf if isinstance(conf, LocalizeConf) else make_conf(dict(conf or {}))
        self.texture, self.seed = texture, lconf.seed
        self.conf = lconf.for_image(texture.image_size)
        t0 = time.perf_counter()
        self.passes = []
        for confs in lconf.tries(texture.image_size):
            self.passes.append([])
            for c in confs:
                refmap = ReferenceMap(texture, c)
                projection = None
                if c.descriptor_dims is not None:  # fitted as the stage fits it: on the scale's whole map
                    from groundret.localization.descriptor_pca import DescriptorProjection

                    whole = refmap.subset(np.arange(len(texture.database)))
                    projection = DescriptorProjection.fit(whole.descriptors, c.descriptor_dims, c.seed)
                self.passes[-1].append({"tconf": c, "tmap": refmap, "stored": True, "projection": projection})
        self.build_ms = (time.perf_counter() - t0) * 1e3
        self.local = threading.local()
        self.neighbours = map_neighbours({}, texture)

    def _state(self) -> dict[str, Any]:
        from groundret.models.local_features import Extractor

        if not hasattr(self.local, "state"):  # extractors are not thread-safe: one set per thread
            passes = [[dict(level, extractors=[Extractor(f) for f in level["tconf"].query_features()]) for level in levels]
                      for levels in self.passes]
            self.local.state = {"tconf": self.conf, "passes": passes, "texture": self.texture.name,
                                "neighbours": self.neighbours}
        return self.local.state

    def warm(self, stop: Any = None) -> None:
        """Every reference's keypoints in memory, at each scale the tries use (``ReferenceMap.warm``)."""
        for level in (level for levels in self.passes for level in levels):
            if not (stop is not None and stop.is_set()):
                level["tmap"].warm(stop)

    def explain(self, image: np.ndarray, refs: np.ndarray | None, query: str = "", deeper: np.ndarray | None = None) -> Any:
        """The stage's tries for ``image`` (named ``query`` for its RANSAC seed) against ``refs``
        (None: every reference; ``deeper``: the retrieval's ranking past them): the
        ``MatchExplanation`` of the try that found the pose, else of the last."""
        state = self._state()
        n = len(self.texture.database)
        cands = np.arange(n, dtype=np.int64) if refs is None else np.asarray(refs, np.int64)
        return localize_query(state, self.texture, query, image, cands, refs is None, self.seed, deeper, trace=True).trace
