"""Map-consistent re-ranking (``groundret.retrieval.map_rerank``): the places and the slot
dealing against slow literal loops, what it does to a query on a hand-made map, and the
``groundret map-rerank`` verb on ``tiny`` (it never reads a query's pose)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from groundret.errors import InputError
from groundret.formats import read_retrievals
from groundret.geometry.overlap import overlap_matrix
from groundret.retrieval.map_rerank import MapGeometry, MapRerankConf, places, rerank_query

SIZE = (40, 30)  # W, H of the hand-made maps' images


def _poses(xy: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(N, 3, 3) image-to-map poses: image centre at ``xy``, rotated by ``angles`` (radians)."""
    out = np.zeros((len(xy), 3, 3))
    c, s = np.cos(angles), np.sin(angles)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    half = np.array([SIZE[0] / 2, SIZE[1] / 2])
    out[:, :2, 2] = xy - np.einsum("nij,j->ni", out[:, :2, :2], half)
    out[:, 2, 2] = 1.0
    return out


def _random_map(rng: np.random.Generator, n: int = 150, side: float = 300.0) -> MapGeometry:
    poses = _poses(rng.uniform(0, side, (n, 2)), rng.uniform(-np.pi, np.pi, n))
    return MapGeometry.of_texture(poses, SIZE)


def _literal_places(top, geometry):
    """places(), one candidate and one pair at a time."""
    top = [int(t) for t in top]
    dense = geometry.neighbours.toarray()
    adjacent = lambda a, b: a == b or dense[a, b] > 0  # noqa: E731
    left = list(range(len(top)))
    out = []
    while left:
        best, best_support = None, -1.0
        for i in left:
            support = sum(1.0 / (j + 1) for j in left if adjacent(top[i], top[j]))
            if support > best_support:
                best, best_support = i, support
        members = [j for j in left if adjacent(top[best], top[j])]
        weights = [1.0 / (j + 1) for j in members]
        centre = sum(w * geometry.centres[top[j]] for w, j in zip(weights, members)) / sum(weights)
        out.append((sum(weights), [top[j] for j in members], centre))
        left = [j for j in left if j not in members]
    return out


def _literal_rerank(candidates, geometry, k, conf):
    """rerank_query(), every distance computed and every slot dealt by hand."""
    chosen = list(candidates[: conf.keep])
    lists, supports = [], []
    for support, members, centre in _literal_places(candidates[: conf.anchors], geometry):
        supports.append(support)
        if len(members) < conf.agree:
            lists.append(members)
            continue
        dist = [float(np.hypot(*(geometry.centres[r] - centre))) for r in range(len(geometry.centres))]
        near = sorted((d, r) for r, d in enumerate(dist) if d <= conf.reach * geometry.diagonal)
        lists.append(members + [r for _, r in near])
    taken = [0] * len(lists)
    while len(chosen) < k:
        offers = [(p, next((r for r in refs if r not in chosen), None)) for p, refs in enumerate(lists)]
        offers = [(p, r) for p, r in offers if r is not None]
        if not offers:
            break
        p, r = max(offers, key=lambda o: (supports[o[0]] / (taken[o[0]] + 1), -o[0]))
        chosen.append(r)
        taken[p] += 1
    return chosen + [c for c in candidates if c not in chosen]


def test_places_match_a_literal_loop():
    rng = np.random.default_rng(0)
    for trial in range(30):
        geometry = _random_map(rng, side=150.0 + 20 * trial)
        top = rng.permutation(len(geometry.centres))[: rng.integers(1, 15)]
        got, want = places(top, geometry), _literal_places(top, geometry)
        assert [m for _, m, _ in got] == [m for _, m, _ in want]
        np.testing.assert_allclose([s for s, _, _ in got], [s for s, _, _ in want])
        np.testing.assert_allclose(np.array([c for _, _, c in got]), np.array([c for _, _, c in want]))
        assert sorted(r for _, m, _ in got for r in m) == sorted(top.tolist())  # every candidate in one place


def test_rerank_matches_a_literal_loop():
    rng = np.random.default_rng(1)
    for trial in range(25):
        geometry = _random_map(rng)
        candidates = rng.permutation(len(geometry.centres))[: rng.integers(1, 30)].tolist()
        conf = MapRerankConf(anchors=int(rng.integers(1, 12)), keep=int(rng.integers(0, 5)),
                             reach=float(rng.uniform(0.5, 1.5)), agree=int(rng.integers(1, 4)))
        k = int(rng.integers(1, 40))
        got = rerank_query(candidates, geometry, k, conf)
        assert got == _literal_rerank(candidates, geometry, k, conf), (trial, conf, k)
        assert len(got) == len(set(got)) and set(candidates) <= set(got)


