"""Embeddings: cached by checkpoint digest + texture + preprocessing; checkpoints; the dml method."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from groundret.errors import InputError


@pytest.fixture(scope="module")
def tiny_ckpts(tiny_data, tmp_path_factory) -> tuple[Path, Path]:
    """Two checkpoints of the tiny preset, of two seeds (training keeps its best validated
    step, which can be the start: two step counts of one seed may keep the same weights)."""
    from groundret.training.cnn import main

    root = tmp_path_factory.mktemp("ckpt")
    conf = {"input_size": [32, 24], "batch_size": 8, "val_every": 100, "threads": 1, "textures": ["concrete", "wood"]}
    a, b = root / "a.pt", root / "b.pt"
    main({**conf, "steps": 2, "seed": 0}, tiny_data, a)
    main({**conf, "steps": 2, "seed": 1}, tiny_data, b)
    return a, b


def test_embed_texture_is_cached_and_never_stale(tiny_data, tiny_ckpts, tmp_path):
    from groundret.cache import cache_root
    from groundret.data.dataset import load_dataset
    from groundret.data.images import texture_images
    from groundret.models.checkpoint import load_model
    from groundret.retrieval.embed import embed_pixels, embed_texture

    tex = load_dataset(tiny_data, ["concrete"])["concrete"]
    a, b = tiny_ckpts
    paths = list(tex.database.paths)
    ea = embed_texture(tex, paths, a)
    assert ea.shape == (len(paths), 128) and ea.dtype == np.float32
    loaded = load_model(a)
    store = texture_images(tex, loaded.input_size)
    assert np.allclose(ea, embed_pixels(loaded.model, store.pixels[store.rows(paths)]), atol=1e-6)
    n_files = len(list((cache_root() / "embeddings").glob("*.npz")))
    assert np.array_equal(embed_texture(tex, paths, a), ea)
    assert len(list((cache_root() / "embeddings").glob("*.npz"))) == n_files  # served from the cache
    eb = embed_texture(tex, paths, b)
    assert not np.allclose(ea, eb)  # another model: new embeddings
    # The same file content under another name shares the cache; changed content does not.
    copy = tmp_path / "copy.pt"
    shutil.copy(a, copy)
    assert np.array_equal(embed_texture(tex, paths, copy), ea)
    shutil.copy(b, copy)
    assert np.array_equal(embed_texture(tex, paths, copy), eb)
    assert embed_texture(tex, [], a).shape == (0, 128)
    seq = tex.sequences[tex.test_sequences[0]]
    assert np.allclose(embed_texture(tex, paths[:3], a), ea[:3], atol=1e-6)  # batch composition: float rounding only
    assert embed_texture(tex, seq.paths, a).shape == (len(seq), 128)


def test_bad_checkpoints_are_one_line_input_errors(tmp_path, tiny_ckpts):
    import torch

    from groundret.models.checkpoint import load_model

    with pytest.raises(InputError, match="not found"):
        load_model(tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_text("hello")
    with pytest.raises(InputError, match="not a readable"):
        load_model(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weight": torch.zeros(2)}, foreign)
    with pytest.raises(InputError, match="not a groundret DML checkpoint"):
        load_model(foreign)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(tiny_ckpts[0].read_bytes()[:5000])
    with pytest.raises(InputError) as info:
        load_model(cut)
    assert "\n" not in str(info.value)


def test_retrieve_method_dml_writes_retrievals_and_indexes_agree(tiny_data, tiny_ckpts, tmp_path):
    from groundret.cli import VERBS, run_verbs

    outs = {}
    for kind in ("brute", "kdtree", "faiss"):
        out = tmp_path / f"{kind}.tsv"
        code = run_verbs("groundret", VERBS, "", ["retrieve", str(tiny_data), "--method", "dml", "--model", str(tiny_ckpts[1]),
                                                   "--index", kind, "--k", "5", "--textures", "concrete,wood", "--out", str(out)])
        assert code == 0
        outs[kind] = out.read_text().splitlines()
    assert outs["brute"][0].split("\t") == ["texture", "sequence", "query", "rank", "reference", "distance"]
    assert len(outs["brute"]) > 10
    assert outs["brute"] == outs["kdtree"] == outs["faiss"]
    # Without the map's whitening: each query's k nearest references by the literal distance of
    # the embeddings, nearest first (what all back ends could share a bug in).
    from groundret.data.dataset import load_dataset
    from groundret.formats import read_retrievals
    from groundret.retrieval.embed import embed_texture

    out = tmp_path / "plain.tsv"
    assert run_verbs("groundret", VERBS, "", ["retrieve", str(tiny_data), "--method", "dml", "--model", str(tiny_ckpts[1]),
                                             "--map-whitening", "0", "--k", "5", "--textures", "wood", "--out", str(out)]) == 0
    tex = load_dataset(tiny_data, ["wood"])["wood"]
    refs = embed_texture(tex, list(tex.database.paths), tiny_ckpts[1])
    got = read_retrievals(out).blocks
    for name in tex.test_sequences:
        seq = tex.sequences[name]
        queries = embed_texture(tex, list(seq.paths), tiny_ckpts[1])
        for qi, q in enumerate(seq.paths):
            d = np.sqrt(((refs.astype(np.float64) - queries[qi]) ** 2).sum(1))
            order = np.argsort(d, kind="stable")[:5]
            row = got[("wood", name)][q]
            assert list(row.references) == [tex.database.paths[j] for j in order], q
            assert np.allclose(row.distances, d[order], rtol=1e-4, atol=1e-5), (row.distances, d[order])


def test_default_model_location_and_missing_default(monkeypatch, tiny_data, tmp_path, capsys):
    import groundret.retrieval.methods.dml as dml
    from groundret.cli import VERBS, run_verbs

    assert dml.default_model() == Path(dml.__file__).resolve().parents[3] / "assets" / "models" / "dml_general_compact.pt"
    monkeypatch.setattr(dml, "default_model", lambda: tmp_path / "absent.pt")
    out = tmp_path / "r.tsv"
    assert run_verbs("groundret", VERBS, "", ["retrieve", str(tiny_data), "--method", "dml", "--out", str(out)]) == 2
    assert "absent.pt" in capsys.readouterr().err
    assert not out.exists()


def test_throughput_report_measures_both_paths():
    from benchmarks.bench_embed import throughput_report

    rep = throughput_report(batch_size=8, input_size=(32, 24), repeats=1, threads=1)
    for key in ("forward_s", "embed_s", "forward_backward_s", "train_step_s"):
        assert rep[key] > 0
    assert rep["embed_ratio"] == pytest.approx(rep["embed_s"] / rep["forward_s"])


def test_the_imagenet_method_answers_to_the_spec_name_cnn(run_cli, tiny_data, tmp_path):
    """``--method cnn`` (SPEC section 3) is the ImageNet-features baseline under its new name: the same
    retrievals, recorded as ``imagenet``."""
    from groundret.formats import read_retrievals

    tables = {}
    for name in ("cnn", "imagenet"):
        out = tmp_path / f"{name}.tsv"
        res = run_cli("groundret", "retrieve", tiny_data, "--method", name, "--imagenet-backbone", "smallcnn", "--k", "3",
                      "--textures", "wood", "--out", out)
        assert res.code == 0, res.stderr
        tables[name] = read_retrievals(out)
    rows = {n: {(t, s, q): (r.references, r.distances.tolist()) for (t, s), b in tab.blocks.items() for q, r in b.items()}
            for n, tab in tables.items()}
    assert rows["cnn"] == rows["imagenet"] and rows["cnn"]
    assert tables["cnn"].method == tables["imagenet"].method == "imagenet"
