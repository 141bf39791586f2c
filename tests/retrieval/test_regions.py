"""Region vectors of the cnn family (``DenseConf.regions``): the windows, the per-window
embeddings against the head over each window alone, the best-pair ranking against a literal
loop over every pair, and ``retrieve --regions`` end to end against the same literal loop."""
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DENSE = ROOT / "assets" / "models" / "dml_cnn_demo.pt"
NETVLAD = ROOT / "assets" / "models" / "dml_netvlad_demo.pt"


@pytest.mark.parametrize("h,w,n", [(30, 40, 4), (6, 8, 2), (3, 3, 4), (5, 7, 3)])
def test_region_windows_are_the_whole_grid_then_overlapping_windows_inside_it(h, w, n):
    from groundret.models.dense_cnn import region_windows

    wins = region_windows(h, w, n)
    assert wins[0] == (0, h, 0, w) and len(wins) == 1 + (2 * n - 1) ** 2
    covered = np.zeros((h, w), bool)
    for y0, y1, x0, x1 in wins[1:]:
        assert 0 <= y0 < y1 <= h and 0 <= x0 < x1 <= w
        assert (y1 - y0, x1 - x0) == (max(1, round(h / n)), max(1, round(w / n)))
        covered[y0:y1, x0:x1] = True
    assert covered.all()  # the windows leave no cell out
    assert region_windows(h, w, 1) == region_windows(h, w, 0) == [(0, h, 0, w)]


def test_region_embeddings_are_the_head_over_each_window_alone():
    """Vector 0 is the whole image's embedding; vector r is the head over window r's descriptors
    with their weights (the weights are the whole image's: a window keeps its cells' share)."""
    import torch

    from groundret.models.dense_cnn import DenseNetVlad, dense_conf, region_windows

    torch.manual_seed(5)
    net = DenseNetVlad(dense_conf(width=8, dim=8, clusters=4)).eval()
    x = torch.rand(3, 1, 48, 64)
    with torch.no_grad():
        out = net.region_embeddings(x, 2)
        d, w = net.dense_and_weight(x)
        wins = region_windows(d.shape[2], d.shape[3], 2)
        assert out.shape == (3, len(wins), net.embedding_dim) == (3, 10, 32)
        assert torch.allclose(out[:, 0], net(x), atol=1e-6)
        for r, (y0, y1, x0, x1) in enumerate(wins):
            expect = net.aggregate(d[:, :, y0:y1, x0:x1], w[:, y0:y1, x0:x1])
            assert torch.allclose(out[:, r], expect, atol=1e-5), r
        assert not torch.allclose(out[:, 1], out[:, 2], atol=1e-3)  # windows differ


