"""Backbone registry, gray input, embedding head, local ImageNet weights."""
from __future__ import annotations

import pytest

from groundret.errors import InputError
from groundret.models.backbones import BACKBONES, build_model, default_input_size, parse_size


@pytest.mark.parametrize("name", ["smallcnn", "resnet18"])
def test_forward_shapes_on_gray_input(name):
    import torch

    model = build_model(name, embedding_dim=24).eval()
    x = torch.rand(3, 1, 64, 48)
    with torch.no_grad():
        e, f = model(x), model.features(x)
    assert e.shape == (3, 24) and f.shape == (3, BACKBONES[name].features)
    with pytest.raises(ValueError, match="gray"):
        model(torch.rand(2, 3, 64, 48))


def test_small_model_fits_the_size_limit():
    n_params = sum(p.numel() for p in build_model("smallcnn").parameters())
    assert 4 * n_params < 25e6  # the shipped checkpoint limit (float32)


def test_registry_defaults_follow_the_paper():
    for name in ("resnet18", "resnet50", "densenet161"):
        assert BACKBONES[name].embedding_dim == 1000
    assert BACKBONES["resnet50"].features == 2048 and BACKBONES["densenet161"].features == 2208
    with pytest.raises(InputError, match="unknown backbone"):
        build_model("vgg7", 10)


@pytest.mark.slow
def test_big_backbones_build_and_run():
    import torch

    for name in ("resnet50", "densenet161"):
        model = build_model(name).eval()
        with torch.no_grad():
            assert model(torch.rand(1, 1, 64, 64)).shape == (1, 1000)


def test_imagenet_weights_from_a_local_file(tmp_path):
    import torch
    import torchvision

    torch.manual_seed(5)
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    model = build_model("resnet18", 8, weights=path)
    assert torch.equal(model.trunk[0].weight, reference.conv1.weight)
    assert torch.equal(model.trunk[7][1].bn2.running_var, reference.layer4[1].bn2.running_var)
    fresh = build_model("resnet18", 8)
    assert not torch.equal(fresh.trunk[0].weight, reference.conv1.weight)


def test_bad_weight_files_are_input_errors(tmp_path):
    import torch

    with pytest.raises(InputError, match="not found"):
        build_model("resnet18", 8, weights=tmp_path / "missing.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="cannot read"):
        build_model("resnet18", 8, weights=junk)
    other = tmp_path / "other.pth"
    torch.save({"conv1.weight": torch.zeros(3)}, other)
    with pytest.raises(InputError, match="not a resnet18 state dict"):
        build_model("resnet18", 8, weights=other)
    with pytest.raises(InputError, match="no ImageNet weights"):
        build_model("smallcnn", 8, weights=other)


def test_sizes():
    assert parse_size("128x96") == (128, 96)
    with pytest.raises(InputError):
        parse_size("12")
    assert default_input_size("smallcnn", (320, 240)) == (128, 96)
    assert default_input_size("smallcnn", (160, 160)) == (128, 128)


def test_dense_cnn_shapes_its_netvlad_head_and_checkpoint_round_trip(tmp_path):
    """The cnn family: (B, 1, H, W) -> (B, K * D) through stride-4 unit descriptors and the
    shared NetVLAD head; a checkpoint loads back to the same embeddings, per texture."""
    import json

    import torch

    from groundret.models.checkpoint import CHECKPOINT_FORMAT, load_model, write_state
    from groundret.models.dense_cnn import DenseConf, DenseModel, DenseNetVlad
    from groundret.models.netvlad import NetVladHead

    conf = DenseConf(width=8, dim=8, clusters=3)
    torch.manual_seed(0)
    nets = {"a": DenseNetVlad(conf).eval(), "b": DenseNetVlad(conf).eval()}
    x = torch.rand(2, 1, 30, 40)
    with torch.no_grad():
        d = nets["a"].dense(x)
        e = nets["a"](x)
    norms = d.norm(dim=1)
    assert d.shape == (2, 8, 8, 10) and (norms > 0).float().mean() > 0.9  # a ReLU-dead spot of this tiny net is 0
    assert torch.allclose(norms[norms > 0], torch.ones(()), atol=1e-5)
    assert e.shape == (2, conf.embedding_dim) == (2, 24)
    head = NetVladHead(3, 1.0, 1, 8)
    head.load_state_dict(nets["a"].head.state_dict())
    flat = d.flatten(2).transpose(1, 2)
    with torch.no_grad():
        _, weight = nets["a"].dense_and_weight(x)  # the trunk response's weights (``attention``)
        assert torch.allclose(head(flat, torch.ones(flat.shape[:2], dtype=torch.bool), weight.flatten(1)), e, atol=1e-6)
    # a gain change does nothing (per-image standardisation)
    with torch.no_grad():
        assert torch.allclose(nets["a"](x * 0.3), e, atol=1e-4)
    with pytest.raises(ValueError, match="gray"):
        nets["a"](torch.rand(1, 3, 30, 40))
    model = DenseModel(nets, conf, (40, 30))
    path = tmp_path / "cnn.pt"
    write_state(path, {"format": CHECKPOINT_FORMAT, "config": json.dumps(model.config()), "model": model.state_dict()})
    loaded = load_model(path)
    assert loaded.input_size == (40, 30) and loaded.config["embedding_dim"] == 24
    with torch.no_grad():
        assert torch.equal(loaded.model.for_texture("a")(x), e)
        assert not torch.equal(loaded.model.for_texture("b")(x), e)
    with pytest.raises(InputError, match="no network for texture 'c'"):
        loaded.model.for_texture("c", path)
    broken = model.config()
    broken["dense"]["dim"] = 16
    write_state(path, {"format": CHECKPOINT_FORMAT, "config": json.dumps(broken), "model": model.state_dict()})
    with pytest.raises(InputError, match="does not fit"):
        load_model(path)
