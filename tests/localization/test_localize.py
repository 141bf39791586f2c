"""Initial localization: geometry helpers, voting, RANSAC, and the stage end to end on a
hand-made map whose answers are known (queries rendered from the map at known poses)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from groundret.geometry import rigid as g2
from groundret.localization import localize as loc
from groundret.cli import main as cli_main
from groundret.data.dataset import load_dataset
from groundret.data.pose_files import write_image_list, write_pose_file
from groundret.io import write_image
from groundret.geometry.overlap import overlap_shapely
from groundret.formats import (LOCALIZE_STEPS, POSES_HEADER, DetailRow, PoseRow, Retrievals, read_details, read_poses,
                               read_retrievals, write_details, write_poses, write_retrievals)
from groundret.errors import InputError
from groundret.localization.conf import LocalizeConf
from groundret.localization.pose_estimation import REASONS, ransac_rigid, refine, vote
from groundret.localization.texture_map import ANGLE_SIGN, SMALL_MAP_ROWS, Matcher, TextureMap

W, H = 320, 240
MM_PER_PX = 0.2


# ----------------------------------------------------------------------------- hand-made data
def ground(w: int, h: int, seed: int) -> np.ndarray:
    """A float32 (h, w) gray texture in [0, 255]: band-limited noise at three scales."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w))
    for sigma, amp in ((1.5, 0.4), (3.5, 1.0), (9.0, 1.0)):
        n = cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), sigma)
        img += amp * n / n.std()
    img = (img - img.min()) / (img.max() - img.min()) * 255.0
    return img.astype(np.float32)


def pose_at(cx: float, cy: float, theta_deg: float) -> np.ndarray:
    """Pose whose image centre lands on map (cx, cy) with orientation theta."""
    return g2.compose(g2.rigid_matrix(0.0, cx, cy), g2.rigid_matrix(math.radians(theta_deg), 0.0, 0.0),
                      g2.rigid_matrix(0.0, -W / 2, -H / 2))