def _literal_best_pair(queries: np.ndarray, refs: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(Q, R, D), (N, R, D) -> (Q, k) references by the smallest L2 distance over every pair of
    their vectors, and those distances: a plain loop."""
    idx, dist = [], []
    for q in queries:
        best = []
        for n, ref in enumerate(refs):
            best.append(min(float(np.linalg.norm(a - b)) for a in q.astype(np.float64) for b in ref.astype(np.float64)))
        order = sorted(range(len(refs)), key=lambda n: (best[n], n))[:k]
        idx.append(order)
        dist.append([best[n] for n in order])
    return np.array(idx), np.array(dist)


@pytest.mark.parametrize("index_name", ["brute", "faiss"])
def test_best_pair_ranking_is_exact_against_a_literal_loop(index_name):
    from groundret.nn.index import build_index
    from groundret.nn.best_pair import rank_by_best_pair

    rng = np.random.default_rng(2)
    n, regions, dim, k = 30, 5, 8, 4
    refs = rng.normal(size=(n, regions, dim)).astype(np.float32)
    queries = rng.normal(size=(7, regions, dim)).astype(np.float32)
    queries[0] = refs[11] + 0.01  # a near copy: its own reference first
    owner = np.repeat(np.arange(n), regions)
    index = build_index(index_name, refs.reshape(-1, dim))
    dist, idx = index.search(queries.reshape(-1, dim), k * regions)
    got_i, got_d = rank_by_best_pair(dist, idx, owner, regions, k)
    want_i, want_d = _literal_best_pair(queries, refs, k)
    assert got_i.shape == (7, k) and got_i[0, 0] == 11
    assert np.array_equal(got_i, want_i)
    assert np.allclose(got_d, want_d, atol=1e-4)
    empty = rank_by_best_pair(np.zeros((0, k * regions)), np.zeros((0, k * regions), np.int64), owner, regions, k)
    assert empty[0].shape == (0, k)


def _identity_pq(dim: int, runs: int, centroids: int, rng: np.random.Generator):
    """A ``compact.Projection`` that leaves vectors as they are, with a random product-quantiser
    codebook of ``runs`` x ``centroids`` (its codes decode to those centroids)."""
    from groundret.models.compact import Projection

    return Projection(np.zeros(dim, np.float32), np.eye(dim, dtype=np.float32), np.zeros(dim, np.int64), 1,
                      codebook=rng.normal(size=(runs, centroids, dim // runs)).astype(np.float32))


def test_blocked_best_pair_search_is_exact_against_a_literal_loop(monkeypatch):
    """``best_pair_search`` (what every exact index uses) against the literal loop: float32 and
    float16 references and product-quantiser codes read a block at a time (``CodedVectors``),
    blocks smaller than the map, query chunks that do not divide the queries, a duplicated
    reference (a tie goes to the lower index), k above the map's size, and empty input."""
    from groundret.models.compact import CodedVectors
    from groundret.nn import best_pair
    from groundret.nn.best_pair import best_pair_search, reference_mean

    rng = np.random.default_rng(5)
    n, regions, dim, k = 40, 5, 8, 6
    refs = rng.normal(size=(n, regions, dim)).astype(np.float32)
    refs[23] = refs[7]  # an exact tie: 7 ranks first
    queries = rng.normal(size=(9, regions, dim)).astype(np.float32)
    queries[0] = refs[7] + 0.01
    identity = _identity_pq(dim, 4, 16, rng)
    codes = rng.integers(0, 16, size=(n, regions, 4)).astype(np.uint8)
    codes[23] = codes[7]
    coded = CodedVectors(codes, identity)
    decoded = identity.decode(codes.reshape(-1, 4)).reshape(n, regions, dim)
    assert coded.shape == decoded.shape and np.array_equal(coded[3:5], decoded[3:5])
    assert np.array_equal(coded[np.array([9, 2])], decoded[[9, 2]])
    monkeypatch.setattr(best_pair, "QUERY_CHUNK", 4)  # 4 + 4 + 1 queries
    # (references a distance block of a 4-query chunk, references a read): 3 / all, all / 2, 1 / 1
    for pair_block, read_block in ((regions * regions * 3, 10 ** 6), (10 ** 6, regions * dim * 2), (1, 1)):
        monkeypatch.setattr(best_pair, "PAIR_BLOCK_ELEMENTS", pair_block * 4)
        monkeypatch.setattr(best_pair, "REFERENCE_BLOCK_ELEMENTS", read_block)
        for stored in (refs, refs.astype(np.float16), coded):
            got_i, got_d = best_pair_search(stored, queries, k)
            want_i, want_d = _literal_best_pair(queries, np.asarray(stored[:], np.float32), k)
            assert np.array_equal(got_i, want_i)
            assert np.allclose(got_d, want_d, atol=1e-9)
            kept_i, kept_d = best_pair_search(stored, queries, k, reference_mean(stored))  # the mean given
            assert np.array_equal(kept_i, got_i) and np.array_equal(kept_d, got_d)
    assert list(best_pair_search(refs, queries, k)[0][0, :2]) == [7, 23]
    all_i, _ = best_pair_search(refs, queries, n + 5)
    assert all_i.shape == (9, n) and all(sorted(row) == list(range(n)) for row in all_i)
    assert best_pair_search(refs, queries[:0], k)[0].shape == (0, k)
    assert best_pair_search(refs[:0], queries, k)[0].shape == (9, 0)


def test_region_search_takes_the_blocked_search_for_exact_indexes_and_the_index_path_otherwise(monkeypatch):
    from groundret.nn import best_pair
    from groundret.nn.best_pair import RegionSearch

    rng = np.random.default_rng(6)
    refs = rng.normal(size=(30, 4, 8)).astype(np.float32)
    queries = rng.normal(size=(5, 4, 8)).astype(np.float32)
    queries[0] = refs[17] + 0.01
    want_i, want_d = _literal_best_pair(queries, refs, 3)
    for name in ("brute", "faiss", "kdtree"):
        search = RegionSearch(refs, name)
        assert search.index is None  # exact: the blocked search
        got_i, got_d = search.search(queries, 3)
        assert np.array_equal(got_i, want_i) and np.allclose(got_d, want_d, atol=1e-9)
    hnsw = RegionSearch(refs, "faiss-hnsw")
    assert hnsw.index is not None  # approximate: that index over the 30 x 4 rows
    got_i, _ = hnsw.search(queries, 3)
    assert got_i.shape == (5, 3) and got_i[0, 0] == 17
    # product-quantiser codes: an exact index searches the codes as they are, an approximate one
    # is built over their reconstructions
    from groundret.models.compact import CodedVectors

    proj = _identity_pq(8, 2, 32, rng)
    coded = CodedVectors(proj.encode(refs.reshape(-1, 8)).reshape(30, 4, 2), proj)
    want_i, _ = _literal_best_pair(queries, coded[:], 3)
    small = RegionSearch(coded, "brute", "pq")  # within the budget: decoded once
    assert isinstance(small.refs, np.ndarray) and np.array_equal(small.search(queries, 3)[0], want_i)
    monkeypatch.setattr(best_pair, "DECODED_BUDGET", coded.decoded_bytes - 1)
    large = RegionSearch(coded, "brute", "pq")  # past it: the codes, decoded a block at a time
    assert large.refs is coded and np.array_equal(large.search(queries, 3)[0], want_i)
    assert RegionSearch(coded, "faiss-hnsw", "pq").search(queries, 3)[0].shape == (5, 3)


def test_retrieve_with_regions_matches_the_literal_best_pair(run_cli, tiny_data, tmp_path):
    """``groundret retrieve --regions 2`` with the shipped cnn model gives, for every query, the
    references of the literal best-pair loop over the model's region embeddings; the sidecar
    records the scale; --regions 0 is the whole-image retrieval; bad uses are one line."""
    import json

    import torch

    from groundret.data.dataset import load_dataset
    from groundret.data.images import texture_images
    from groundret.formats import read_retrievals
    from groundret.models.checkpoint import load_model

    out = tmp_path / "r2.tsv"
    res = run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", DENSE, "--regions", "2",
                  "--textures", "wood", "--k", "3", "--map-whitening", "0", "--out", out)
    assert res.code == 0, res.stderr
    assert json.loads(Path(str(out) + ".json").read_text())["regions"] == 2
    table = read_retrievals(out)
    texture = load_dataset(tiny_data, ["wood"]).textures["wood"]
    loaded = load_model(DENSE)
    net = loaded.model.for_texture("wood")
    store = texture_images(texture, loaded.input_size)

    def regional(paths):
        px = torch.from_numpy(store.pixels[store.rows(paths)]).unsqueeze(1).float() / 255.0
        with torch.no_grad():
            return net.region_embeddings(px, 2).numpy()

    refs = regional(texture.database.paths)
    seq = texture.sequences[texture.test_sequences[0]]
    want_i, _ = _literal_best_pair(regional(seq.paths), refs, 3)
    block = table.blocks[("wood", seq.name)]
    names = list(texture.database.paths)
    for q, path in enumerate(seq.paths):
        assert [names.index(r) for r in block[path].references] == list(want_i[q])

    whole = tmp_path / "r0.tsv"
    assert run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", DENSE, "--regions", "0",
                   "--textures", "wood", "--k", "3", "--map-whitening", "0", "--out", whole).code == 0
    plain = read_retrievals(whole).blocks[("wood", seq.name)]
    assert any(plain[p].references != block[p].references for p in seq.paths)  # the windows change some answers
    run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", DENSE, "--regions", "-1",
            "--textures", "wood", "--out", tmp_path / "bad.tsv").assert_input_error("--regions must not be negative")
    run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", NETVLAD, "--regions", "2",
            "--textures", "wood", "--out", tmp_path / "bad.tsv").assert_input_error("cnn-family models")
    assert not (tmp_path / "bad.tsv").exists()
