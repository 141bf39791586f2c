"""Map whitening (``groundret.retrieval.whitening``): the transform against a literal per-vector
loop, what it is for (a nuisance direction that hides the place), and ``retrieve`` end to end
against the literal best pair over literally whitened region vectors."""
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DENSE = ROOT / "assets" / "models" / "dml_cnn_demo.pt"


def _literal_whitening(fit: np.ndarray, dims: int, power: float, shrinkage: float):
    """(n, D) fit rows -> a function whitening one (D,) vector: the covariance's eigenvectors by
    a plain eigendecomposition, scaled as ``compact``'s docstring says, then unit length."""
    fit = np.asarray(fit, np.float64)
    mean = fit.mean(axis=0)
    centred = fit - mean
    if fit.shape[1] <= len(fit):
        lam, vec = np.linalg.eigh(centred.T @ centred / (len(fit) - 1))
    else:  # more numbers than rows: the same eigenvectors from the (n, n) Gram matrix
        lam, u = np.linalg.eigh(centred @ centred.T / (len(fit) - 1))
        vec = centred.T @ u / np.sqrt(np.maximum(lam, 1e-300) * (len(fit) - 1))
    order = np.argsort(lam)[::-1]
    lam, vec = lam[order], vec[:, order]
    keep = [j for j in range(len(lam)) if lam[j] > lam[0] * 1e-9][:dims]
    lam_k = lam[keep]
    scale = ((lam_k + shrinkage * lam_k.mean()) / lam_k.mean()) ** (-power / 2)
    scale *= np.sqrt(lam_k.sum() / (scale * scale * lam_k).sum())

    def whiten(x: np.ndarray) -> np.ndarray:
        y = np.zeros(min(dims, len(x)))
        for i, j in enumerate(keep):
            y[i] = np.dot(x - mean, vec[:, j]) * scale[i]
        return y / np.linalg.norm(y)

    return whiten


def test_map_whitening_is_the_literal_centre_rotate_scale_normalise():
    from groundret.retrieval.whitening import FIT_ROWS, POWER, SHRINKAGE, MapWhitening, fit_map_whitening, fit_paths

    rng = np.random.default_rng(3)
    n, regions, dim = 70, 5, 12
    rows = (rng.normal(size=(n, regions, dim)) * np.linspace(3.0, 0.1, dim)).astype(np.float32)
    white = fit_map_whitening(rows, 8)
    assert white.dims == 8 and white.input_dim == dim
    literal = _literal_whitening(rows.reshape(-1, dim), 8, POWER, SHRINKAGE)
    queries = rng.normal(size=(4, regions, dim)).astype(np.float32)
    got = white.apply(queries)
    assert got.shape == (4, regions, 8) and got.dtype == np.float32
    for q in range(4):
        for r in range(regions):
            assert np.allclose(np.abs(got[q, r]), np.abs(literal(queries[q, r])), atol=1e-4)  # an eigenvector's sign is free
    # the whitened fit rows are decorrelated and their spread flattened (before: 3.0 / 0.1 in std)
    y = white.projection.apply(rows.reshape(-1, dim))
    cov = np.cov(y.T)
    assert np.abs(cov - np.diag(np.diag(cov))).max() < 1e-3 * np.diag(cov).max()
    assert np.diag(cov).max() / np.diag(cov).min() < (3.0 / 0.1) ** 2 / 20
    # an image's values are the same to the bit in any batch (the whole map, a write batch, one query)
    many = rng.normal(size=(37, regions, dim)).astype(np.float32)
    assert np.array_equal(white.apply(many), np.concatenate([white.apply(many[i:i + 5]) for i in range(0, 37, 5)]))
    # kept and read back whole, and named by its values; empty in, empty out; no rows or dims 0: none
    again = MapWhitening.from_arrays(white.arrays())
    assert np.array_equal(again.apply(queries), got) and again.digest == white.digest
    assert fit_map_whitening(rows[:60], 8).digest != white.digest
    assert white.apply(np.zeros((0, regions, dim), np.float32)).shape == (0, regions, 8)
    assert fit_map_whitening(rows[:0], 8) is None and fit_map_whitening(rows, 0) is None
    one = fit_map_whitening(rows[:1, :1], 8)  # one row: every vector to zeros (one reference: any order is the order)
    assert one.dims == 8 and np.array_equal(one.apply(queries), np.zeros((4, regions, 8), np.float32))
    # past the fit's rank, zeros: every map of a model gets as many outputs
    low = np.repeat(rows[:, :, :3], 4, axis=2)  # rank 3 in 12 numbers
    padded = fit_map_whitening(low, 8)
    assert padded.dims == 8 and np.allclose(padded.apply(low[:2])[..., 3:], 0.0, atol=1e-5)
    # the fit reads whole references, evenly spaced, at most FIT_ROWS rows; all of a small map
    paths = [f"{i:06d}.png" for i in range(1000)]
    picked = fit_paths(paths, 50)
    assert len(picked) == FIT_ROWS // 50 and picked[0] == paths[0] and picked[-1] == paths[-1]
    assert picked == sorted(set(picked)) and fit_paths(paths[:30], 50) == paths[:30] and fit_paths([], 50) == []


