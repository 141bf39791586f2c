"""The learned local feature (``learned``: the shipped model's dense descriptors on a grid of
keypoints; ``sift+learned``: SIFT's tries, then the learned ones) and the stressed queries it is for
(``groundret stress``): real OpenCV SIFT, real torch, on the tiny preset."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import groundret.geometry.rigid as g2
from groundret.data.dataset import load_dataset
from groundret.formats import read_poses
from groundret.geometry.overlap import overlap_matrix
from groundret.localization import localize as loc
from groundret.localization.conf import make_conf
from groundret.localization.query_tries import Inspector
from groundret.localization.texture_map import ANGLE_SIGN
from groundret.models.learned_features import STRIDE, GridDetector, sample_grid
from groundret.models.local_features import Extractor, FeatureConf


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


def test_a_combined_type_is_its_parts_in_turn(tiny_data):
    """``sift+learned``: the tries of SIFT, then of the learned feature, each with its own
    settings for the image size (the grid's every point and inlier threshold for the learned);
    no one extractor serves it; the cache key names the network's weights."""
    conf = make_conf({"feature": "sift+learned"})
    size = load_dataset(tiny_data).textures["concrete"].image_size
    sift, learned = conf.tries(size)
    assert [c.feature.name for c in sift] == ["sift"] * len(sift) and [c.feature.name for c in learned] == ["learned"] * len(learned)
    alone = make_conf({"feature": "learned"}).tries(size)
    assert len(alone) == 1 and learned[-1].inlier_px == alone[0][-1].inlier_px > sift[-1].inlier_px
    assert learned[-1].feature.max_keypoints == learned[-1].feature.grid(size)[1] == -(-size[0] // STRIDE) * -(-size[1] // STRIDE)  # a point a cell
    with pytest.raises(ValueError, match="part by part"):
        Extractor(conf.feature)
    assert len(conf.feature.key()["descriptor_model"]) == 64 and "descriptor_model" not in FeatureConf("sift").key()


def test_grid_keypoints_turn_with_the_image():
    """The grid is the centres of the trunk's cells, every STRIDE pixels of an image read at its
    own size; a quarter turn (129 = 4 x 32 + 1 pixels a side) maps it onto itself, and every point
    keeps its response while its angle turns by the quarter, with ANGLE_SIGN's sign."""
    import cv2

    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.integers(0, 256, (129, 129)).astype(np.uint8), (0, 0), 2.0)
    image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX)
    det = GridDetector()
    a = {(round(k.pt[0]), round(k.pt[1])): k for k in det.detect(image)}
    b = {(round(k.pt[0]), round(k.pt[1])): k for k in det.detect(np.ascontiguousarray(np.rot90(image)))}
    assert len(a) == len(b) == 33 * 33 and {x % STRIDE for x, _ in a} == {y % STRIDE for _, y in a} == {0}
    strong = np.median([k.response for k in a.values()])
    turned = 0
    for (x, y), ka in a.items():
        kb = b[(y, 128 - x)]  # np.rot90: pixel (x, y) goes to (y, W - 1 - x)
        assert kb.response == pytest.approx(ka.response, rel=1e-3, abs=1e-6)
        if ka.response > strong:  # a flat patch's centroid has no direction to keep
            turn = (kb.angle - ka.angle + 180.0) % 360.0 - 180.0
            assert abs(turn + ANGLE_SIGN["learned"] * 90.0) < 1e-2, ((x, y), ka.angle, kb.angle)
            turned += 1
    assert turned > 500
    assert det.detect(np.zeros((5, 5), np.uint8)) == []


def test_subcell_moves_a_grid_match_to_the_peak_of_its_similarity():
    """Where the similarity to the map descriptor is a parabola over the query's grid, each axis
    moves exactly to its peak; a keypoint without both neighbours on an axis stays; empty in,
    empty out."""
    from groundret.localization.pose_estimation import subcell

    step, peak = 4.0, np.array([9.3, 6.1])
    xy = np.array([(x, y) for y in np.arange(5) * step for x in np.arange(5) * step]) + 0.5
    sim = 1.0 - np.sum((xy - (peak + 0.5)) ** 2, axis=1) / 400.0
    qdesc = np.stack([sim, np.zeros_like(sim), np.sqrt(1.0 - sim ** 2)], 1)
    mdesc = np.array([[1.0, 0.0, 0.0]] * 3)
    q = np.array([12, 7, 2])  # (8, 8): inside; (8, 4): inside; (8, 0): no neighbour above
    got = subcell(xy, qdesc, q, mdesc)
    np.testing.assert_allclose(got[0], peak + 0.5, atol=1e-4)
    np.testing.assert_allclose(got[1], peak + 0.5, atol=1e-4)  # a step away: the parabola is the same
    np.testing.assert_allclose(got[2], [peak[0] + 0.5, xy[2, 1]], atol=1e-4)
    assert subcell(xy, qdesc, np.zeros(0, np.int64), np.zeros((0, 3))).shape == (0, 2)