@pytest.mark.parametrize("agree", [1, 2])
def test_a_consistent_place_fills_the_list_and_a_lone_candidate_keeps_its_share(agree):
    """A grid map; the query's top candidates are three references around one spot and, at rank
    2, a lone one across the map. The list fills with the spot's references (nearest first) and
    keeps the lone candidate; its place gets the slots its support earns where one candidate is
    enough agreement (``agree`` 1), only its own slot where a place needs two."""
    xs, ys = np.meshgrid(np.arange(0, 400, 20.0), np.arange(0, 400, 20.0))
    xy = np.stack([xs.ravel(), ys.ravel()], 1)
    geometry = MapGeometry.of_texture(_poses(xy, np.zeros(len(xy))), SIZE)
    index = {tuple(p): i for i, p in enumerate(xy)}
    spot = [index[(100.0, 100.0)], index[(120.0, 100.0)], index[(100.0, 120.0)]]
    lone = index[(340.0, 340.0)]
    candidates = [spot[0], lone, spot[1], spot[2]]
    got = rerank_query(candidates, geometry, 20, MapRerankConf(anchors=4, keep=1, agree=agree))
    assert got[0] == spot[0] and lone in got[:20] and len(got) == 20
    centre = xy[spot].T @ np.array([1, 1 / 3, 1 / 4]) / (1 + 1 / 3 + 1 / 4)
    near_lone = np.linalg.norm(xy[got[:20]] - xy[lone], axis=1) <= geometry.diagonal
    near_spot = np.linalg.norm(xy[got[:20]] - centre, axis=1) <= geometry.diagonal
    assert (near_lone | near_spot).all()
    # highest averages over 19 slots, supports 1 + 1/3 + 1/4 against 1/2: 15 to 4 (and the kept
    # one); a lone candidate's place that adds no neighbours: 18 to 1
    assert (near_spot.sum(), near_lone.sum()) == ((16, 4) if agree == 1 else (19, 1))
    spot_refs = [r for r in got[:20] if near_spot[got.index(r)] and r not in candidates]
    dist = np.linalg.norm(xy[spot_refs] - centre, axis=1)
    assert (np.diff(dist) >= -1e-9).all()  # the map's references nearest first
    # the geometry's diagonal is the footprint's: two footprints further apart never overlap
    grid = _poses(xy, np.zeros(len(xy)))
    pairs = overlap_matrix(grid, grid, SIZE).tocoo()
    assert (np.linalg.norm(xy[pairs.row] - xy[pairs.col], axis=1) < geometry.diagonal).all()


def test_nothing_in_gives_nothing_out_and_bad_settings_are_refused():
    geometry = _random_map(np.random.default_rng(2))
    assert rerank_query([], geometry, 10, MapRerankConf()) == []
    assert places(np.zeros(0, np.int64), geometry) == []
    for bad, match in ((MapRerankConf(anchors=0), "--anchors"), (MapRerankConf(keep=-1), "--keep"),
                       (MapRerankConf(reach=0), "--reach"), (MapRerankConf(agree=0), "--agree")):
        with pytest.raises(InputError, match=match):
            bad.check()
    assert MapGeometry.of_texture(np.zeros((0, 3, 3)), SIZE).centres.shape == (0, 2)


def test_map_rerank_on_tiny_raises_recall_and_never_reads_a_query_pose(tiny_data, run_cli, tmp_path):
    """BoW's top 5 on tiny, re-ranked: R_0@5 goes up, and the output is the same when the
    queries' pose files are gone (the re-ranking uses the map's poses only)."""
    base = tmp_path / "bow.tsv"
    assert run_cli("groundret", "retrieve", tiny_data, "--method", "bow", "--k", "5", "--out", base).code == 0
    out = tmp_path / "bow_map.tsv"
    result = run_cli("groundret", "map-rerank", tiny_data, base, "--out", out)
    assert result.code == 0, result.stderr
    reranked = read_retrievals(out)
    assert reranked.method == "bow+map" and reranked.k == 5
    side = json.loads((tmp_path / "bow_map.tsv.json").read_text())
    assert side["map_rerank"] == {"anchors": 10, "keep": 0, "reach": 1.0, "agree": 3}
    scores = {}
    for name, path in (("base", base), ("map", out)):
        assert run_cli("groundret", "evaluate", tiny_data, path, "--no-plots", "--out", tmp_path / name).code == 0
        scores[name] = json.loads((tmp_path / name / "report.json").read_text())["mean"]
    assert scores["map"]["recall"]["0"] > scores["base"]["recall"]["0"], scores
    assert scores["map"]["failures"] <= scores["base"]["failures"] + 1, scores

    blind = tmp_path / "blind"
    shutil.copytree(tiny_data, blind)
    for pose_file in blind.glob("*/test*.txt"):
        pose_file.unlink()
    again = tmp_path / "blind_map.tsv"
    assert run_cli("groundret", "map-rerank", blind, base, "--out", again).code == 0
    assert again.read_text() == out.read_text()


def test_map_rerank_bad_input_is_one_line_and_writes_nothing(tiny_data, run_cli, tmp_path):
    base = tmp_path / "random.tsv"
    assert run_cli("groundret", "retrieve", tiny_data, "--method", "random", "--k", "3", "--out", base).code == 0
    out = tmp_path / "out.tsv"
    run_cli("groundret", "map-rerank", tiny_data, base, "--anchors", "0", "--out", out).assert_input_error("--anchors")
    lines = base.read_text().splitlines()
    texture, sequence, query, rank, _, distance = lines[1].split("\t")
    bad = tmp_path / "bad.tsv"
    bad.write_text("\n".join([lines[0], "\t".join([texture, sequence, query, rank, "database/nope.png", distance])]) + "\n")
    run_cli("groundret", "map-rerank", tiny_data, bad, "--out", out).assert_input_error("bad.tsv", "database/nope.png")
    assert not out.exists() and not (tmp_path / "out.tsv.json").exists()