def test_map_whitening_finds_the_place_that_a_strong_nuisance_hides(monkeypatch):
    """Flat vectors: a place code in 63 weak directions plus a strong nuisance (the light of the
    day, say) along one more, drawn afresh for the query. Plain L2 ranks by the nuisance; the
    map's whitening, fitted on the references alone, ranks by the place."""
    from groundret.nn.best_pair import best_pair_search
    from groundret.retrieval.whitening import fit_map_whitening

    rng = np.random.default_rng(0)
    n, dim = 400, 64
    place = rng.normal(scale=0.1, size=(n, dim))
    place[:, 0] = 0.0
    refs = place.copy()
    refs[:, 0] = rng.normal(scale=0.7, size=n)
    queries = place + rng.normal(scale=0.02, size=(n, dim))
    queries[:, 0] = rng.normal(scale=0.7, size=n)
    refs, queries = refs[:, None].astype(np.float32), queries[:, None].astype(np.float32)
    raw_top = best_pair_search(refs, queries, 1)[0][:, 0]
    white = fit_map_whitening(refs, 1024)
    white_top = best_pair_search(white.apply(refs), white.apply(queries), 1)[0][:, 0]
    raw_hits, white_hits = np.mean(raw_top == np.arange(n)), np.mean(white_top == np.arange(n))
    assert raw_hits < 0.75 and white_hits > 0.95, (raw_hits, white_hits)  # measured: 0.64 and 0.98


@pytest.mark.slow
def test_retrieve_searches_the_literally_whitened_region_vectors(run_cli, tiny_data, tmp_path):
    """``groundret retrieve --method dml`` (map whitening on, its default) ranks every query's
    references as the literal best pair over region vectors whitened by a literal
    eigendecomposition of the map's own reference vectors; the sidecar records it, the viewer's
    one-image retrieval reads it back, and --map-whitening 0 is the model's vectors as they are."""
    import torch

    from groundret.data.dataset import load_dataset
    from groundret.data.images import texture_images
    from groundret.formats import read_retrievals
    from groundret.models.checkpoint import load_model
    from groundret.retrieval.methods import dml
    from groundret.retrieval.whitening import DIMS, POWER, SHRINKAGE

    out = tmp_path / "white.tsv"
    assert run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", DENSE, "--textures", "wood",
                   "--k", "3", "--out", out).code == 0
    meta = json.loads(Path(str(out) + ".json").read_text())
    assert meta["map_whitening"] == DIMS and dml.options_from_meta(meta).map_whitening == DIMS
    assert dml.options_from_meta({"model": str(DENSE)}).map_whitening == 0  # a file from before the option
    texture = load_dataset(tiny_data, ["wood"]).textures["wood"]
    loaded = load_model(DENSE)
    net = loaded.model.for_texture("wood")
    store = texture_images(texture, loaded.input_size)
    scale = dml.region_scale(loaded, None)

    def regional(paths):
        px = torch.from_numpy(store.pixels[store.rows(paths)]).unsqueeze(1).float() / 255.0
        with torch.no_grad():
            return net.region_embeddings(px, scale).numpy().astype(np.float64)

    refs = regional(texture.database.paths)
    whiten = _literal_whitening(refs.reshape(-1, refs.shape[-1]), DIMS, POWER, SHRINKAGE)
    white_refs = np.array([[whiten(v) for v in ref] for ref in refs])
    seq = texture.sequences[texture.test_sequences[0]]
    names = list(texture.database.paths)
    block = read_retrievals(out).blocks[("wood", seq.name)]
    for path, query in zip(seq.paths, regional(seq.paths)):
        wq = np.array([whiten(v) for v in query])
        best = np.array([np.min(np.linalg.norm(wq[:, None] - ref[None], axis=2)) for ref in white_refs])
        got = [names.index(r) for r in block[path].references]
        assert np.allclose(best[got], np.sort(best)[:3], atol=1e-4)  # the literal top 3 (ties either way)
    plain = tmp_path / "plain.tsv"
    assert run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", DENSE, "--textures", "wood",
                   "--k", "3", "--map-whitening", "0", "--out", plain).code == 0
    assert json.loads(Path(str(plain) + ".json").read_text())["map_whitening"] == 0
    unwhite = read_retrievals(plain).blocks[("wood", seq.name)]
    assert any(unwhite[p].references != block[p].references for p in seq.paths)
    run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", DENSE, "--map-whitening", "-1",
            "--textures", "wood", "--out", tmp_path / "bad.tsv").assert_input_error("--map-whitening must not be negative")
    assert not (tmp_path / "bad.tsv").exists()