def test_learned_correspondences_agree_with_the_true_transform(tiny_data):
    """Grid keypoints refined between the grid's points (``subcell``): most inliers pair a map
    point with a query position within 1 px of its true image, far closer than the grid point
    itself, and the pose is sub-pixel."""
    tex = load_dataset(tiny_data).textures["concrete"]
    seq = tex.sequences["test"]
    overlap = overlap_matrix(seq.poses, tex.database.poses, tex.image_size).toarray()
    inspector = Inspector(tex, make_conf({"feature": "learned"}))
    centre = np.array([[tex.image_size[0] / 2, tex.image_size[1] / 2]])
    for qi in range(3):
        ref = int(np.argmax(overlap[qi]))
        ex = inspector.explain(tex.load_image(seq.paths[qi]), np.array([ref]), seq.paths[qi])
        assert ex.pose is not None and ex.inliers >= 30, (qi, ex.reason, ex.inliers)
        T = seq.poses[qi]
        err = {}
        for name, uv in (("grid", ex.keypoints[ex.query_kp[ex.inlier]]), ("refined", ex.query_xy[ex.inlier])):
            err[name] = np.linalg.norm(uv @ T[:2, :2].T + T[:2, 2] - ex.map_xy[ex.inlier], axis=1)  # map px = image px
        # measured: 77-80 % within 1 px, median 0.7 px, against 35 % and 1.3 px on the grid alone
        assert np.mean(err["refined"] < 1.0) >= 0.7 and np.median(err["refined"]) < 0.8, \
            (qi, np.round(np.sort(err["refined"])[::-1][:10], 2))
        assert np.median(err["refined"]) < 0.65 * np.median(err["grid"]), qi
        assert np.linalg.norm(g2.apply(ex.pose, centre) - g2.apply(T, centre)) < 0.5, qi
        assert abs(g2.wrap_deg(g2.angle_deg(ex.pose) - g2.angle_deg(T))) < 0.3, qi


def _successes(out: Path) -> dict[str, tuple[float, float, float] | None]:
    rows = read_poses(out / "poses.tsv")
    return {key[2]: ((r.x_px, r.y_px, r.theta_deg) if r.success else None) for key, r in rows.items()}


def _runs(stressed: Path, tmp_path: Path, features: dict[str, dict]) -> dict[str, dict]:
    """Each named run's localize --all on stress_blur: query -> (pose found, its inliers, success);
    the pose a tuple of the 3x3 matrix's numbers, None where none was found."""
    from groundret.formats import read_details

    runs = {}
    for name, conf in features.items():
        loc.main({"mode": "all", "sequence": "stress_blur", **conf}, stressed, tmp_path / name)
        success = _successes(tmp_path / name)
        runs[name] = {key[2]: (None if d.pose is None else tuple(d.pose.ravel()), d.inliers, success[key[2]] is not None)
                      for key, d in read_details(tmp_path / name / "details.tsv").items()}
    return runs


def test_combined_localizes_blurred_queries_that_sift_misses(stressed, tmp_path):
    confirm = make_conf({}).confirm_inliers
    runs = _runs(stressed, tmp_path, {"sift": {"feature": "sift"}, "sift+learned": {"feature": "sift+learned"}})
    sift, both = runs["sift"], runs["sift+learned"]
    assert sift.keys() == both.keys() and len(sift) == 16
    # SIFT's poses with enough inliers are kept, pose for pose (SIFT is tried first); a weak one
    # only gives way to a pose with more inliers ...
    for query, (pose, inliers, _) in sift.items():
        if pose is not None and inliers >= confirm:
            assert both[query] == sift[query], query
        elif pose is not None:
            assert both[query][1] >= inliers, query
    # ... and blurred queries that SIFT misses are found
    rescued = [q for q in sift if not sift[q][2] and both[q][2]]
    assert len(rescued) >= 3, (sum(ok for *_, ok in sift.values()), sum(ok for *_, ok in both.values()))
    summary = json.loads((tmp_path / "sift+learned" / "localization.json").read_text(encoding="utf-8"))
    assert summary["conf"]["feature"]["name"] == "sift+learned"


