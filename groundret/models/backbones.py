"""Embedding networks: a backbone registry and the embedding head of the DML method.

A model maps gray images ``(B, 1, H, W)`` float in [0, 1] to embeddings ``(B, D)``:

    backbone convolutions -> adaptive average pooling -> (B, F) -> final FC -> (B, D)

The final fully connected layer's activations are the embedding (no normalisation), as in
Radhakrishnan et al.: the training loss asks ``||e_q - e_r||`` to equal ``1 - overlap``.
Gray input is handled inside the model: torchvision backbones get the gray channel
repeated to three and ImageNet's per-channel normalisation (so ImageNet weights see the
statistics they were trained on); the small CNN takes one channel.

ImageNet weights are only ever read from a local file the user names; nothing is downloaded.

torch is imported inside functions so that importing this module stays cheap for the CLI.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from groundret.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    import torch


@dataclass(frozen=True)
class BackboneSpec:
    """One registry entry.

    Attributes:
        kind: "torchvision" (``factory`` is a torchvision.models function) or "small" (the test model).
        factory: torchvision model function name; "" for "small".
        features: channels after the last convolution (input of the head).
        embedding_dim: default embedding size.
        input_size: default (W, H) the images are downscaled to.
    """

    kind: str
    factory: str
    features: int
    embedding_dim: int
    input_size: tuple[int, int]


BACKBONES: dict[str, BackboneSpec] = {
    "resnet18": BackboneSpec("torchvision", "resnet18", 512, 1000, (224, 168)),
    "resnet50": BackboneSpec("torchvision", "resnet50", 2048, 1000, (224, 168)),
    "densenet161": BackboneSpec("torchvision", "densenet161", 2208, 1000, (224, 168)),
    # The test model: trains in seconds on two CPU cores; not offered by the command line.
    "smallcnn": BackboneSpec("small", "", 128, 128, (128, 96)),
}
# the image CNNs the command line offers: the paper's backbones, for users with ImageNet weights on disk
USER_BACKBONES = ("resnet50", "densenet161")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def get_spec(name: str) -> BackboneSpec:
    if name not in BACKBONES:
        raise InputError(None, f"unknown backbone {name!r} (known: {', '.join(BACKBONES)})")
    return BACKBONES[name]


def _small_cnn_trunk() -> "torch.nn.Module":
    """Seven 3x3/5x5 conv-BN-ReLU layers, four stride-2 steps: ~50 MFLOP per 128x96 image."""
    from torch import nn

    def block(cin: int, cout: int, stride: int, kernel: int = 3) -> list[nn.Module]:
        return [nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]

    layers = (block(1, 24, 2, 5) + block(24, 32, 2) + block(32, 32, 1) + block(32, 64, 2)
              + block(64, 64, 1) + block(64, 128, 2) + block(128, 128, 1))
    return nn.Sequential(*layers)


def _torchvision_trunk(spec: BackboneSpec) -> "torch.nn.Module":
    """The convolutional part of a torchvision classifier (no pooling, no classifier)."""
    import torchvision

    return _torchvision_trunk_from(getattr(torchvision.models, spec.factory)(weights=None), spec)


def _load_imagenet_weights(trunk: "torch.nn.Module", spec: BackboneSpec, path: Path) -> int:
    """Copy a torchvision state dict (``torch.save(model.state_dict())``) into ``trunk``.

    Returns the number of tensors loaded. The classifier (fc / classifier) is skipped.
    """
    import torch
    import torchvision

    if not path.is_file():
        raise InputError(path, "weights file not found (weights are only read from a local file; nothing is downloaded)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling/zip error: a foreign or corrupt file
        raise InputError(path, f"cannot read weights ({type(exc).__name__})") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError(path, "is not a state dict of tensors")
    # Rebuild the full torchvision model, load there (names match), then take its trunk.
    full = getattr(torchvision.models, spec.factory)(weights=None)
    wanted = {k: v for k, v in full.state_dict().items() if not k.startswith(("fc.", "classifier."))}
    found = {k: state[k] for k in wanted if k in state}
    missing = sorted(set(wanted) - set(found))
    if missing:
        raise InputError(path, f"is not a {spec.factory} state dict ({len(missing)} tensors missing, e.g. {missing[0]!r})")
    bad = [k for k, v in found.items() if v.shape != wanted[k].shape]
    if bad:
        raise InputError(path, f"tensor {bad[0]!r} has shape {tuple(found[bad[0]].shape)}, expected {tuple(wanted[bad[0]].shape)}")
    full.load_state_dict(found, strict=False)
    source = _torchvision_trunk_from(full, spec)
    trunk.load_state_dict(source.state_dict())
    return len(found)


def _torchvision_trunk_from(net: Any, spec: BackboneSpec) -> "torch.nn.Module":
    from torch import nn

    if spec.factory.startswith("resnet"):
        return nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4)
    return nn.Sequential(net.features, nn.ReLU(inplace=True))  # torchvision applies this ReLU in forward()


def build_model(name: str, embedding_dim: int | None = None, weights: str | Path | None = None) -> "EmbeddingNet":
    """A fresh embedding network.

    Args:
        name: a key of ``BACKBONES``.
        embedding_dim: size D of the final FC layer (default: the backbone's, 1000 for the
            torchvision ones as in the paper, 128 for the small CNN).
        weights: optional local file with ImageNet weights of the torchvision backbone
            (a ``state_dict``); a missing or foreign file is an InputError.
    Returns:
        ``EmbeddingNet``: ``forward (B,1,H,W) float [0,1] -> (B,D)``, ``features -> (B,F)``.
    """
    spec = get_spec(name)
    dim = spec.embedding_dim if embedding_dim is None else int(embedding_dim)
    if dim <= 0:
        raise InputError(None, f"embedding dimension must be positive, got {dim}")
    if weights is not None and spec.kind != "torchvision":
        raise InputError(Path(weights), f"backbone {name} has no ImageNet weights to load")
    return EmbeddingNet(name, dim, weights)


def _make_class():
    import torch
    from torch import nn

    class EmbeddingNet(nn.Module):
        """Backbone trunk -> adaptive average pooling -> FC (the embedding).

        forward: (B, 1, H, W) float in [0, 1] -> (B, D) float32.
        features: (B, 1, H, W) -> (B, F) pooled backbone activations (no head).
        """

        def __init__(self, name: str, embedding_dim: int, weights: str | Path | None = None) -> None:
            super().__init__()
            spec = get_spec(name)
            self.backbone_name = name
            self.embedding_dim = embedding_dim
            self.spec = spec
            if spec.kind == "small":
                self.trunk = _small_cnn_trunk()
            else:
                self.trunk = _torchvision_trunk(spec)
            if weights is not None:
                _load_imagenet_weights(self.trunk, spec, Path(weights))
            self.pool = nn.AdaptiveAvgPool2d(1)
            self.head = nn.Linear(spec.features, embedding_dim)
            if spec.kind == "torchvision":
                self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
                self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
            else:
                # Gray images of ground textures: roughly mean 0.5, std 0.25.
                self.register_buffer("mean", torch.full((1, 1, 1, 1), 0.5), persistent=False)
                self.register_buffer("std", torch.full((1, 1, 1, 1), 0.25), persistent=False)

        def normalise(self, x: torch.Tensor) -> torch.Tensor:
            if x.ndim != 4 or x.shape[1] != 1:
                raise ValueError(f"expected gray images (B, 1, H, W), got {tuple(x.shape)}")
            if self.spec.kind == "torchvision":
                x = x.expand(-1, 3, -1, -1)  # gray -> the three channels ImageNet weights expect
            return (x - self.mean) / self.std

        def features(self, x: torch.Tensor) -> torch.Tensor:
            return self.pool(self.trunk(self.normalise(x))).flatten(1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.head(self.features(x))

    return EmbeddingNet


_CLASS: list = []


def embedding_net_class():
    """The ``EmbeddingNet`` class (an ``nn.Module``), created once torch is needed."""
    if not _CLASS:
        _CLASS.append(_make_class())
    return _CLASS[0]


def EmbeddingNet(name: str, embedding_dim: int, weights: str | Path | None = None):  # noqa: N802 (factory named as the class)
    return embedding_net_class()(name, embedding_dim, weights)


def parse_size(text: str) -> tuple[int, int]:
    """``"128x96"`` -> (128, 96)."""
    try:
        w, h = (int(p) for p in text.lower().split("x"))
    except ValueError:
        raise InputError(None, f"size {text!r} must look like WIDTHxHEIGHT, e.g. 128x96") from None
    if w < 16 or h < 16:
        raise InputError(None, f"size {text!r} is too small (at least 16x16)")
    return w, h


def default_input_size(name: str, image_size: tuple[int, int] | None = None) -> tuple[int, int]:
    """The backbone's input width, with the height following the images' aspect ratio.

    Keeping the aspect ratio makes the downscale uniform, so an in-plane rotation of the
    small image is a rotation of the full-resolution image (needed by the augmentation).
    """
    w, h = get_spec(name).input_size
    if image_size is None:
        return w, h
    return w, max(16, int(round(w * image_size[1] / image_size[0])))