def render(world: np.ndarray, T: np.ndarray) -> np.ndarray:
    """The (H, W) uint8 image a camera at pose T sees (SPEC pixels: origin at the corner)."""
    import cv2

    half = g2.rigid_matrix(0.0, 0.5, 0.5)
    M = g2.compose(np.linalg.inv(half), T, half)  # pixel-centre (cv2) index coordinates
    img = cv2.warpAffine(world, M[:2], (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


QUERY_POSES = {"test/q0.png": (700.0, 500.0, 37.0), "test/q1.png": (530.0, 420.0, -123.0),
               "test/q2.png": (905.0, 610.0, 90.0), "test/q3.png": (610.0, 560.0, 171.0)}
FAR = "test/far.png"  # noise from another world: overlaps nothing


def build_dataset(root: Path, name: str = "ground") -> Path:
    tex = root / name
    world = ground(1500, 1100, seed=1)
    rng = np.random.default_rng(2)
    refs, ref_poses = [], []
    for cy in range(260, 860, 110):
        for cx in range(260, 1260, 140):
            T = pose_at(cx + rng.uniform(-20, 20), cy + rng.uniform(-20, 20), rng.uniform(-180, 180))
            rel = f"database/{len(refs):04d}.png"
            write_image(tex / rel, render(world, T))
            refs.append(rel)
            ref_poses.append(T)
    write_pose_file(tex / "database.txt", refs, np.stack(ref_poses))
    paths, poses = [], []
    for rel, (cx, cy, th) in QUERY_POSES.items():
        T = pose_at(cx, cy, th)
        write_image(tex / rel, render(world, T))
        paths.append(rel)
        poses.append(T)
    other = ground(W, H, seed=99)
    write_image(tex / FAR, np.round(other).astype(np.uint8))
    paths.append(FAR)
    poses.append(pose_at(700.0, 500.0, 0.0))
    write_image_list(tex / "test.test", paths)
    write_pose_file(tex / "test.txt", paths, np.stack(poses))
    # A sequence without ground truth.
    write_image_list(tex / "test_free.test", ["test/q0.png", FAR])
    (tex / "calibration.json").write_text(json.dumps({"mm_per_px": MM_PER_PX}))
    return root


@pytest.fixture(scope="module")
def hand_data(tmp_path_factory) -> Path:
    return build_dataset(tmp_path_factory.mktemp("loc") / "data")


def read_tsv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    lines = path.read_text().splitlines()
    header = lines[0].split("\t")
    return header, [dict(zip(header, ln.split("\t"))) for ln in lines[1:]]


def estimated_poses(out: Path) -> dict[tuple[str, str], np.ndarray | None]:
    return {(sequence, query): row.pose for (_, sequence, query), row in read_details(out / "details.tsv").items()}


def overlapping(data: Path, query: str, min_overlap: float = 0.05) -> list[str]:
    tex = load_dataset(data).textures["ground"]
    o = overlap_shapely(pose_at(*QUERY_POSES[query])[None], tex.database.poses, tex.image_size)[0]
    order = np.argsort(-o)
    return [tex.database.paths[i] for i in order if o[i] >= min_overlap]


def write_candidates(path: Path, data: Path, per_query: dict[str, list[str]], sequence: str = "test") -> Path:
    ret = Retrievals(method="hand", meta={"k": max(len(v) for v in per_query.values())})
    for q, refs in per_query.items():
        ret.add("ground", sequence, q, refs, np.arange(len(refs), dtype=float))
    return write_retrievals(path, ret)


# ----------------------------------------------------------------------------- geometry
def test_fit_rigid_matches_numerical_least_squares():
    from scipy.optimize import minimize

    rng = np.random.default_rng(0)
    src = rng.uniform(0, 300, (40, 2))
    T = g2.rigid_matrix(math.radians(-141.0), 37.5, -12.25)
    dst = g2.apply(T, src) + rng.normal(0, 0.7, src.shape)
    est = g2.fit_rigid(src, dst)

    def cost(p):
        return np.sum((g2.apply(g2.rigid_matrix(*p), src) - dst) ** 2)

    best = min((minimize(cost, [a, 0, 0], method="Nelder-Mead", options=dict(xatol=1e-10, fatol=1e-12, maxiter=20000))
                for a in np.linspace(-3, 3, 7)), key=lambda r: r.fun)
    assert cost([math.atan2(est[1, 0], est[0, 0]), est[0, 2], est[1, 2]]) <= best.fun + 1e-6
    assert np.allclose(g2.fit_rigid(src, g2.apply(T, src)), T, atol=1e-9)
    assert np.allclose(est[:2, :2] @ est[:2, :2].T, np.eye(2))


def test_fit_rigid_pairs_equals_fit_rigid():
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 100, (50, 2, 2))
    dst = rng.uniform(0, 100, (50, 2, 2))
    R, t = g2.fit_rigid_pairs(src, dst)
    for h in range(50):
        assert np.allclose(g2.from_rt(R[h], t[h]), g2.fit_rigid(src[h], dst[h]), atol=1e-9)


def test_pose_errors_at_image_centre():
    T = pose_at(100.0, 200.0, 10.0)
    # Rotating about the image centre moves no centre: pure orientation error.
    S = g2.compose(pose_at(100.0, 200.0, 11.0))
    trans, rot = g2.pose_errors(S, T, (W, H), 0.5)
    assert trans == pytest.approx(0.0, abs=1e-9) and rot == pytest.approx(1.0)
    trans, rot = g2.pose_errors(pose_at(103.0, 204.0, -179.5), pose_at(100.0, 200.0, 179.5), (W, H), 0.5)
    assert trans == pytest.approx(2.5) and rot == pytest.approx(1.0)


# ----------------------------------------------------------------------------- voting
def test_vote_counts_equal_literal_neighbourhood_loop():
    conf = LocalizeConf(cell_px=10.0, angle_bin_deg=30.0)
    rng = np.random.default_rng(3)
    c = rng.uniform(0, 60, (300, 2))
    theta = rng.uniform(-math.pi, math.pi, 300)
    c[:40] = rng.normal(33, 3, (40, 2))
    theta[:40] = rng.normal(math.radians(175), 0.05, 40)  # straddles the +-180 wrap
    mask, votes = vote(theta, c, conf)
    nb = 12
    cells = [(int(math.floor(x / 10)), int(math.floor(y / 10)), int(math.floor((math.degrees(a) % 360) / 30)) % nb)
             for (x, y), a in zip(c, theta)]

    def near(a, b):
        da = abs(a[2] - b[2])
        return abs(a[0] - b[0]) <= 1 and abs(a[1] - b[1]) <= 1 and min(da, nb - da) <= 1

    grid = {(x + dx, y + dy, (a + da) % nb) for x, y, a in cells for dx in (-1, 0, 1) for dy in (-1, 0, 1) for da in (-1, 0, 1)}
    counts = {g: sum(near(g, cell) for cell in cells) for g in grid}
    assert votes == max(counts.values())
    winner = [g for g, n in counts.items() if n == votes]
    assert any(np.array_equal(mask, np.array([near(w, cell) for cell in cells])) for w in winner)
    assert mask[:40].all()


@pytest.mark.parametrize("rows,matcher", [(500, "bf"), (500, "torch"), (500, "bf16"), (500, "faiss"),
                                          (SMALL_MAP_ROWS + 1, "bf")])
def test_exact_matchers_neighbours_equal_a_literal_search(rows, matcher):
    """Every exact float back end (the bfloat16 screen, the torch product + top-k, faiss flat,
    and "bf", which picks one of them by CPU and map size) gives the literal nearest
    descriptors and their L2 distances."""
    rng = np.random.default_rng(rows)
    base = rng.uniform(0, 100, (rows, 128)).astype(np.float32)
    queries = (base[rng.choice(rows, 40)] + rng.normal(0, 3, (40, 128))).astype(np.float32)
    conf = LocalizeConf(matcher=matcher).for_image((320, 240))
    m = Matcher(base, conf)
    if matcher == "bf16":
        assert m.screen is not None
    if matcher == "torch":
        assert m.torch_search is not None
    dist, idx = m.knn(queries, 8)
    base64 = base.astype(np.float64)
    literal = np.stack([np.sqrt(((base64 - q) ** 2).sum(1)) for q in queries.astype(np.float64)])
    expect = np.argsort(literal, axis=1, kind="stable")[:, :8]
    assert np.array_equal(idx, expect)
    assert np.allclose(dist, np.take_along_axis(literal, expect, axis=1), rtol=1e-4)
    # a subset of the rows (a top-k's references), indices counting into it
    rows_sub = rng.choice(rows, rows // 2, replace=False)
    m = Matcher(base, conf, rows=rows_sub)
    dist, idx = m.knn(queries, 8)
    expect = np.argsort(literal[:, rows_sub], axis=1, kind="stable")[:, :8]
    assert np.array_equal(idx, expect)
    empty_d, empty_i = m.knn(np.zeros((0, 128), np.float32), 8)
    assert empty_d.shape[0] == 0 and empty_i.shape[0] == 0


def test_ransac_recovers_transform_among_outliers():
    rng = np.random.default_rng(4)
    T = g2.rigid_matrix(math.radians(63.0), 500.0, -80.0)
    src = rng.uniform(0, 320, (200, 2))
    dst = g2.apply(T, src) + rng.normal(0, 0.3, src.shape)
    dst[:120] = rng.uniform(-200, 900, (120, 2))  # 60 % outliers
    conf = LocalizeConf().for_image((320, 240))  # pixel parameters of 320x240 images
    est, inl = ransac_rigid(src, dst, conf, np.random.default_rng(0))
    est, inl = refine(src, dst, est, conf)
    assert inl[120:].all() and inl[:120].sum() <= 2
    assert abs(g2.wrap_deg(g2.angle_deg(est) - 63.0)) < 0.05
    assert np.abs(g2.apply(est, [[160, 120]]) - g2.apply(T, [[160, 120]])).max() < 0.2


@pytest.mark.parametrize("feature", ["sift", "orb"])
def test_keypoint_angle_convention_with_rotated_image(feature):
    """Turning the camera by +theta on the map (y-down frame) turns the ground by -theta in the
    image: keypoint angles change by -ANGLE_SIGN * theta."""
    import cv2

    from groundret.models.local_features import Extractor, FeatureConf

    world = ground(600, 600, seed=5)
    ext = Extractor(FeatureConf(name=feature, max_keypoints=500))
    a = pose_at(300, 300, 0.0)
    b = pose_at(300, 300, 50.0)
    ka, da = ext(render(world, a))
    kb, db = ext(render(world, b))
    norm = cv2.NORM_HAMMING if da.dtype == np.uint8 else cv2.NORM_L2
    diffs = []
    for m in cv2.BFMatcher(norm, crossCheck=True).match(da, db):
        # the same map point: b's pixel = b^-1 a (a's pixel)
        p = g2.apply(np.linalg.inv(b) @ a, ka[m.queryIdx : m.queryIdx + 1, :2])[0]
        if np.linalg.norm(p - kb[m.trainIdx, :2]) < 1.5:
            diffs.append(g2.wrap_deg(kb[m.trainIdx, 3] - ka[m.queryIdx, 3]))
    assert len(diffs) > 30
    assert abs(np.median(diffs) + ANGLE_SIGN[feature] * 50.0) < 2.0


# ----------------------------------------------------------------------------- the stage
def test_known_poses_localized_against_all_references(hand_data, tmp_path):
    out = loc.main({"mode": "all", "sequence": "test"}, hand_data, tmp_path / "all")
    poses = estimated_poses(out)
    errors = []
    for q, (cx, cy, th) in QUERY_POSES.items():
        est = poses[("test", q)]
        assert est is not None, q
        centre = g2.apply(est, [[W / 2, H / 2]])[0]
        errors.append(np.hypot(centre[0] - cx, centre[1] - cy))
        assert errors[-1] < 0.5, (q, centre, (cx, cy))
        assert abs(g2.wrap_deg(g2.angle_deg(est) - th)) < 0.1, (q, g2.angle_deg(est), th)
        # the whole footprint, not only the centre
        corners = np.array([[0, 0], [W, 0], [W, H], [0, H]], float)
        assert np.abs(g2.apply(est, corners) - g2.apply(pose_at(cx, cy, th), corners)).max() < 0.5
    # Far below 0.5 px only with the right keypoint origin (KEYPOINT_OFFSET): a quarter-pixel
    # slip between the keypoint and SPEC pixel conventions costs ~0.3 px here.
    assert np.median(errors) < 0.1
    assert poses[("test", FAR)] is None
    far = read_details(out / "details.tsv")[("ground", "test", FAR)]
    assert far.status == "failed" and far.reason in REASONS
    report = json.loads((out / "localization.json").read_text())
    t = report["textures"]["ground"]
    assert report["mode"] == "all" and report["k"] is None
    assert t["queries"] == 5 and t["success_rate"] == pytest.approx(4 / 5)
    assert t["median_translation_mm"] < 0.5 * MM_PER_PX and t["median_rotation_deg"] < 0.1
    assert sum(t["failures"].values()) == 1


def test_known_pose_with_retrieved_candidates_and_far_query(hand_data, tmp_path):
    q = "test/q0.png"
    good = overlapping(hand_data, q)
    tex = load_dataset(hand_data).textures["ground"]
    bad = [r for r in tex.database.paths if r not in overlapping(hand_data, q, 1e-9)]
    # the far query gets candidates that do overlap q0: it must still fail
    rfile = write_candidates(tmp_path / "r.tsv", hand_data, {q: bad[:3] + good[:4], FAR: good[:6]})
    out = loc.main({"mode": "retrievals", "k": 7, "rerank": True}, hand_data, tmp_path / "top", rfile)
    poses = estimated_poses(out)
    est = poses[("test", q)]
    cx, cy, th = QUERY_POSES[q]
    assert np.hypot(*(g2.apply(est, [[W / 2, H / 2]])[0] - (cx, cy))) < 0.5
    assert abs(g2.wrap_deg(g2.angle_deg(est) - th)) < 0.1
    assert poses[("test", FAR)] is None
    header, rows = read_tsv(out / "poses.tsv")
    assert tuple(header) == POSES_HEADER
    far = next(r for r in rows if r["query"] == FAR)
    assert far["success"] == "0" and far["x_px"] == far["y_px"] == far["theta_deg"] == ""
    assert far["translation_error_mm"] == far["rotation_error_deg"] == ""  # no pose: no error either
    # Re-ranking puts the overlapping references ahead of the non-overlapping ones.
    rr = read_retrievals(out / "reranked.tsv")
    ranked = rr.blocks[("ground", "test")][q].references
    assert sorted(ranked) == sorted(bad[:3] + good[:4])
    assert set(ranked[:4]) == set(good[:4])
    d = rr.blocks[("ground", "test")][q].distances
    assert np.all(np.diff(d) >= 0)
    report = json.loads((out / "localization.json").read_text())
    assert report["mode"] == "retrievals" and report["k"] == 7
    assert report["conf"]["coarse_scale"] == 1.0  # re-ranking by full-resolution inliers: no coarse try
    # q0 found its pose among its 7 candidates; the far query was tried again against the map
    # neighbours of its 6 (two rings out) and still, rightly, found none
    far_detail = read_details(out / "details.tsv")[("ground", "test", FAR)]
    assert far_detail.pose is None and far_detail.candidates > 6
    assert report["textures"]["ground"]["candidates_mean"] == (7 + far_detail.candidates) / 2
    # ... and last against the whole map (the fallback), where it is not either
    assert far_detail.candidates == len(tex.database)
    assert report["textures"]["ground"]["whole_map_queries"] == 1
    assert report["textures"]["ground"]["whole_map_index_build_ms"] > 0
    plain = loc.main({"mode": "retrievals", "k": 7, "expand_candidates": 0, "whole_map_fallback": False},
                     hand_data, tmp_path / "plain", rfile)
    report = json.loads((plain / "localization.json").read_text())
    assert report["textures"]["ground"]["candidates_mean"] == 6.5  # 7 and 6: no second try
    assert report["textures"]["ground"]["whole_map_queries"] == 0
    assert report["textures"]["ground"]["whole_map_index_build_ms"] is None


def test_wrong_candidates_fall_back_to_the_whole_map_with_its_pose(hand_data, tmp_path):
    """A query whose candidates are all elsewhere is localized by the whole-map fallback, to the
    very pose the all-references search finds (the same tries, the same seeded RANSAC); without
    the fallback it is not localized."""
    q = "test/q0.png"
    tex = load_dataset(hand_data).textures["ground"]
    elsewhere = [r for r in tex.database.paths if r not in overlapping(hand_data, q, 1e-9)]
    rfile = write_candidates(tmp_path / "r.tsv", hand_data, {q: elsewhere[:4], FAR: elsewhere[:4]})
    no_rings = {"mode": "retrievals", "k": 4, "max_queries": 1, "expand_candidates": 0}  # the map is small: rings reach q0
    fallback = loc.main(no_rings, hand_data, tmp_path / "fallback", rfile)
    against_all = loc.main({"mode": "all", "max_queries": 1}, hand_data, tmp_path / "all")
    without = loc.main({**no_rings, "whole_map_fallback": False}, hand_data, tmp_path / "without", rfile)
    assert estimated_poses(against_all)[("test", q)] is not None
    assert np.array_equal(estimated_poses(fallback)[("test", q)], estimated_poses(against_all)[("test", q)])
    assert estimated_poses(without)[("test", q)] is None
    detail = read_details(fallback / "details.tsv")[("ground", "test", q)]
    assert detail.candidates == len(tex.database)
    report = json.loads((fallback / "localization.json").read_text())["textures"]["ground"]
    assert report["whole_map_queries"] == 1 and report["success_rate"] == 1.0
    # groundviz's explanation makes the same tries: the whole map's pose too
    from groundret.localization.query_tries import Inspector

    refs = np.array([tex.database.paths.index(r) for r in elsewhere[:4]])
    explained = Inspector(tex, {"expand_candidates": 0}).explain(tex.load_image(q), refs, q)
    assert np.allclose(explained.pose, estimated_poses(fallback)[("test", q)])
    assert len(explained.candidates) == len(tex.database) and explained.tries >= 2


def test_candidate_sets_and_the_try_plan():
    """Rings stop at max_ring_fraction of the map where the whole map follows; the whole map
    is added once, never where a set already holds every reference; every reference alone
    where there are no candidates. The plan: the candidates and the whole map coarse first, a
    ring at full resolution only."""
    from scipy.sparse import csr_matrix

    from groundret.localization.conf import LocalizeConf
    from groundret.localization.query_tries import candidate_sets, try_plan

    n = 20  # a line of references, each overlapping the next and the one before
    pairs = [(i, j) for i in range(n) for j in (i - 1, i, i + 1) if 0 <= j < n]
    near = csr_matrix((np.ones(len(pairs)), ([i for i, _ in pairs], [j for _, j in pairs])), shape=(n, n))
    refs = np.array([9, 10])
    conf = LocalizeConf(expand_candidates=5, max_ring_fraction=0.25)
    sets = candidate_sets(refs, n, conf, lambda: near)
    assert [sorted(s.refs) for s in sets] == [[9, 10], list(range(8, 12)), list(range(n))]  # 6 of 20 > 0.25: no ring 2
    assert [s.kind for s in sets] == ["candidates", "ring", "map"]
    no_fallback = candidate_sets(refs, n, LocalizeConf(expand_candidates=5, whole_map_fallback=False), lambda: near)
    assert [len(s.refs) for s in no_fallback] == [2, 4, 6, 8, 10, 12]  # no size limit without the whole map after
    # rings that grow to every reference are the map, tried coarse first as the map is
    to_all = candidate_sets(refs, n, LocalizeConf(expand_candidates=10, whole_map_fallback=False), lambda: near)
    assert [s.kind for s in to_all][-2:] == ["ring", "map"] and len(to_all[-1].refs) == n
    assert try_plan(to_all, 2)[-2:] == [(len(to_all) - 1, 0, True), (len(to_all) - 1, 1, False)]
    assert [len(s.refs) for s in candidate_sets(np.arange(n)[::-1], n, conf, lambda: near)] == [n]
    assert [s.refs.tolist() for s in candidate_sets(None, 3, conf, lambda: near)] == [[0, 1, 2]]
    assert try_plan(sets, 2) == [(0, 0, True), (0, 1, False), (1, 1, False), (2, 0, True), (2, 1, False)]
    assert try_plan(sets[:1], 1) == [(0, 0, False)]
    assert try_plan([], 2) == []


def test_output_formats_and_empty_cells_without_ground_truth(hand_data, tmp_path):
    out = loc.main({"mode": "all", "sequence": "test_free"}, hand_data, tmp_path / "free")
    header, rows = read_tsv(out / "poses.tsv")
    assert tuple(header) == POSES_HEADER
    assert [r["query"] for r in rows] == ["test/q0.png", FAR]
    q0, far = rows
    assert q0["success"] == "1" and q0["translation_error_mm"] == "" and q0["rotation_error_deg"] == ""
    assert abs(float(q0["x_px"]) - 700.0) < 0.5 and abs(float(q0["y_px"]) - 500.0) < 0.5
    assert abs(float(q0["theta_deg"]) - 37.0) < 0.1
    assert far["success"] == "0" and all(far[c] == "" for c in header[4:])
    for row in rows:
        assert len(row) == 9
    report = json.loads((out / "localization.json").read_text())
    assert set(report) >= {"mode", "k", "textures", "mean"}
    t = report["textures"]["ground"]
    assert set(t) >= {"queries", "success_rate", "median_translation_mm", "median_rotation_deg", "time_ms"}
    assert set(t["time_ms"]) >= {"features", "matching", "voting", "ransac", "total"}
    assert t["time_ms"]["total"] >= t["time_ms"]["matching"] > 0
    assert t["scored"] == 0 and t["success_rate"] == 0.5  # without ground truth: found a pose
    assert t["median_translation_mm"] is None
    assert report["mean"]["success_rate"] == 0.5


def test_details_and_poses_read_back_what_was_written(tmp_path):
    pose = g2.rigid_matrix(0.3, 12.5, -4.0)
    times = dict.fromkeys(LOCALIZE_STEPS, 1.25)
    a, b = ("t", "s", "a.png"), ("t", "s", "b.png")
    back = read_details(write_details(tmp_path / "details.tsv", [(a, DetailRow("", 5, 900, 40, 30, 25, times, pose)),
                                                                  (b, DetailRow("too few matches", 5, 0, 0, 0, 0, times, None))]))
    assert list(back) == [a, b]
    assert back[a].status == "ok" and np.allclose(back[a].pose, pose, rtol=1e-9) and back[a].times_ms == times
    assert (back[a].candidates, back[a].query_keypoints, back[a].matches, back[a].votes, back[a].inliers) == (5, 900, 40, 30, 25)
    assert back[b].status == "failed" and back[b].pose is None and back[b].reason == "too few matches"
    got = read_poses(write_poses(tmp_path / "poses.tsv", [(a, PoseRow(True, 1.5, 2.25, -30.0)), (b, PoseRow(False))]))
    assert got[a].success and got[a].has_pose and (got[a].x_px, got[a].y_px, got[a].theta_deg) == (1.5, 2.25, -30.0)
    assert math.isnan(got[a].translation_error_mm) and math.isnan(got[a].rotation_error_deg)
    assert not got[b].success and not got[b].has_pose
    bad = tmp_path / "bad.tsv"
    bad.write_text((tmp_path / "details.tsv").read_text().replace("\tok\t", "\tfailed\t"))
    with pytest.raises(InputError, match=r"bad.tsv:2: status"):
        read_details(bad)


@pytest.mark.parametrize("feature,matcher", [("orb", "bf"), ("sift", "flann")])
def test_other_features_and_matchers(hand_data, tmp_path, feature, matcher):
    out = loc.main({"mode": "all", "feature": feature, "matcher": matcher, "keypoints": 1500}, hand_data, tmp_path / "o")
    poses = estimated_poses(out)
    found = 0
    for q, (cx, cy, th) in QUERY_POSES.items():
        est = poses[("test", q)]
        if est is not None:
            found += 1
            assert np.hypot(*(g2.apply(est, [[W / 2, H / 2]])[0] - (cx, cy))) < 2.0
            assert abs(g2.wrap_deg(g2.angle_deg(est) - th)) < 0.5
    assert found >= 3
    assert poses[("test", FAR)] is None


def test_cli_writes_outputs(hand_data, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli_main(["localize", str(hand_data), "--all", "--sequence", "test_free", "--out", str(tmp_path / "c")])
    assert exc.value.code == 0
    assert (tmp_path / "c" / "localization.json").exists()
    from groundret.formats import read_poses

    poses = read_poses(tmp_path / "c" / "poses.tsv")  # the sequence asked for, each query at its pose
    assert [(s, q) for _, s, q in poses] == [("test_free", "test/q0.png"), ("test_free", FAR)]
    q0, far = poses.values()
    cx, cy, th = QUERY_POSES["test/q0.png"]
    assert q0.success and np.hypot(q0.x_px - cx, q0.y_px - cy) < 2.0 and abs(g2.wrap_deg(q0.theta_deg - th)) < 0.5
    assert not far.success


def test_cli_preset_and_set_reach_the_stage(hand_data, tmp_path, capsys):
    """``--preset`` then ``--set`` over it: the settings shown are those the stage runs with and
    records in localization.json."""
    import json

    from groundret.localization.localize import PRESETS

    with pytest.raises(SystemExit) as exc:
        cli_main(["localize", "--preset", "big-map", "--set", "ivf_probe=8", "--show-settings"])
    assert exc.value.code == 0
    shown = dict(line.split("=", 1) for line in capsys.readouterr().out.splitlines())
    assert shown["matcher"] == PRESETS["big-map"]["matcher"] == "ivf" and shown["ivf_probe"] == "8"
    assert shown["map_keypoints"] == str(PRESETS["big-map"]["map_keypoints"])
    out = tmp_path / "s"
    with pytest.raises(SystemExit) as exc:
        cli_main(["localize", str(hand_data), "--all", "--sequence", "test_free", "--set", "matcher=faiss",
                  "--set", "min_inliers=7", "--set", "keypoints=300", "--out", str(out)])
    assert exc.value.code == 0
    conf = json.loads((out / "localization.json").read_text())["conf"]
    assert conf["matcher"] == "faiss" and conf["min_inliers"] == 7 and conf["map_keypoints"] is None
    assert conf["feature"]["max_keypoints"] == 300


def _cli_error(args: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        cli_main(["localize", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    return err


def test_bad_input_exits_2_with_one_line(hand_data, tmp_path, capsys):
    out = tmp_path / "bad"
    err = _cli_error([str(hand_data), "--retrievals", str(tmp_path / "missing.tsv"), "--out", str(out)], capsys)
    assert "missing.tsv" in err and "not found" in err
    good = write_candidates(tmp_path / "r.tsv", hand_data, {"test/q0.png": overlapping(hand_data, "test/q0.png")[:3]})
    for k in ("0", "-3"):
        err = _cli_error([str(hand_data), "--retrievals", str(good), "--k", k, "--out", str(out)], capsys)
        assert "--k" in err
    unknown = write_candidates(tmp_path / "u.tsv", hand_data, {"test/nope.png": overlapping(hand_data, "test/q0.png")[:3]})
    err = _cli_error([str(hand_data), "--retrievals", str(unknown), "--out", str(out)], capsys)
    assert "u.tsv" in err and "test/nope.png" in err
    err = _cli_error([str(hand_data), "--all", "--feature", "nosuch", "--out", str(out)], capsys)
    assert "nosuch" in err
    err = _cli_error([str(hand_data), "--all", "--textures", "nosuch", "--out", str(out)], capsys)
    assert "nosuch" in err
    for name in ("ivf_probe", "map_keypoints"):
        err = _cli_error([str(hand_data), "--all", "--set", f"{name}=0", "--out", str(out)], capsys)
        assert f"{name} must be a positive integer" in err
    err = _cli_error([str(hand_data), "--all", "--set", "nosuch=1", "--out", str(out)], capsys)
    assert "--set nosuch: not a setting of localize" in err
    err = _cli_error([str(hand_data), "--out", str(out)], capsys)
    assert "--retrievals" in err and "--all" in err
    assert not out.exists()  # no partial output


def test_first_keypoints_keeps_each_references_first_rows():
    rng = np.random.default_rng(5)
    counts = [5, 2, 0, 4]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    n = offsets[-1]
    kps = np.column_stack([rng.uniform(0, 50, (n, 2)), rng.uniform(size=n), rng.uniform(0, 360, n)]).astype(np.float32)
    desc = rng.uniform(0, 100, (n, 128)).astype(np.float32)
    poses = np.stack([g2.rigid_matrix(0.1 * i, 10.0 * i, 0.0) for i in range(len(counts))])
    tmap = TextureMap.from_features(kps, desc, offsets, poses)
    small = tmap.first_keypoints(3)
    assert np.diff(small.offsets).tolist() == [3, 2, 0, 3]
    keep = [0, 1, 2, 5, 6, 7, 8, 9]
    assert np.array_equal(small.descriptors, desc[keep])
    assert np.array_equal(small.xy, tmap.xy[keep]) and np.array_equal(small.ref_of, tmap.ref_of[keep])


def test_ivf_matcher_searching_every_cell_is_exact():
    """The inverted file is approximate through its probes; with every cell probed it is the
    literal search (and with few probes it still finds most true neighbours)."""
    rng = np.random.default_rng(6)
    base = rng.uniform(0, 100, (6000, 128)).astype(np.float32)
    queries = (base[rng.choice(6000, 50)] + rng.normal(0, 3, (50, 128))).astype(np.float32)
    literal = np.stack([np.sqrt(((base.astype(np.float64) - q) ** 2).sum(1)) for q in queries.astype(np.float64)])
    expect = np.argsort(literal, axis=1, kind="stable")[:, :4]
    every = Matcher(base, LocalizeConf(matcher="ivf", ivf_probe=10_000).for_image((320, 240)))
    assert every.backend == "faiss IVF"
    _, idx = every.knn(queries, 4)
    assert np.array_equal(idx, expect)
    few = Matcher(base, LocalizeConf(matcher="ivf", ivf_probe=4).for_image((320, 240)))
    _, idx = few.knn(queries, 4)
    assert (idx[:, 0] == expect[:, 0]).mean() >= 0.8


def test_tiny_preset_all_vs_oracle_candidates(tiny_data, tmp_path):
    """On the tiny preset, queries localize against all references and against their
    truly overlapping references, with (near) the same success."""
    ds = load_dataset(tiny_data)
    name = next(iter(ds.textures))
    tex = ds.textures[name]
    seq = tex.sequences[tex.test_sequences[0]]
    o = overlap_shapely(seq.poses, tex.database.poses, tex.image_size)
    ret = Retrievals(method="oracle", meta={"k": 5})
    for qi, q in enumerate(seq.paths):
        order = np.argsort(-o[qi])[:5]
        ret.add(name, seq.name, q, [tex.database.paths[i] for i in order], -o[qi][order])
    rfile = write_retrievals(tmp_path / "oracle.tsv", ret)
    top = json.loads((loc.main({"k": 5, "textures": [name]}, tiny_data, tmp_path / "top", rfile) / "localization.json").read_text())
    allr = json.loads((loc.main({"mode": "all", "textures": [name]}, tiny_data, tmp_path / "all") / "localization.json").read_text())
    a, t = allr["textures"][name], top["textures"][name]
    assert a["queries"] == t["queries"] == len(seq)
    assert t["success_rate"] > 0.5 and a["success_rate"] > 0.5


def test_reference_map_gives_the_rows_of_the_whole_map(tiny_data, tmp_path, monkeypatch):
    """Extracted reference by reference (cold cache) or loaded whole (the stage's cache): the
    same rows, in the same order, as ``TextureMap.build(...).subset``; ``map_keypoints`` cuts both."""
    import threading

    from groundret.data.dataset import load_dataset
    from groundret.localization.conf import LocalizeConf
    from groundret.localization.texture_map import ReferenceMap, TextureMap

    monkeypatch.setenv("GROUNDRET_CACHE", str(tmp_path / "cache"))  # a cache no other test filled
    tex = next(iter(load_dataset(tiny_data).textures.values()))
    refs = np.array([5, 0, 3])
    for first, conf in ((True, LocalizeConf().for_image(tex.image_size)), (False, LocalizeConf(map_keypoints=40).for_image(tex.image_size))):
        lazy = ReferenceMap(tex, conf)
        # First nothing is cached, so nothing is loaded; then the whole map (cached by TextureMap.build below).
        assert (lazy.full is None) == first and lazy.complete != first
        part = lazy.subset(refs)
        assert lazy.extracted == (3 if first else 0)
        whole = TextureMap.build(tex, conf)
        if conf.map_keypoints:
            whole = whole.first_keypoints(conf.map_keypoints)
        expect = whole.subset(refs)
        for name in ("xy", "angle", "descriptors", "offsets", "ref_of"):
            assert np.array_equal(getattr(part, name), getattr(expect, name)), name
        stop = threading.Event()
        lazy.warm(stop)
        assert lazy.complete
        loaded = ReferenceMap(tex, conf)  # the whole texture's cache is there now (TextureMap.build)
        assert loaded.full is not None and loaded.complete
        assert np.array_equal(loaded.subset(refs).descriptors, expect.descriptors)
    assert len(ReferenceMap(tex, LocalizeConf().for_image(tex.image_size)).subset(np.zeros(0, np.int64)).ref_of) == 0
