"""The plain OpenCV baseline (SIFT, FLANN, ratio test, estimateAffinePartial2D) on the tiny preset."""
from __future__ import annotations

import numpy as np
import pytest

from groundret.data.dataset import load_dataset
from groundret.errors import InputError
from groundret.geometry.overlap import overlap_matrix
from groundret.geometry.rigid import pose_errors
from groundret.localization.opencv_baseline import BaselineConf, OpenCVBaseline, normalise
from groundret.localization.pose_estimation import REASONS

SUCCESS_MM, SUCCESS_DEG = 4.8, 1.5  # SPEC section 2


@pytest.fixture(scope="module")
def carpet(tiny_data):
    tex = load_dataset(tiny_data, ["carpet"]).textures["carpet"]
    return tex, OpenCVBaseline(tex)


def _succeeds(outcome, T_true, tex) -> bool:
    if outcome.pose is None:
        return False
    trans, rot = pose_errors(outcome.pose, T_true, tex.image_size, tex.mm_per_px)
    return trans < SUCCESS_MM and rot < SUCCESS_DEG


def test_map_rows_and_index(carpet):
    tex, base = carpet
    n = len(base.descriptors)
    assert base.xy.shape == (n, 2) and base.descriptors.shape == (n, 128) and base.ref_of.shape == (n,)
    assert base.offsets[0] == 0 and base.offsets[-1] == n and len(base.offsets) == len(tex.database) + 1
    assert np.array_equal(base.ref_of[base.rows(np.array([3]))], np.full(base.offsets[4] - base.offsets[3], 3))
    assert set(base.build_ms) == {"features_ms", "index_ms"}


def test_queries_localized_against_all_references_and_candidates(carpet):
    tex, base = carpet
    seq = tex.sequences[tex.test_sequences[0]]
    overlaps = overlap_matrix(seq.poses, tex.database.poses, tex.image_size).toarray()
    ok_all = ok_cand = 0
    for qi, (rel, T_true) in enumerate(zip(seq.paths, seq.poses)):
        image = tex.load_image(rel)
        res = base.localize(image)
        ok_all += _succeeds(res, T_true, tex)
        assert res.candidates == len(tex.database)
        assert set(res.times) == {"features", "matching", "ransac"} and all(v >= 0 for v in res.times.values())
        if res.pose is not None:
            assert res.reason == "" and res.pose.shape == (3, 3) and 0 < res.inliers <= res.matches
            assert sum(res.ref_inliers.values()) == res.inliers and sum(res.ref_matches.values()) == res.matches
        # The two most overlapping references alone: only their rows are matched.
        cands = np.argsort(-overlaps[qi])[:2]
        assert overlaps[qi, cands[0]] > 0.3
        sub = base.localize(image, cands)
        ok_cand += _succeeds(sub, T_true, tex)
        assert sub.candidates == 2 and set(sub.ref_matches) <= set(cands.tolist())
    assert ok_all >= 0.9 * len(seq) and ok_cand >= 0.9 * len(seq)


def test_a_query_gives_the_same_answer_whatever_drew_from_opencvs_rng_before(carpet):
    """FLANN's kd-trees are randomised from OpenCV's RNG: a per-query index over candidates is the
    same index, and the query the same matches and pose, after anything else used that RNG."""
    import cv2

    tex, base = carpet
    seq = tex.sequences[tex.test_sequences[0]]
    overlaps = overlap_matrix(seq.poses, tex.database.poses, tex.image_size).toarray()
    changed = 0
    for qi, rel in enumerate(seq.paths[:6]):
        image = tex.load_image(rel)
        cands = np.argsort(-overlaps[qi])[:6]
        first = base.localize(image, cands)
        cv2.randu(np.zeros((64, 64), np.float32), 0, 1)  # another user of the RNG in between
        cv2.setRNGSeed(qi + 1)
        again = base.localize(image, cands)
        assert first.ref_matches == again.ref_matches and first.inliers == again.inliers
        assert (first.pose is None) == (again.pose is None)
        if first.pose is not None:
            changed += not np.array_equal(first.pose, again.pose)
    assert changed == 0


def test_failures_have_a_reason_and_no_pose(carpet):
    tex, base = carpet
    w, h = tex.image_size
    flat = base.localize(np.full((h, w), 128, np.uint8))
    assert flat.pose is None and flat.reason in REASONS and "keypoints" in flat.reason and flat.keypoints == 0
    assert normalise(np.full((h, w), 7, np.uint8)).max() == 0
    query = tex.load_image(tex.sequences[tex.test_sequences[0]].paths[0])
    empty = base.localize(query, np.zeros(0, np.int64))
    assert empty.pose is None and empty.reason == "no candidates" and empty.candidates == 0
    # A reference far from the query: the ratio test or RANSAC fails, with a reason.
    far = base.localize(np.random.default_rng(0).integers(0, 256, (h, w), dtype=np.uint8), np.array([0]))
    assert (far.pose is None) == (far.reason != "") and far.reason in ("",) + REASONS


def test_conf_checked_and_described():
    assert BaselineConf().describe()["pipeline"] == "opencv"
    assert BaselineConf().describe()["ratio"] == 0.85
    with pytest.raises(InputError):
        BaselineConf(ratio=1.5).check()
    with pytest.raises(InputError):
        BaselineConf(ransac_px=0).check()
