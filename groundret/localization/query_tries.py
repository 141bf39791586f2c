"""One query's tries in the localize stage, and the per-texture state they share.

A try is one scale's features of the query matched against one candidate set (steps 2-4 in
``pose_estimation``). ``level_state`` makes a scale's map, search and extractors once per
texture; ``localize_query`` runs a query's tries in order until one finds a pose.
"""
from __future__ import annotations

import time
import zlib
from dataclasses import replace
from typing import Any, Callable

import numpy as np

from groundret.data.dataset import Texture
from groundret.localization.conf import LocalizeConf
from groundret.localization.descriptor_search import BF16Screen
from groundret.localization.pose_estimation import QueryOutcome, localize_features
from groundret.localization.texture_map import Matcher, TextureMap, backend_name, to_spec_pixels, uses_bf16_screen
from groundret.localization.torch_search import TorchSearch


def map_neighbours(state: dict[str, Any], tex: Texture) -> Any:
    """(R, R) CSR of the texture's reference-reference overlaps, computed once per texture."""
    if "neighbours" not in state:
        from groundret.geometry.overlap import overlap_matrix

        state["neighbours"] = overlap_matrix(tex.database.poses, tex.database.poses, tex.image_size).tocsr()
    return state["neighbours"]


def candidate_rings(refs: np.ndarray, rings: int, neighbours: Callable[[], Any]) -> list[np.ndarray]:
    """The candidates, then ring after ring of the references that overlap them on the map (up
    to ``rings``; fewer where a ring adds none). ``neighbours()``: the (R, R) CSR of reference
    overlaps, asked for only when a ring is made."""
    sets = [np.asarray(refs, np.int64)]
    for _ in range(rings if len(refs) else 0):
        last = sets[-1]
        near = np.unique(neighbours()[last].indices)
        wider = np.concatenate([last, np.setdiff1d(near, last)])
        if len(wider) == len(last):
            break
        sets.append(wider)
    return sets


def level_state(tex: Texture, tconf: LocalizeConf, candidates: list | None) -> dict[str, Any]:
    """One scale's map of a texture, its search (all references: one matcher; a top-k: one
    bfloat16 copy of the map that the searches share, where that is the back end) and the
    query extractors (as detected, then the retry's normalization)."""
    from groundret.models.local_features import Extractor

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
    screen = (BF16Screen(tmap.descriptors) if candidates is not None and uses_bf16_screen(tconf, tmap.descriptors)
              else None)
    # a top-k's torch searches share one copy of the map's float32 rows and norms (the back end
    # of a top k under SMALL_MAP_ROWS rows; a bigger one's matcher resolves to faiss)
    torch_search = (TorchSearch(tmap.descriptors) if candidates is not None and screen is None
                    and backend_name(tconf, tmap.descriptors, 0) == "torch" else None)
    build_ms = (time.perf_counter() - t0) * 1e3  # the nearest-neighbour index alone, not the features
    extractors = [Extractor(f) for f in tconf.query_features()]
    return {"tconf": tconf, "tmap": tmap, "matcher": full, "screen": screen, "torch_search": torch_search,
            "extractors": extractors,
            "projection": projection, "build_ms": build_ms}


def localize_query(state: dict[str, Any], tex: Texture, query: str, image: np.ndarray, refs: np.ndarray,
                  against_all: bool, seed: int) -> QueryOutcome:
    """This project's pipeline on one query image, in tries, each only where the ones before
    found no pose: at the coarse scale (``coarse_scale``), the query as detected against the
    candidates; then at full resolution, the candidates with the query as detected, with its
    illumination flattened (``retry_normalize``), then both again against the candidates and
    every reference that overlaps them (``expand_candidates`` rings: a retrieval that found the
    right neighbourhood but few of its references), ring after ring. Times add up; the last
    try's outcome is kept."""
    candidate_sets = ([refs] if against_all else
                      candidate_rings(refs, state["tconf"].expand_candidates, lambda: map_neighbours(state, tex)))
    spent: dict[str, float] = {}
    levels = state["levels"]
    for li, level in enumerate(levels):
        coarse = li < len(levels) - 1  # one try only: the full resolution's tries follow
        lconf, tmap = level["tconf"], level["tmap"]
        features: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        for cands in candidate_sets[:1] if coarse else candidate_sets:
            matcher, rows = level["matcher"], None
            if not against_all:
                t1 = time.perf_counter()
                rows = tmap.rows(cands)
                matcher = Matcher(tmap.descriptors, lconf, screen=level["screen"], rows=rows,
                                  torch_search=level["torch_search"])
                spent["matching"] = spent.get("matching", 0.0) + (time.perf_counter() - t1) * 1e3  # gathering + index
            for e, extractor in enumerate(level["extractors"][:1] if coarse else level["extractors"]):
                if e not in features:
                    t0 = time.perf_counter()
                    qkps, qdesc = extractor(image)
                    if level["projection"] is not None:
                        qdesc = level["projection"](qdesc)
                    features[e] = (to_spec_pixels(qkps, lconf.feature), qdesc, (time.perf_counter() - t0) * 1e3)
                    spent["features"] = spent.get("features", 0.0) + features[e][2]
                qkps, qdesc, _ = features[e]
                # RANSAC seeded per query: a query's result does not depend on what else runs.
                rng = np.random.default_rng([seed, zlib.crc32(f"{tex.name}/{query}".encode())])
                res = localize_features(qkps, qdesc, tex.image_size, tmap, matcher, rows, lconf, rng, len(cands))
                for step, ms in res.times.items():
                    spent[step] = spent.get(step, 0.0) + ms
                if res.pose is not None:
                    res.times = spent
                    return res
    res.times = spent
    return res
