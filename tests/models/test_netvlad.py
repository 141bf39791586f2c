"""The NetVLAD DML model over SIFT: the head against a literal loop, training, checkpoints, the dml method."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest


def literal_netvlad(x, mask, centroids, projection, alpha, scale):
    """One image at a time, one descriptor and one cluster at a time (the definition)."""
    k, d = centroids.shape
    out = []
    for b in range(len(x)):
        v = np.zeros((k, d))
        for n in range(x.shape[1]):
            if not mask[b, n]:
                continue
            y = x[b, n] @ projection
            y = y / max(np.linalg.norm(y), 1e-12)
            logits = [-alpha * sum((y[t] - centroids[j, t]) ** 2 for t in range(d)) for j in range(k)]
            top = max(logits)
            weights = [math.exp(lg - top) for lg in logits]
            total = sum(weights)
            for j in range(k):
                v[j] += weights[j] / total * (y - centroids[j])
        for j in range(k):
            norm = np.linalg.norm(v[j])
            if norm > 1e-12:
                v[j] /= norm
        flat = v.ravel()
        flat = np.sign(flat) * np.sqrt(np.abs(flat))
        norm = np.linalg.norm(flat)
        out.append(scale * flat / norm if norm > 0 else flat)
    return np.array(out)


def test_head_matches_literal_loop_and_ignores_padding():
    import torch

    from groundret.models.netvlad_head import DESCRIPTOR_DIM, NetVladHead

    rng = np.random.default_rng(0)
    head = NetVladHead(3, alpha=5.0).double()
    with torch.no_grad():
        head.centroids.copy_(torch.from_numpy(rng.normal(size=(3, DESCRIPTOR_DIM)) * 0.1))
        head.projection.copy_(torch.eye(DESCRIPTOR_DIM) + torch.from_numpy(rng.normal(size=(DESCRIPTOR_DIM,) * 2) * 0.05))
        head.log_scale.fill_(math.log(0.7))
    x = np.abs(rng.normal(size=(2, 6, DESCRIPTOR_DIM)))
    mask = np.array([[1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1]], bool)
    got = head(torch.from_numpy(x), torch.from_numpy(mask)).detach().numpy()
    want = literal_netvlad(x, mask, head.centroids.detach().numpy(), head.projection.detach().numpy(), 5.0, 0.7)
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9)
    assert np.linalg.norm(got, axis=1) == pytest.approx([0.7, 0.7])
    # padding rows (whatever they hold) change nothing
    x2 = x.copy()
    x2[0, 4:] = 123.0
    np.testing.assert_allclose(head(torch.from_numpy(x2), torch.from_numpy(mask)).detach().numpy(), got, rtol=1e-12)
    # an image without keypoints embeds to the zero vector, not NaN
    empty = head(torch.zeros(1, 4, DESCRIPTOR_DIM, dtype=torch.float64), torch.zeros(1, 4, dtype=torch.bool))
    assert torch.all(empty == 0)


def test_root_sift_and_padded_descriptors():
    from groundret.models.local_features import FeatureSet
    from groundret.models.netvlad import padded_descriptors, root_sift

    rng = np.random.default_rng(1)
    d = rng.integers(0, 200, (7, 128)).astype(np.float32)
    r = root_sift(d)
    assert np.linalg.norm(r, axis=1) == pytest.approx(np.ones(7), rel=1e-5)
    assert np.all(root_sift(np.zeros((1, 128))) == 0)
    fs = FeatureSet(np.zeros((7, 4), np.float32), d, np.array([0, 5, 5, 7]))
    x, mask = padded_descriptors(fs, 3)
    assert x.shape == (3, 3, 128) and mask.tolist() == [[1, 1, 1], [0, 0, 0], [1, 1, 0]]
    np.testing.assert_allclose(x[2, :2], r[5:7])
    assert np.all(x[1] == 0) and np.all(x[2, 2] == 0)


@pytest.fixture(scope="module")
def netvlad_ckpt(tiny_data, tmp_path_factory) -> tuple[Path, dict]:
    from groundret.models import netvlad
    from groundret.training import netvlad as netvlad_training

    out = tmp_path_factory.mktemp("netvlad") / "nv.pt"
    card = out.with_suffix(".json")
    conf = netvlad.conf_with(clusters=8, steps=25, batch_size=8, references=8, keypoints=300, descriptors=200)
    netvlad_training.main(conf, tiny_data, out, ["concrete", "wood"], threads=1, card=card)
    import json

    return out, json.loads(card.read_text())


def test_training_lowers_the_overlap_loss_and_is_reproducible(tiny_data, netvlad_ckpt, tmp_path):
    import torch

    from groundret.models import netvlad
    from groundret.training import netvlad as netvlad_training
    from groundret.data.dataset import load_dataset
    from groundret.models.checkpoint import load_model, read_checkpoint

    path, card = netvlad_ckpt
    assert set(card["validation"]) == {"concrete", "wood"} and card["config"]["backbone"] == "sift_netvlad"
    hist = read_checkpoint(path)["history"]
    for name in ("concrete", "wood"):
        losses = hist[name]["loss"]
        assert len(losses) == 25
        assert np.mean(losses[-5:]) < np.mean(losses[:5]), (name, losses)
    # same seed, same data: the same weights
    again = tmp_path / "again.pt"
    conf = netvlad.conf_with(clusters=8, steps=25, batch_size=8, references=8, keypoints=300, descriptors=200)
    netvlad_training.main(conf, tiny_data, again, ["concrete", "wood"], threads=1)
    a, b = read_checkpoint(path)["model"], read_checkpoint(again)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    loaded = load_model(path)
    assert loaded.on_local_features and loaded.model.embedding_dim == 8 * 128
    tex = load_dataset(tiny_data, ["concrete"]).textures["concrete"]
    emb = netvlad.embed_paths(tex, tex.database.paths[:3], loaded.model)
    assert emb.shape == (3, 1024) and np.isfinite(emb).all()
    assert netvlad.embed_paths(tex, [], loaded.model).shape == (0, 1024)


def test_dml_method_with_a_netvlad_model_retrieves_overlapping_references(tiny_data, netvlad_ckpt, tmp_path, run_cli):
    from groundret.evaluation.evaluate import main as evaluate

    path, _ = netvlad_ckpt
    out = tmp_path / "nv.tsv"
    res = run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", path, "--textures", "concrete,wood",
                  "--k", "4", "--out", out)
    assert res.code == 0, res.stderr
    import json

    report = evaluate({"plots": False}, tiny_data, tmp_path / "ev", [out]) / "report.json"
    mean = json.loads(report.read_text())["mean"]["recall"]["0"]
    assert mean > 0.6, mean  # random retrieval gets about 4 of 16 references: ~0.3
    # a texture the model has no head for: one line, exit 2, no output
    bad = tmp_path / "bad.tsv"
    res = run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", path, "--textures", "tiles",
                  "--k", "4", "--out", bad)
    res.assert_input_error("no head for texture 'tiles'", "concrete, wood")
    assert not bad.exists()


def test_train_cli_refuses_settings_of_the_other_family(tiny_data, tmp_path, run_cli):
    out = tmp_path / "x.pt"

    def train(backbone, *extra):
        return run_cli("groundret", "train", tiny_data, "--backbone", backbone, "--out", out, *extra)

    for backbone, setting in (("sift_netvlad", "photometric=false"), ("sift_netvlad", "input_size=32x24"),
                              ("smallcnn", "clusters=8"), ("sift_netvlad", "warmup=0.3"), ("smallcnn", "warmup=0.3"),
                              ("sift_netvlad", "local_norm=0.1"), ("sift_netvlad", "attention=2"),
                              ("sift_netvlad", "regions=2"), ("sift_netvlad", "c4=false")):
        train(backbone, "--set", setting).assert_input_error(f"--set {setting.split('=')[0]}",
                                                             f"not a setting of --backbone {backbone}")
    train("sift_netvlad", "--set", "reference_blur=x").assert_input_error("--set reference_blur=x")
    train("sift_netvlad", "--set", "reference_blur=-1").assert_input_error("blur sigmas must be positive")
    train("sift_netvlad", "--set", "clusters=0").assert_input_error("clusters", "positive")
    train("cnn", "--set", "warmup=1.5").assert_input_error("warm-up must be in [0, 1]")
    train("cnn", "--set", "local_norm=-1").assert_input_error("local norm must not be negative")
    train("cnn", "--set", "attention=-1").assert_input_error("attention must not be negative")
    train("cnn", "--set", "regions=-1").assert_input_error("regions must not be negative")
    train("cnn", "--set", "dim=0").assert_input_error("cnn dim must be positive")
    train("cnn", "--set", "c4=maybe").assert_input_error("--set c4=maybe", "true or false")
    train("cnn", "--set", "clusters").assert_input_error("expected NAME=VALUE")
    train("sift_netvlad", "--curve", tmp_path / "c.png").assert_input_error("--curve", "sift_netvlad")
    train("resnet18", "--per-floor").assert_input_error("--per-floor", "applies only to --backbone cnn")
    train("vgg", "--steps", "1").assert_input_error("--backbone", "vgg")
    assert not out.exists()


def test_train_show_settings_merges_defaults_preset_and_set(run_cli):
    from groundret.models.dense_cnn import DenseConf
    from groundret.training.train import PRESETS

    def shown(*extra):
        res = run_cli("groundret", "train", "--show-settings", *extra)
        assert res.code == 0, res.stderr
        return dict(line.split("=", 1) for line in res.stdout.splitlines())

    assert shown()["steps"] == str(DenseConf().steps) and shown()["clusters"] == str(DenseConf().clusters)
    assert shown("--preset", "quick")["steps"] == str(PRESETS["quick"]["cnn"]["steps"])
    given = shown("--preset", "quick", "--set", "steps=7", "--set", "val_every=3")
    assert given["steps"] == "7" and given["val_every"] == given["warmup_val_every"] == "3"  # the InfoNCE phase's too
    assert shown("--backbone", "sift_netvlad", "--set", "reference_blur=none")["reference_blur"] == "()"


def test_cnn_kernels_and_descriptor_size_reach_the_checkpoint(tiny_data, tmp_path, run_cli):
    """``--set c4=false dim=8 clusters=4 attention=0 regions=0``: the checkpoint
    holds that trunk, a 4 x 8 embedding, unweighted aggregation and whole-image retrieval; the
    default is the C4 trunk, weighted, with region vectors."""
    from groundret.models.checkpoint import load_model
    from groundret.models.dense_cnn import DenseConf

    for extra, c4, dim in ((["--set", "c4=false", "--set", "dim=8", "--set", "attention=0", "--set", "regions=0"], False, 8),
                           ([], True, 32)):
        out = tmp_path / f"k{int(c4)}.pt"
        res = run_cli("groundret", "train", tiny_data, "--backbone", "cnn", "--textures", "wood", "--steps", "2", "--set", "clusters=4",
                      "--set", "input_size=32x24", "--threads", "1", "--out", out, *extra)
        assert res.code == 0, res.stderr
        model = load_model(out).model
        assert model.conf.c4 is c4 and model.conf.dim == dim and model.embedding_dim == 4 * dim
        assert model.conf.attention == (DenseConf().attention if c4 else 0.0)
        assert model.conf.regions == (DenseConf().regions if c4 else 0)
        assert model.for_texture("wood").attention == model.conf.attention
        trunk = model.for_texture("wood").trunk
        assert any(type(m).__name__ == "C4GroupConv2d" for m in trunk.modules()) is c4


def test_augmented_search_equals_the_literal_min_over_variants():
    from groundret.nn.index import build_index
    from groundret.ranking import first_distinct
    from groundret.models.netvlad import augmented_references, query_vectors, rank_with_penalties, squared_distances

    rng = np.random.default_rng(4)
    variants = [rng.normal(size=(9, 5)).astype(np.float32) for _ in range(3)]
    penalty = np.array([0.0, 0.7, 0.2], np.float32)
    queries = rng.normal(size=(6, 5)).astype(np.float32)
    refs, owner = augmented_references(variants, penalty)
    assert refs.shape == (27, 6) and owner.tolist() == list(range(9)) * 3
    dist, idx = build_index("brute", refs).search(query_vectors(queries), 12)
    got_i, got_d = first_distinct(owner, idx, dist, 4)
    for q in range(6):
        best = [min(float(np.sum((queries[q] - variants[v][r]) ** 2)) + float(penalty[v]) for v in range(3)) for r in range(9)]
        order = sorted(range(9), key=lambda r: best[r])[:4]
        assert got_i[q].tolist() == order
        np.testing.assert_allclose(got_d[q], np.sqrt([best[r] for r in order]), rtol=1e-5)
    sq = [squared_distances(queries, v) for v in variants]
    assert rank_with_penalties(sq, penalty, 4).tolist() == got_i.tolist()
    empty_refs, empty_owner = augmented_references([np.zeros((0, 5), np.float32)] * 2, np.zeros(2))
    assert empty_refs.shape == (0, 6) and empty_owner.shape == (0,)
    with pytest.raises(ValueError):
        first_distinct(owner, idx[:, :3], dist[:, :3], 4)


def test_variant_penalties_are_fitted_and_used_by_the_dml_method(tiny_data, netvlad_ckpt):
    from groundret.data.dataset import load_dataset
    from groundret.models.checkpoint import load_model
    from groundret.retrieval.embed import embed_texture
    from groundret.retrieval.methods import dml
    from groundret.models.netvlad import rank_with_penalties, squared_distances

    path, card = netvlad_ckpt
    fit = card["validation"]["concrete"]["variant_fit"]
    assert len(fit["penalties"]) == 2 and min(fit["penalties"]) == 0.0
    # the fitted penalties are never worse on the training images than the sharp references alone
    assert (-fit["with_variants"]["failures"], fit["with_variants"]["R0"]) >= (-fit["sharp_only"]["failures"], fit["sharp_only"]["R0"])
    loaded = load_model(path)
    tex = load_dataset(tiny_data, ["concrete"]).textures["concrete"]
    seq = tex.sequences["test"]
    found = dml.retrieve_texture(tex, [seq], 4, dml.Options(model=path, index="brute", batch_size=8))
    penalty = loaded.model.head("concrete").variant_penalty.numpy()
    queries = embed_texture(tex, seq.paths, loaded)
    sq = [squared_distances(queries, embed_texture(tex, tex.database.paths, loaded)),
          squared_distances(queries, embed_texture(tex, tex.database.paths, loaded, blur_sigma=loaded.model.conf.reference_blur[0]))]
    assert found["test"][1].tolist() == rank_with_penalties(sq, penalty, 4).tolist()


def test_head_over_other_descriptor_sizes_matches_the_literal_loop():
    """The head the cnn family reuses: the same NetVLAD over dim-dimensional descriptors."""
    import torch

    from groundret.models.netvlad import NetVladHead

    rng = np.random.default_rng(1)
    head = NetVladHead(4, alpha=3.0, dim=8).double()
    assert head.embedding_dim == 32
    with torch.no_grad():
        head.centroids.copy_(torch.from_numpy(rng.normal(size=(4, 8)) * 0.3))
        head.log_scale.fill_(math.log(1.3))
    x = rng.normal(size=(3, 5, 8))
    mask = np.ones((3, 5), bool)
    got = head(torch.from_numpy(x), torch.from_numpy(mask)).detach().numpy()
    want = literal_netvlad(x, mask, head.centroids.detach().numpy(), np.eye(8), 3.0, 1.3)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-8)
