"""Compact embeddings (groundret project): dims, agreement with the full embedding, float16
storage against float32, old checkpoints, bad input. On ``tiny`` with the shipped models."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from groundret.models.compact import fit_projection
from groundret.nn.index import build_index

ROOT = Path(__file__).resolve().parents[2]
NETVLAD = ROOT / "assets" / "models" / "dml_netvlad_demo.pt"
DENSE = ROOT / "assets" / "models" / "dml_cnn_demo.pt"  # the cnn family: one network per texture
TEX = "concrete,wood"


def _retrieve(run_cli, data: Path, out: Path, model: Path | None = None, k: int = 5, extra: tuple = ()) -> dict:
    from groundret.formats import read_retrievals

    args = ["retrieve", data, "--method", "dml", "--k", k, "--textures", TEX, "--map-whitening", "0", "--out", out, *extra]
    res = run_cli("groundret", *args, *(["--model", model] if model else []))
    assert res.code == 0, res.stderr
    table = read_retrievals(out)
    return _ranked(table)


def _ranked(table) -> dict:
    """{(texture, sequence, query): [(reference, distance), ...] best first}."""
    return {(t, s, q): list(zip(r.references, r.distances.tolist()))
            for (t, s), block in table.blocks.items() for q, r in block.items()}


def _agreement(full: dict, proj: dict) -> tuple[float, float]:
    """Over the same queries: the share whose first reference agrees, and the mean share of the top k
    the two rankings have in common."""
    assert full.keys() == proj.keys()
    top1 = float(np.mean([full[q][0][0] == proj[q][0][0] for q in full]))
    shared = float(np.mean([len({r for r, _ in full[q]} & {r for r, _ in proj[q]}) / len(full[q]) for q in full]))
    return top1, shared


@pytest.fixture(scope="session")
def projected(tiny_data, smallcnn_model, tmp_path_factory) -> dict[str, Path]:
    import argparse

    from groundret.training import projection

    out = tmp_path_factory.mktemp("proj")
    paths = {"f32": out / "p.pt", "f16": out / "p16.pt", "cnn": out / "cnn.pt", "dense": out / "dense.pt",
             "pq": out / "pq.pt"}
    jobs = [(NETVLAD, paths["f32"], ["--dims", "256"]), (NETVLAD, paths["f16"], ["--dims", "256", "--float16"]),
            (smallcnn_model, paths["cnn"], ["--dims", "32"]), (DENSE, paths["dense"], ["--dims", "2048", "--power", "0", "--float16"]),
            (DENSE, paths["pq"], ["--dims", "128", "--power", "0", "--pq", "32"])]
    parser = argparse.ArgumentParser()
    projection.add_arguments(parser)
    for model, dst, extra in jobs:  # in this process: the command's own entry point, without five interpreter starts
        assert projection.run(parser.parse_args([str(model), str(tiny_data), "--out", str(dst), "--textures", TEX, *extra])) == 0
    return paths


def test_fit_projection_dims_and_variance():
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(300, 8)) @ rng.normal(size=(8, 64))).astype(np.float32) + rng.normal(scale=0.01, size=(300, 64)).astype(np.float32)
    p = fit_projection(x, 16, blocks=4, power=0.0, shrinkage=0.0)
    assert p.dims == 16 and p.apply(x).shape == (300, 16) and p.apply(x).dtype == np.float32
    assert np.all(np.diff(p.block_of) >= 0) and p.components.shape == (16, 16)
    # plain PCA of rank-8 data keeps every distance (to the rounding and the small noise)
    full = fit_projection(x, 64, blocks=1, power=0.0, shrinkage=0.0)
    y = full.apply(x)
    d_full = np.linalg.norm(x[:20, None] - x[None, :20], axis=2)
    d_proj = np.linalg.norm(y[:20, None] - y[None, :20], axis=2)
    assert np.allclose(d_full, d_proj, atol=1e-3)
    # rank-limited: 5 samples give at most 4 directions, whatever is asked
    assert fit_projection(x[:5], 64, blocks=1).dims <= 4


def test_principal_directions_of_fewer_rows_than_dimensions_are_the_svds():
    """More dimensions than rows (their Gram matrix's eigenpairs): the variances and directions of
    the literal SVD of the centred rows, a direction of a rank-deficient set dropped, not made up."""
    from groundret.models.compact import _block_eigen

    rng = np.random.default_rng(5)
    for n, s, rank in ((40, 300, 40), (40, 300, 12), (2, 50, 2)):
        x = rng.normal(size=(n, rank)) @ rng.normal(size=(rank, s)) * np.linspace(3.0, 0.1, s)
        xc = x - x.mean(0)
        lam, vecs = _block_eigen(xc)
        _, sv, vt = np.linalg.svd(xc, full_matrices=False)
        want = sv[sv > sv[0] * 1e-6] ** 2 / (n - 1)
        assert len(lam) == len(want) == min(rank, n - 1), (n, rank, len(lam))
        assert np.allclose(lam, want, rtol=1e-9)
        sign = np.sign((vecs * vt[:len(lam)]).sum(1))[:, None]
        assert np.allclose(vecs * sign, vt[:len(lam)], atol=1e-8)
        assert np.allclose(vecs @ vecs.T, np.eye(len(lam)), atol=1e-9)


def test_streamed_moments_and_projection_against_the_whole_fit_set():
    """``MomentAccumulator`` over uneven batches (one longer than its ROWS) against numpy's mean
    and covariance of all rows at once, far from the origin (a shift keeps it from cancelling);
    the projection fitted from those moments against ``fit_projection`` of the rows (the same
    directions up to sign, the same whitening); no rows: an error, not a projection."""
    from groundret.errors import InputError
    from groundret.models.compact import MomentAccumulator, fit_projection_from_moments

    rng = np.random.default_rng(3)
    x = (rng.normal(size=(700, 6)) @ rng.normal(size=(6, 24)) + rng.normal(scale=0.05, size=(700, 24)) + 1000.0).astype(np.float32)
    acc = MomentAccumulator(24)
    acc.ROWS = 128
    for a, b in [(0, 3), (3, 300), (300, 301), (301, 700)]:
        acc.add(x[a:b])
    acc.add(x[:0])
    mean, cov = acc.mean_and_covariance()
    assert acc.n == 700
    assert np.allclose(mean, x.astype(np.float64).mean(0), rtol=0, atol=1e-6)
    assert np.allclose(cov, np.cov(x.astype(np.float64), rowvar=False), rtol=1e-4, atol=1e-5)
    for power in (0.0, 0.5):
        got, want = fit_projection_from_moments(acc, 5, power, 0.1), fit_projection(x, 5, 1, power, 0.1)
        assert got.dims == want.dims == 5 and np.allclose(got.mean, want.mean, atol=1e-3)
        sign = np.sign((got.components * want.components).sum(1))[:, None]
        assert np.allclose(got.components * sign, want.components, atol=1e-3), power
    with pytest.raises(InputError):
        fit_projection_from_moments(MomentAccumulator(24), 5)
    # fewer rows than dimensions: kept, and the fit is fit_projection's of them; one row more, streamed
    few = MomentAccumulator(24)
    for a, b in [(0, 7), (7, 23)]:
        few.add(x[a:b])
    assert np.array_equal(few.rows(), x[:23])
    got, want = fit_projection_from_moments(few, 5, 0.5, 0.1), fit_projection(x[:23], 5, 1, 0.5, 0.1)
    assert np.array_equal(got.components, want.components) and np.array_equal(got.mean, want.mean)
    few.add(x[23:24])
    assert few.rows() is None and few.n == 24
    streamed, exact = fit_projection_from_moments(few, 5, 0.5, 0.1), fit_projection(x[:24], 5, 1, 0.5, 0.1)
    sign = np.sign((streamed.components * exact.components).sum(1))[:, None]
    assert np.allclose(streamed.components * sign, exact.components, atol=1e-2)


def test_region_fit_set_is_every_region_vector_of_the_sampled_images(tiny_data):
    """A region model's projection is fitted on all R vectors of every sampled reference and
    training image (streamed): the moments equal those of the literal stack of
    ``embed_regions``, and the codebook sample is rows of it."""
    from groundret.data.dataset import load_dataset
    from groundret.models.checkpoint import load_model
    from groundret.models.dense_cnn import region_count
    from groundret.retrieval.embed import embed_regions
    from groundret.retrieval.methods.dml import region_scale
    from groundret.training.projection import _region_fit

    texture = load_dataset(tiny_data, ["wood"]).textures["wood"]
    loaded = load_model(DENSE)
    scale = region_scale(loaded, None)
    own = replace(loaded, model=loaded.model.for_texture("wood", DENSE))
    paths = [*texture.database.paths[:5], *texture.sequences[texture.train_sequences[0]].paths[:4]]
    got = _region_fit(texture, own, paths, 3, scale)
    rows = embed_regions(texture, paths, own, scale, 8).reshape(-1, loaded.model.embedding_dim).astype(np.float64)
    mean, cov = got["moments"].mean_and_covariance()
    assert got["moments"].n == len(rows) == 9 * region_count(scale)
    assert np.allclose(mean, rows.mean(0), atol=1e-5) and np.allclose(cov, np.cov(rows, rowvar=False), atol=1e-5)
    sample = got["sample"].astype(np.float32)
    assert len(sample) == len(rows)  # fewer rows than CODEBOOK_ROWS: all of them, in order
    assert np.allclose(sample, rows, atol=2e-3 * np.abs(rows).max())
    assert _region_fit(texture, own, [], 3, scale) == {} and _region_fit(texture, own, paths, 3, 0) == {}


def test_fp16_index_is_exact_over_its_float16_values():
    rng = np.random.default_rng(1)
    refs = rng.normal(size=(2000, 48)).astype(np.float32)
    queries = rng.normal(size=(70, 48)).astype(np.float32)
    dist, idx = build_index("brute-fp16", refs).search(queries, 10)
    r16 = refs.astype(np.float16).astype(np.float64)
    d = ((queries.astype(np.float64)[:, None] - r16[None]) ** 2).sum(2)
    truth = np.lexsort((np.broadcast_to(np.arange(len(refs)), d.shape), d), axis=1)[:, :10]
    assert np.array_equal(idx, truth)
    assert np.allclose(dist, np.sqrt(np.take_along_axis(d, truth, 1)))
    assert build_index("brute-fp16", refs).vectors.dtype == np.float16


def test_projected_checkpoint_dims_and_old_checkpoint_loads(projected):
    from groundret.models.checkpoint import load_model

    old = load_model(NETVLAD)
    assert old.projection is None  # a checkpoint without the block loads as before
    loaded = load_model(projected["f32"])
    for tex in TEX.split(","):
        proj = loaded.projection.for_texture(tex)
        assert 0 < proj.dims <= 256 and proj.input_dim == old.model.embedding_dim
        assert proj.penalty is not None and len(proj.penalty) == old.model.conf.variants
        assert proj.apply(np.zeros((3, proj.input_dim), np.float32)).shape == (3, proj.dims)
    assert loaded.projection.storage == "float32" and load_model(projected["f16"]).projection.storage == "float16"
    cnn = load_model(projected["cnn"])
    assert cnn.projection.scope == "shared" and cnn.projection.for_texture("anything").dims <= 32


def test_projection_preserves_retrieval(run_cli, tiny_data, tmp_path, projected):
    full = _retrieve(run_cli, tiny_data, tmp_path / "full.tsv", NETVLAD)
    proj = _retrieve(run_cli, tiny_data, tmp_path / "proj.tsv", projected["f32"])
    top1, shared = _agreement(full, proj)
    assert top1 >= 0.6 and shared >= 0.6, (top1, shared)


def test_float16_storage_against_float32(run_cli, tiny_data, tmp_path, projected):
    f32 = _retrieve(run_cli, tiny_data, tmp_path / "f32.tsv", projected["f32"])
    f16 = _retrieve(run_cli, tiny_data, tmp_path / "f16.tsv", projected["f16"])
    same = np.mean([[a[0] == b[0] for a, b in zip(f32[q], f16[q])] for q in f32])
    assert same >= 0.95, same
    d32 = np.array([[d for _, d in f32[q]] for q in f32])
    d16 = np.array([[d for _, d in f16[q]] for q in f32])
    assert np.allclose(np.sort(d32, 1), np.sort(d16, 1), rtol=5e-3, atol=1e-3)


def test_cnn_family_projection_retrieves(run_cli, tiny_data, tmp_path, projected, smallcnn_model):
    """An image CNN's 32-d projection ranks as its full embedding does: most of each query's
    top 5 in common, far more than a random top 5 shares with it (the floor of 5 of 16 references)."""
    full = _retrieve(run_cli, tiny_data, tmp_path / "cf.tsv", smallcnn_model)
    proj = _retrieve(run_cli, tiny_data, tmp_path / "cp.tsv", projected["cnn"])
    assert full.keys() == proj.keys() and all(len(v) == 5 for v in proj.values())
    rand = run_cli("groundret", "retrieve", tiny_data, "--method", "random", "--k", 5, "--textures", TEX,
                   "--out", tmp_path / "cr.tsv")
    assert rand.code == 0, rand.stderr
    from groundret.formats import read_retrievals

    _, shared = _agreement(full, proj)
    _, shared_random = _agreement(full, _ranked(read_retrievals(tmp_path / "cr.tsv")))
    assert shared >= 0.7 and shared >= shared_random + 0.3, (shared, shared_random)


def test_dense_cnn_projection_per_texture_keeps_each_ranking(run_cli, tiny_data, tmp_path, projected):
    """The cnn family has one network per texture, so one projection per texture. Plain PCA
    onto the span of the fit set, which holds every reference, keeps each query's whole-image
    ranking (its part outside the span adds the same to all its distances); float16 storage may
    swap near-ties."""
    from groundret.models.checkpoint import load_model

    loaded = load_model(projected["dense"])
    assert loaded.projection.scope == "texture" and loaded.projection.storage == "float16"
    assert set(loaded.projection.projections) == set(TEX.split(","))
    whole = ("--regions", "0")
    full = _retrieve(run_cli, tiny_data, tmp_path / "df.tsv", DENSE, extra=whole)
    proj = _retrieve(run_cli, tiny_data, tmp_path / "dp.tsv", projected["dense"], extra=whole)
    assert full.keys() == proj.keys()
    same = np.mean([[a[0] == b[0] for a, b in zip(full[q], proj[q])] for q in full])
    assert same >= 0.95, same


def test_dense_cnn_projection_is_fitted_on_the_region_vectors_too(run_cli, tiny_data, tmp_path, projected):
    """With region vectors (the shipped cnn model's default) every window vector is projected and
    searched, so the fit set holds the references' window vectors: the kept span is far wider
    than the whole-image fit set's, and the best-pair ranking stays close to the full one (a
    query's out-of-span part differs between its vectors, so it is not kept exactly). Fitted on
    whole-image embeddings only, the same projection keeps 42 directions on ``tiny`` and agrees
    on the first reference for 38 % of the queries, on 76 % of the top 5."""
    from groundret.models.checkpoint import load_model

    loaded = load_model(projected["dense"])
    assert loaded.model.conf.regions == 4
    assert all(loaded.projection.for_texture(t).dims > 200 for t in TEX.split(","))
    full = _retrieve(run_cli, tiny_data, tmp_path / "rf.tsv", DENSE)
    proj = _retrieve(run_cli, tiny_data, tmp_path / "rp.tsv", projected["dense"])
    top1, shared = _agreement(full, proj)
    assert top1 >= 0.75 and shared >= 0.9, (top1, shared)


def test_bad_input(run_cli, tiny_data, tmp_path, projected):
    out = tmp_path / "x.pt"
    res = run_cli("groundret", "project", NETVLAD, tiny_data, "--dims", "40000", "--out", out, "--textures", "concrete")
    res.assert_input_error("--dims must be in [1, 32768]")
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint\n")
    run_cli("groundret", "project", junk, tiny_data, "--out", out).assert_input_error(str(junk), "not a readable")
    run_cli("groundret", "project", projected["f32"], tiny_data, "--out", out).assert_input_error("already has a projection")
    run_cli("groundret", "project", DENSE, tiny_data, "--blocks", "2", "--out", out).assert_input_error("--blocks 2", "one block")
    assert not out.exists()


def test_broken_projection_block_is_one_line(run_cli, tiny_data, tmp_path, projected):
    import torch

    raw = torch.load(projected["f32"], weights_only=True)
    raw["projection"] = {k: v for k, v in raw["projection"].items() if not k.endswith("/components")}
    bad = tmp_path / "bad.pt"
    torch.save(raw, bad)
    res = run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", bad, "--k", 3,
                  "--textures", "concrete", "--out", tmp_path / "r.tsv")
    res.assert_input_error(str(bad), "projection is broken")
    assert not (tmp_path / "r.tsv").exists()


def test_product_quantiser_codes_and_reconstructions_against_a_literal_loop():
    """encode: each run's nearest centroid (ties: the lower index); decode: the centroids laid end
    to end; stored: the reconstruction, or the input where there is no codebook."""
    from groundret.models.compact import Projection

    rng = np.random.default_rng(3)
    m, k, sub = 4, 7, 3
    book = rng.normal(size=(m, k, sub)).astype(np.float32)
    book[2, 5] = book[2, 1]  # an exact tie: the lower index wins
    y = rng.normal(size=(50, m * sub)).astype(np.float32)
    y[0, 6:9] = book[2, 1]
    proj = Projection(np.zeros(m * sub, np.float32), np.eye(m * sub, dtype=np.float32), np.zeros(m * sub, np.int64), 1,
                      codebook=book)
    codes = proj.encode(y)
    assert codes.dtype == np.uint8 and codes.shape == (50, m)
    for i in range(len(y)):
        for j in range(m):
            d = [float(np.sum((y[i, j * sub:(j + 1) * sub] - book[j, c]) ** 2)) for c in range(k)]
            assert codes[i, j] == int(np.argmin(d))
    assert codes[0, 2] == 1
    rec = proj.decode(codes)
    for i in range(len(y)):
        assert np.array_equal(rec[i], np.concatenate([book[j, codes[i, j]] for j in range(m)]))
    assert np.array_equal(proj.stored(y), rec)
    assert proj.encode(np.zeros((0, m * sub), np.float32)).shape == (0, m)
    assert Projection(proj.mean, proj.components, proj.block_of, 1).stored(y) is y


def test_fitted_codebook_reconstructs_a_set_of_few_distinct_vectors_exactly():
    """faiss k-means per run: vectors drawn from 6 distinct ones come back exactly (K = min(256, N)
    centroids, more than the distinct values); --pq that does not divide d is a one-line error."""
    from groundret.errors import InputError
    from groundret.models.compact import Projection, fit_codebook

    rng = np.random.default_rng(0)
    y = np.repeat(rng.normal(size=(6, 8)).astype(np.float32), 20, axis=0)
    book = fit_codebook(y, 2)
    assert book.shape == (2, 120, 4)
    proj = Projection(np.zeros(8, np.float32), np.eye(8, dtype=np.float32), np.zeros(8, np.int64), 1, codebook=book)
    assert np.abs(proj.stored(y) - y).max() < 1e-5
    with pytest.raises(InputError, match="--pq 3 must divide"):
        fit_codebook(y, 3)


def test_pq_storage_retrieves_as_the_literal_best_pair_over_the_reconstructions(run_cli, tiny_data, tmp_path, projected):
    """``project --pq 32 --dims 128`` on the cnn family with region vectors: 32 one-byte codes a
    vector (a reference: 50 x 32 bytes); ``retrieve`` gives, for every query, the references and
    distances of the literal best-pair loop of its projected vectors against the references'
    reconstructions; the one-image retrieval (groundviz's live query) gives the same."""
    from groundret.data.dataset import load_dataset
    from groundret.models.checkpoint import load_model
    from groundret.retrieval.embed import embed_regions
    from groundret.retrieval.methods.registry import TextureRetriever

    loaded = load_model(projected["pq"])
    assert loaded.projection.storage == "pq"
    got = _retrieve(run_cli, tiny_data, tmp_path / "pq.tsv", projected["pq"], k=3)
    texture = load_dataset(tiny_data, ["wood"]).textures["wood"]
    own = replace(loaded, model=loaded.model.for_texture("wood"))
    proj = loaded.projection.for_texture("wood")
    assert proj.codebook.shape[0] == 32 and proj.codebook.shape[2] == 4 and proj.dims == 128
    refs = embed_regions(texture, texture.database.paths, own, 4, 64)
    ref_v = proj.stored(proj.apply(refs.reshape(-1, refs.shape[-1]))).astype(np.float64).reshape(len(refs), refs.shape[1], -1)
    seq = texture.sequences[texture.test_sequences[0]]
    queries = embed_regions(texture, seq.paths, own, 4, 64)
    names = list(texture.database.paths)
    single = TextureRetriever(texture, "dml", {"model": str(projected["pq"]), "map_whitening": 0})
    for q, path in enumerate(seq.paths):
        qv = proj.apply(queries[q]).astype(np.float64)
        best = [min(float(np.linalg.norm(a - b)) for a in qv for b in ref_v[r]) for r in range(len(refs))]
        want = sorted(range(len(refs)), key=lambda r: (best[r], r))[:3]
        row = got[("wood", seq.name, path)]
        assert [names.index(r) for r, _ in row] == want
        assert np.allclose([d for _, d in row], [best[r] for r in want], atol=1e-5)
        _, idx = single.retrieve(texture.load_image(path), 3)
        assert list(idx) == want


def test_pq_bad_input(run_cli, tiny_data, tmp_path):
    out = tmp_path / "x.pt"
    run_cli("groundret", "project", DENSE, tiny_data, "--dims", "128", "--pq", "3", "--out", out,
            "--textures", "wood").assert_input_error("--pq 3 must divide --dims 128")
    run_cli("groundret", "project", DENSE, tiny_data, "--dims", "128", "--pq", "32", "--float16", "--out", out,
            "--textures", "wood").assert_input_error("cannot go with --float16")
    assert not out.exists()


def test_validation_counts_only_queries_that_overlap_a_sampled_reference():
    """On a big map the fit's references are a sample: a held-out query overlapping none of them
    is neither a failure nor in R_0's denominator; with none such, R_0 is None, not 0."""
    from scipy import sparse

    from groundret.training.projection import _val_recall

    refs = np.eye(4, dtype=np.float32)
    queries = refs[[0, 1, 2]] + 0.01
    overlap = sparse.csr_matrix(np.array([[0.5, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0.3]]))
    got = _val_recall(queries, [refs], np.zeros(1, np.float32), overlap, 1)
    # query 0 finds its reference, query 2 (nearest to reference 2) misses reference 3, query 1 overlaps none
    assert got == {"R0": 0.5, "R20": 0.5, "failures": 1, "queries": 2, "k": 1}
    none = _val_recall(queries[1:2], [refs], np.zeros(1, np.float32), overlap[1:2], 1)
    assert none["R0"] is None and none["queries"] == 0 and none["failures"] == 0
