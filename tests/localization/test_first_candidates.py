"""The first candidates' tries (``LocalizeConf.first_candidates``): a top k's best N are tried
alone first, and the query goes on to all k only where they find no pose."""
from __future__ import annotations

import json

import numpy as np
import pytest

from groundret.data.dataset import load_dataset
from groundret.errors import InputError
from groundret.formats import read_details
from groundret.geometry import rigid as g2
from groundret.localization import localize as loc
from groundret.localization.conf import LocalizeConf, stage_conf
from groundret.localization.query_tries import Inspector
from groundret.localization.query_tries import candidate_sets, try_plan

from tests.localization.test_deeper_ranking import line_map
from tests.localization.test_localize import H, QUERY_POSES, W, build_dataset, estimated_poses, overlapping, write_candidates


@pytest.fixture(scope="module")
def hand_data(tmp_path_factory):
    return build_dataset(tmp_path_factory.mktemp("first") / "data")


def test_the_first_candidates_come_first_once_and_only_where_they_are_fewer_than_k():
    n, near = 20, line_map(20)
    refs = np.array([9, 10, 4, 15])
    conf = LocalizeConf(first_candidates=2, expand_candidates=1, max_ring_fraction=0.5)
    sets = candidate_sets(refs, n, conf, lambda: near)
    assert [s.kind for s in sets] == ["first", "candidates", "ring", "map"]
    assert sets[0].refs.tolist() == [9, 10]  # the retrieval's best, in its order
    assert sets[1].refs.tolist() == refs.tolist()
    assert set(sets[2].refs.tolist()) == {3, 4, 5, 8, 9, 10, 11, 14, 15, 16}  # the ring is of all k, not the first two
    # the first candidates at every scale, coarse first, as the candidates after them; the rest as without them
    assert try_plan(sets, 2) == [(0, 0, True), (0, 1, False), (1, 0, True), (1, 1, False), (2, 1, False),
                                 (3, 0, True), (3, 1, False)]
    assert try_plan(sets, 1) == [(0, 0, False), (1, 0, False), (2, 0, False), (3, 0, False)]
    off = LocalizeConf(first_candidates=0, expand_candidates=1, max_ring_fraction=0.5)
    assert [s.kind for s in candidate_sets(refs, n, off, lambda: near)] == ["candidates", "ring", "map"]
    for many in (4, 10):  # not fewer than k: nothing to try first
        wide = LocalizeConf(first_candidates=many, expand_candidates=1, max_ring_fraction=0.5)
        assert [s.kind for s in candidate_sets(refs, n, wide, lambda: near)] == ["candidates", "ring", "map"]
    assert [s.kind for s in candidate_sets(None, n, conf, lambda: near)] == ["map"]  # all references: one set
    with pytest.raises(InputError, match="first_candidates"):
        LocalizeConf(first_candidates=-1).check()
    # re-ranking wants every candidate's inliers: no first try there
    assert stage_conf({"first_candidates": 3, "rerank": True}).first_candidates == 0
    assert stage_conf({"first_candidates": 3}).first_candidates == 3


def _run(hand_data, tmp_path, name, ranking, first):
    q = "test/q0.png"
    rfile = write_candidates(tmp_path / f"{name}.tsv", hand_data, {q: ranking})
    conf = {"mode": "retrievals", "k": len(ranking), "max_queries": 1, "expand_candidates": 0,
            "first_candidates": first, "whole_map_fallback": False}
    out = loc.main(conf, hand_data, tmp_path / name, rfile)
    report = json.loads((out / "localization.json").read_text())["textures"]["ground"]
    return report, read_details(out / "details.tsv")[("ground", "test", q)], estimated_poses(out)[("test", q)]


def test_a_query_at_the_top_is_localized_by_its_first_candidates_and_one_further_down_by_all_k(hand_data, tmp_path):
    """q0's overlapping references first: its pose from the first 2 alone, the same as from all
    8; the same references after 4 from elsewhere: the first 2 find nothing and all 8 find it."""
    q = "test/q0.png"
    tex = load_dataset(hand_data).textures["ground"]
    good = overlapping(hand_data, q)[:4]
    elsewhere = [r for r in tex.database.paths if r not in overlapping(hand_data, q, 1e-9)][:4]
    cx, cy, th = QUERY_POSES[q]

    def true_pose(est):
        return (np.hypot(*(g2.apply(est, [[W / 2, H / 2]])[0] - (cx, cy))) < 0.5
                and abs(g2.wrap_deg(g2.angle_deg(est) - th)) < 0.1)

    report, detail, first_pose = _run(hand_data, tmp_path, "top", good + elsewhere, 2)
    assert report["success_rate"] == 1.0 and detail.candidates == 2 and true_pose(first_pose)
    report, detail, all_pose = _run(hand_data, tmp_path, "top_off", good + elsewhere, 0)
    assert report["success_rate"] == 1.0 and detail.candidates == 8 and true_pose(all_pose)
    report, detail, lower_pose = _run(hand_data, tmp_path, "lower", elsewhere + good, 2)
    assert report["success_rate"] == 1.0 and detail.candidates == 8 and true_pose(lower_pose)
    assert report["whole_map_queries"] == 0
    # groundviz's explanation makes the same tries: the first two's pose, from the first two
    index = {p: i for i, p in enumerate(tex.database.paths)}
    ranked = np.array([index[r] for r in good + elsewhere])
    explained = Inspector(tex, {"expand_candidates": 0, "first_candidates": 2, "whole_map_fallback": False}).explain(
        tex.load_image(q), ranked, q)
    assert np.allclose(explained.pose, first_pose) and len(explained.candidates) == 2