def test_combined_keeps_the_pose_with_more_inliers(stressed, tmp_path):
    """Every SIFT pose confirmed (``confirm_inliers`` above any count): each query's pose is, of
    SIFT's and the learned feature's, the one with more inliers (SIFT's on a tie); with 0, SIFT's
    wherever it has one. Against all references there is one candidate set, so the learned
    feature's confirming tries are those it makes alone."""
    runs = _runs(stressed, tmp_path, {"sift": {"feature": "sift"}, "learned": {"feature": "learned"},
                                      "always": {"feature": "sift+learned", "confirm_inliers": 10 ** 6},
                                      "never": {"feature": "sift+learned", "confirm_inliers": 0}})
    replaced = 0
    for query, sift in runs["sift"].items():
        learned = runs["learned"][query]
        if sift[0] is None:
            want = learned
        else:
            want = sift if learned[0] is None or sift[1] >= learned[1] else learned
        replaced += want != sift and sift[0] is not None
        assert runs["always"][query][:2] == want[:2], query
        assert runs["never"][query][:2] == (sift if sift[0] is not None else learned)[:2], query
    assert replaced >= 1  # the literal rule is exercised, not SIFT's poses alone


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


def test_combined_features_from_the_store_give_the_in_memory_poses(run_cli, stressed, tmp_path):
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
    # the store holds each part's features: SIFT alone reads its own, a store of SIFT alone has no learned ones
    assert run_cli("groundret", "localize", stressed, "--retrievals", rfile, "--k", "5", "--feature", "sift",
                   "--feature-store", tmp_path / "store", "--out", tmp_path / "c").code == 0
    assert run_cli("groundret", "index", stressed, "--feature-store", tmp_path / "sift_store").code == 0
    run_cli("groundret", "localize", stressed, *common, "--feature-store", tmp_path / "sift_store",
            "--out", tmp_path / "d").assert_input_error("other settings")


def test_features_benchmark_section_on_tiny(stressed, tmp_path):
    from benchmarks import bench_features

    rows = bench_features.feature_rows("tiny", stressed, 5, tmp_path, adapt_minutes=0.02)
    adapted = {f + bench_features.ADAPTED for f in bench_features.FEATURES if f != "sift"}
    success = {(r.extra["feature"], r.extra["sequence"]): r for r in rows if "sequence" in r.extra}
    assert set(success) == {(f, s) for f in {*bench_features.FEATURES, *adapted}
                            for s in ("test", "stress_blur", "stress_dark")}
    # the adapted runs read the model that train --from-map wrote
    for name in adapted:
        summary = json.loads((tmp_path / name.replace(" ", "_") / "localization.json").read_text(encoding="utf-8"))
        assert summary["conf"]["feature"]["model"] == str(tmp_path / "adapted.pt")
    assert json.loads((tmp_path / "adapted.json").read_text())["data"]["from_map"]
    rows = [r for r in rows if not r.extra["feature"].endswith(bench_features.ADAPTED)]
    for seq in ("test", "stress_blur", "stress_dark"):
        both, sift = success["sift+learned", seq], success["sift", seq]
        assert both.extra["queries"] == sift.extra["queries"] == 16
        assert both.extra["successes"] >= sift.extra["successes"]
    error = {(r.extra["feature"], bool(r.extra.get("common"))): r for r in rows if "translation error" in r.name}
    assert len(error) == 2 * len(bench_features.FEATURES)
    # on SIFT's own successes, SIFT's median is that of all the poses it finds (the localize
    # summary's): on tiny each of them is a success
    assert error["sift", True].value == pytest.approx(error["sift", False].value, abs=1e-5)  # poses.tsv: 5 decimals
    assert int(error["sift+learned", True].note.split()[0]) >= int(error["learned", True].note.split()[0])
    timed = [r for r in rows if r.extra.get("step")]
    assert len(timed) == 3 * (2 * 2 + 2) and all(r.value > 0 for r in timed)
    normal = {(r.extra["feature"], r.extra["stat"]) for r in timed if r.extra.get("sequence_timed") == "test"}
    assert normal == {(f, stat) for f in bench_features.FEATURES for stat in ("median", "mean")}
