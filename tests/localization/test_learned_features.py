"""The learned local feature (``learned``, ``sift+learned``) and the stressed queries it is for
(``groundret stress``): the shipped model's dense descriptors at SIFT's keypoints, real
OpenCV SIFT, real torch, on the tiny preset."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from groundret.data.dataset import load_dataset
from groundret.formats import read_poses
from groundret.geometry.overlap import overlap_matrix
from groundret.localization import localize as loc
from groundret.localization.conf import LocalizeConf, make_conf
from groundret.localization.pose_estimation import _match, match
from groundret.localization.query_tries import Inspector
from groundret.localization.texture_map import PooledMatcher, TextureMap
from groundret.models.learned_features import STRIDE, sample_grid
from groundret.models.local_features import Extractor, FeatureConf, descriptor_parts


@pytest.fixture(scope="module")
def stressed(tiny_data, tmp_path_factory) -> Path:
    from groundret.data import stress

    out = tmp_path_factory.mktemp("stress") / "data"
    return stress.main(stress.StressConf(), tiny_data, out, ["concrete"])


def test_sample_grid_equals_a_literal_bilinear_read():
    import torch

    rng = np.random.default_rng(0)
    dense = torch.from_numpy(rng.standard_normal((5, 7, 9)).astype(np.float32))
    uv = np.array([[0.0, 0.0], [3.3, 7.9], [31.9, 23.5], [40.0, -3.0], [17.25, 11.0]])
    got = sample_grid(dense, uv)
    d = dense.numpy()
    for row, (u, v) in zip(got, uv):
        x, y = np.clip(u / STRIDE, 0, 8), np.clip(v / STRIDE, 0, 6)  # border: the edge cells
        x0, y0 = int(min(np.floor(x), 7)), int(min(np.floor(y), 5))
        fx, fy = x - x0, y - y0
        want = ((1 - fx) * (1 - fy) * d[:, y0, x0] + fx * (1 - fy) * d[:, y0, x0 + 1]
                + (1 - fx) * fy * d[:, y0 + 1, x0] + fx * fy * d[:, y0 + 1, x0 + 1])
        np.testing.assert_allclose(row, want / np.linalg.norm(want), atol=1e-5)
    assert sample_grid(dense, np.zeros((0, 2))).shape == (0, 5)


def test_descriptors_side_by_side_are_each_types_own(tiny_data):
    tex = load_dataset(tiny_data).textures["concrete"]
    image = tex.load_image(tex.database.paths[0])
    conf = FeatureConf("sift+learned", max_keypoints=200, normalize="stretch", contrast_threshold=0.01, select="scale")
    kps, desc = Extractor(conf)(image)
    sift_cols, learned_cols = descriptor_parts(conf)
    assert (sift_cols.stop - sift_cols.start, learned_cols.stop - learned_cols.start) == (128, 32)
    skps, sdesc = Extractor(FeatureConf("sift", 200, normalize="stretch", contrast_threshold=0.01, select="scale"))(image)
    np.testing.assert_array_equal(kps, skps)
    np.testing.assert_array_equal(desc[:, sift_cols], sdesc)
    np.testing.assert_allclose(np.linalg.norm(desc[:, learned_cols], axis=1), 1.0, atol=1e-5)
    # the cache key names the network's weights
    assert len(conf.key()["descriptor_model"]) == 64 and "descriptor_model" not in FeatureConf("sift").key()


def test_pooled_matches_are_the_union_of_each_parts(tiny_data):
    tex = load_dataset(tiny_data).textures["concrete"]
    lconf = make_conf({"feature": "sift+learned"}).for_image(tex.image_size)
    ref = replace_budget(lconf, 300)
    fs = [Extractor(ref)(tex.load_image(p)) for p in tex.database.paths[:4]]
    offsets = np.cumsum([0] + [len(k) for k, _ in fs])
    from groundret.localization.texture_map import to_spec_pixels

    tmap = TextureMap.from_features(to_spec_pixels(np.concatenate([k for k, _ in fs]), ref),
                                    np.concatenate([d for _, d in fs]), offsets, tex.database.poses[:4], "sift+learned")
    qkps, qdesc = Extractor(ref)(tex.load_image(tex.sequences["test"].paths[0]))
    matcher = PooledMatcher(tmap.descriptors, lconf)
    q, r = match(qkps, qdesc, tmap, matcher, None, lconf)
    literal = set()
    for cols, part in matcher.parts:
        pq, pr = _match(qkps, qdesc[:, cols], tmap, part, None, lconf)
        literal |= set(zip(pq.tolist(), pr.tolist()))
    assert set(zip(q.tolist(), r.tolist())) == literal and len(q) == len(literal) > 0


def replace_budget(conf: LocalizeConf, n: int) -> FeatureConf:
    from dataclasses import replace

    return replace(conf.feature, max_keypoints=n)


def test_learned_correspondences_agree_with_the_true_transform(tiny_data):
    tex = load_dataset(tiny_data).textures["concrete"]
    seq = tex.sequences["test"]
    overlap = overlap_matrix(seq.poses, tex.database.poses, tex.image_size).toarray()
    inspector = Inspector(tex, make_conf({"feature": "learned"}))
    for qi in range(3):
        ref = int(np.argmax(overlap[qi]))
        ex = inspector.explain(tex.load_image(seq.paths[qi]), np.array([ref]), seq.paths[qi])
        assert ex.pose is not None and ex.inliers >= 30, (qi, ex.reason, ex.inliers)
        T = seq.poses[qi]
        uv = ex.keypoints[ex.query_kp[ex.inlier]]
        err = np.linalg.norm(uv @ T[:2, :2].T + T[:2, 2] - ex.map_xy[ex.inlier], axis=1)  # map px = image px here
        assert np.mean(err < 1.0) >= 0.8, (qi, np.round(np.sort(err)[::-1][:10], 2))


def _successes(out: Path) -> dict[str, tuple[float, float, float] | None]:
    rows = read_poses(out / "poses.tsv")
    return {key[2]: ((r.x_px, r.y_px, r.theta_deg) if r.success else None) for key, r in rows.items()}


def test_combined_localizes_blurred_queries_that_sift_misses(stressed, tmp_path):
    runs = {}
    for feature in ("sift", "sift+learned"):
        loc.main({"mode": "all", "sequence": "stress_blur", "feature": feature}, stressed, tmp_path / feature)
        runs[feature] = _successes(tmp_path / feature)
    sift, both = runs["sift"], runs["sift+learned"]
    assert sift.keys() == both.keys() and len(sift) == 16
    # SIFT's successes are kept, pose for pose (SIFT is tried first) ...
    for query, pose in sift.items():
        if pose is not None:
            assert both[query] == pose, query
    # ... and blurred queries that SIFT misses are found
    rescued = [q for q in sift if sift[q] is None and both[q] is not None]
    assert len(rescued) >= 3, (sum(p is not None for p in sift.values()), sum(p is not None for p in both.values()))
    summary = json.loads((tmp_path / "sift+learned" / "localization.json").read_text(encoding="utf-8"))
    assert summary["conf"]["feature"]["name"] == "sift+learned"


def test_stress_writes_the_degraded_sequences_at_the_same_poses(tiny_data, stressed):
    src = load_dataset(tiny_data).textures["concrete"]
    tex = load_dataset(stressed).textures["concrete"]
    assert sorted(tex.test_sequences) == ["stress_blur", "stress_dark", "test"]
    for name in ("stress_blur", "stress_dark"):
        np.testing.assert_array_equal(tex.sequences[name].poses, src.sequences["test"].poses)
    np.testing.assert_array_equal(tex.database.poses, src.database.poses)
    normal = src.load_image(src.sequences["test"].paths[0]).astype(float)
    dark = tex.load_image(tex.sequences["stress_dark"].paths[0]).astype(float)
    blur = tex.load_image(tex.sequences["stress_blur"].paths[0]).astype(float)
    assert dark.mean() < 0.15 * normal.mean()
    assert np.abs(np.diff(blur, axis=1)).mean() + np.abs(np.diff(blur, axis=0)).mean() < \
        0.8 * (np.abs(np.diff(normal, axis=1)).mean() + np.abs(np.diff(normal, axis=0)).mean())
    assert not list(stressed.glob("*.partial"))


def test_stress_and_feature_model_bad_input(run_cli, tiny_data, tmp_path):
    out = tmp_path / "stressed"
    run_cli("groundret", "stress", tiny_data, "--out", out, "--sequence", "nope",
            "--textures", "wood").assert_input_error("no sequence 'nope'")
    assert not (out / "wood").exists() and not list(out.glob("*.partial"))
    run_cli("groundret", "stress", tiny_data, "--out", out, "--blur", "0.9,0.1").assert_input_error("--blur")
    assert run_cli("groundret", "stress", tiny_data, "--out", out, "--textures", "wood").code == 0
    run_cli("groundret", "stress", tiny_data, "--out", out, "--textures", "wood",
            "--dark", "0.2,0.3").assert_input_error("stress.json", "other settings")
    run_cli("groundret", "localize", tiny_data, "--all", "--feature", "learned", "--feature-model", tmp_path / "none.pt",
            "--out", tmp_path / "loc").assert_input_error("none.pt", "learned descriptor model not found")
    assert not (tmp_path / "loc").exists()
    run_cli("groundret", "localize", tiny_data, "--all", "--feature", "sift", "--feature-model", tmp_path / "none.pt",
            "--out", tmp_path / "loc").assert_input_error("learned feature types")


def test_viewer_draws_the_learned_matches_beside_sifts(stressed, tmp_path):
    """The matches view of a blurred query that SIFT fails: the learned feature's matches beside
    SIFT's, with their inlier counts, on the same candidates."""
    from groundret.formats import read_details
    from groundret.retrieval import retrieve
    from groundviz.app import serve
    from groundviz.browser import free_port

    rfile = retrieve.main({"method": "random", "k": 5, "sequence": "stress_blur"}, stressed, tmp_path / "random.tsv")
    loc_dir = loc.main({"mode": "all", "sequence": "stress_blur", "feature": "sift"}, stressed, tmp_path / "loc")
    details = read_details(loc_dir / "details.tsv")
    v = serve(stressed, [rfile], [loc_dir], "127.0.0.1", free_port())
    try:
        v.set_texture("concrete")
        v.set_mode("matches")
        v.set_order(failures_only=True)
        assert v.state.order
        rescued = 0
        for position in range(len(v.state.order)):
            v.set_position(position)
            qv = v.view.query_view(v.state.method, "concrete", v.state.current_query())
            if details[("concrete", qv.sequence, qv.query)].pose is not None:
                continue  # shown for its retrieval's failure, not its localization's
            shown = v.shown["matches"]
            assert shown["pose"] is None and shown["other"]["feature"] == "learned"
            assert f"{shown['other']['inliers']} inliers" in v.inspect.other_info.content
            rescued += shown["other"]["pose"] is not None
        assert rescued >= 3
    finally:
        v.stop()


