"""The deeper try (``LocalizeConf.retrieval_depth``, off by default): a query with no pose among
its top k and their rings is tried against the retrieval's top depth x k, before the whole map."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.sparse import csr_matrix

from groundret.data.dataset import load_dataset
from groundret.errors import InputError
from groundret.formats import read_details
from groundret.geometry import rigid as g2
from groundret.localization import localize as loc
from groundret.localization.conf import LocalizeConf
from groundret.localization.query_tries import Inspector
from groundret.localization.query_tries import candidate_sets, try_plan

from tests.localization.test_localize import (H, QUERY_POSES, W, build_dataset, estimated_poses, overlapping,
                                              write_candidates)


@pytest.fixture(scope="module")
def hand_data(tmp_path_factory):
    return build_dataset(tmp_path_factory.mktemp("deeper") / "data")


def line_map(n: int) -> csr_matrix:
    """References on a line, each overlapping the one before and the one after."""
    pairs = [(i, j) for i in range(n) for j in (i - 1, i, i + 1) if 0 <= j < n]
    return csr_matrix((np.ones(len(pairs)), ([i for i, _ in pairs], [j for _, j in pairs])), shape=(n, n))


def test_the_deeper_ranking_comes_after_the_rings_and_before_the_map_at_every_scale():
    n, near = 20, line_map(20)
    refs = np.array([9, 10])
    conf = LocalizeConf(expand_candidates=5, max_ring_fraction=0.25, retrieval_depth=5)
    deeper = np.array([9, 10, 0, 1, 2, 3])
    sets = candidate_sets(refs, n, conf, lambda: near, deeper)
    assert [s.kind for s in sets] == ["candidates", "ring", "deeper", "map"]
    assert sets[2].refs.tolist() == deeper.tolist()
    # the plan: the deeper ranking coarse first, as the candidates and the map; a ring at full resolution
    assert try_plan(sets, 2) == [(0, 0, True), (0, 1, False), (1, 1, False), (2, 0, True), (2, 1, False),
                                 (3, 0, True), (3, 1, False)]
    # no deeper try: where it adds no reference to the rings, at depth 1, or where it is the whole
    # map that follows anyway (its prebuilt search is the cheaper)
    assert [s.kind for s in candidate_sets(refs, n, conf, lambda: near, np.array([9, 10, 8, 11]))] == \
        ["candidates", "ring", "map"]
    one = LocalizeConf(expand_candidates=5, max_ring_fraction=0.25, retrieval_depth=1)
    assert [s.kind for s in candidate_sets(refs, n, one, lambda: near, deeper)] == ["candidates", "ring", "map"]
    everything = np.r_[refs, np.setdiff1d(np.arange(n), refs)]
    assert [s.kind for s in candidate_sets(refs, n, conf, lambda: near, everything)] == ["candidates", "ring", "map"]
    alone = LocalizeConf(expand_candidates=0, whole_map_fallback=False, retrieval_depth=5)
    assert [s.kind for s in candidate_sets(refs, n, alone, lambda: near, everything)] == ["candidates", "deeper"]
    # against all references there is nothing deeper
    assert [s.kind for s in candidate_sets(None, n, conf, lambda: near, deeper)] == ["map"]


def test_deeper_ranking_cuts_at_depth_times_k():
    ranked = list(range(30))
    assert loc.deeper_ranking(ranked, 4, 5).tolist() == list(range(20))
    assert loc.deeper_ranking(ranked[:4], 4, 5) is None  # nothing past k
    assert loc.deeper_ranking(ranked, 4, 1) is None
    assert loc.deeper_ranking(None, 4, 5) is None and loc.deeper_ranking(ranked, None, 5) is None
    with pytest.raises(InputError, match="retrieval_depth"):
        LocalizeConf(retrieval_depth=0).check()


def test_a_query_ranked_past_k_is_localized_by_the_deeper_ranking_not_the_whole_map(hand_data, tmp_path):
    """q0's top 4 are all elsewhere and its overlapping references come next: the deeper try
    finds its true pose among the top 5 x 4 (no whole-map search), as groundviz's explanation
    does; at depth 1 the same query needs the whole map."""
    q = "test/q0.png"
    tex = load_dataset(hand_data).textures["ground"]
    good = overlapping(hand_data, q)[:4]
    elsewhere = [r for r in tex.database.paths if r not in overlapping(hand_data, q, 1e-9)]
    ranking = elsewhere[:4] + good
    rfile = write_candidates(tmp_path / "r.tsv", hand_data, {q: ranking})
    conf = {"mode": "retrievals", "k": 4, "max_queries": 1, "expand_candidates": 0, "retrieval_depth": 5}
    deep = loc.main(conf, hand_data, tmp_path / "deep", rfile)
    report = json.loads((deep / "localization.json").read_text())["textures"]["ground"]
    assert report["success_rate"] == 1.0
    assert report["deeper_queries"] == 1 and report["deeper_localized"] == 1 and report["whole_map_queries"] == 0
    detail = read_details(deep / "details.tsv")[("ground", "test", q)]
    assert detail.candidates == len(ranking) < len(tex.database)
    est = estimated_poses(deep)[("test", q)]
    cx, cy, th = QUERY_POSES[q]
    assert np.hypot(*(g2.apply(est, [[W / 2, H / 2]])[0] - (cx, cy))) < 0.5
    assert abs(g2.wrap_deg(g2.angle_deg(est) - th)) < 0.1
    shallow = loc.main({**conf, "retrieval_depth": 1}, hand_data, tmp_path / "shallow", rfile)
    report = json.loads((shallow / "localization.json").read_text())["textures"]["ground"]
    assert report["deeper_queries"] == 0 and report["whole_map_queries"] == 1 and report["success_rate"] == 1.0
    assert read_details(shallow / "details.tsv")[("ground", "test", q)].candidates == len(tex.database)
    # groundviz's explanation makes the same tries: the deeper ranking's pose
    index = {p: i for i, p in enumerate(tex.database.paths)}
    ranked = np.array([index[r] for r in ranking])
    explained = Inspector(tex, {"expand_candidates": 0, "retrieval_depth": 5}).explain(tex.load_image(q), ranked[:4], q, ranked)
    assert np.allclose(explained.pose, est) and len(explained.candidates) == len(ranking)