def test_pooled_features_from_the_store_give_the_in_memory_poses(run_cli, stressed, tmp_path):
    rfile = tmp_path / "dml.tsv"
    assert run_cli("groundret", "retrieve", stressed, "--method", "dml", "--k", "5", "--sequence", "stress_blur",
                   "--out", rfile).code == 0
    assert run_cli("groundret", "index", stressed, "--feature-store", tmp_path / "store", "--feature", "sift+learned").code == 0
    common = ("--retrievals", rfile, "--k", "5", "--feature", "sift+learned", "--sequence", "stress_blur")
    stored = run_cli("groundret", "localize", stressed, *common, "--feature-store", tmp_path / "store", "--out", tmp_path / "a")
    memory = run_cli("groundret", "localize", stressed, *common, "--set", "whole_map_fallback=false",
                     "--set", "bounded_rings=true", "--out", tmp_path / "b")
    assert stored.code == memory.code == 0, stored.stderr + memory.stderr
    assert (tmp_path / "a" / "poses.tsv").read_bytes() == (tmp_path / "b" / "poses.tsv").read_bytes()
    # a store of the pooled features is not a SIFT store
    run_cli("groundret", "localize", stressed, "--retrievals", rfile, "--k", "5", "--feature", "sift",
            "--feature-store", tmp_path / "store", "--out", tmp_path / "c").assert_input_error("other settings")


def test_features_benchmark_section_on_tiny(stressed, tmp_path):
    from benchmarks import bench_features

    rows = bench_features.feature_rows("tiny", stressed, 5, tmp_path)
    success = {(r.extra["feature"], r.extra["sequence"]): r for r in rows if "sequence" in r.extra}
    assert set(success) == {(f, s) for f in bench_features.FEATURES for s in ("test", "stress_blur", "stress_dark")}
    for seq in ("test", "stress_blur", "stress_dark"):
        both, sift = success["sift+learned", seq], success["sift", seq]
        assert both.extra["queries"] == sift.extra["queries"] == 16
        assert both.extra["successes"] >= sift.extra["successes"]  # SIFT's poses are kept
    timed = [r for r in rows if r.extra.get("step")]
    assert len(timed) == 3 * 2 * 2 and all(r.value > 0 for r in timed)
