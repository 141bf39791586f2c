"""The CPU CNN family (``--backbone cnn``): dense CNN descriptors aggregated by a NetVLAD head.

Pixels in, nothing hand-crafted, trained from scratch (``groundret.training.dense``). What
tells two spots of a floor apart is the exact arrangement of small grains and pores, so the
network does not pool a thumbnail into one vector: a small fully-convolutional trunk turns the
image, at the resolution it was taken (``input_size``), into one local descriptor every 4
pixels, and the NetVLAD head of ``groundret.models.netvlad`` (the one the SIFT family uses,
here over ``dim``-dimensional descriptors) aggregates them:

* input: the gray image in [0, 1], standardised over a Gaussian window (``local_norm``), so a
  smooth gain change, as the LED spot at night, changes nothing;
* trunk: conv 5x5 / 2, conv 3x3 / 2, two conv 3x3 (the second dilated 2), conv 1x1, ReLU
  between: a receptive field of 33 px, (B, dim, ceil(H/4), ceil(W/4)) descriptors. By default
  the four 3x3 and 5x5 layers are C4 group convolutions (``c4``, ``groundret.models.c4_conv``):
  each kernel at its four quarter turns, so the descriptors see directions and still do not
  change when the image turns; ``c4=False`` uses radially symmetric kernels instead;
* head: soft assignment of the L2-normalised descriptors to K centroids, each descriptor's
  assignments weighted by its trunk output's length (squared, over the image's mean:
  ``attention``), intra-normalised residual sums, signed square root, L2 normalisation, a learned scale: K x dim numbers.

A checkpoint holds either one network for every floor (``SHARED``, the default of ``groundret
train``: trained on many floors at once, it embeds any floor, whatever its name, each at the
input size that ``input_size`` gives its images) or one network per floor (``--per-floor``,
served only for the floors it names, at one fixed input size). The embedding is K x dim = 128 x
32 = 4,096 floats by default.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from groundret.errors import InputError
from groundret.models.netvlad_head import NetVladHead

DENSE_MODELS = ("cnn",)
STRIDE = 4  # image pixels per descriptor-grid step
SHARED = "*"  # the network key of a model for every floor
MAX_INPUT_WIDTH = 192  # px: the CPU budget; 128x96 photos stay whole, 320x240 floors are halved


def input_size(image_size: tuple[int, int], max_width: int = MAX_INPUT_WIDTH) -> tuple[int, int]:
    """(W, H) of the model input for images of ``image_size``: divided by the smallest integer
    factor that makes the width at most ``max_width`` (aspect kept, so rotations stay rotations)."""
    w, h = int(image_size[0]), int(image_size[1])
    f = max(1, math.ceil(w / max_width))
    return max(16, w // f), max(16, h // f)
# The trunk's convolutions, shared by the radial and the C4 trunk: input and output channels in
# units of the first layer's width (0: the one gray channel), kernel, stride, padding, dilation.
# A receptive field of 33 px; two stride-2 layers make STRIDE.
TRUNK_LAYERS = ((0, 1, 5, 2, 2, 1), (1, 2, 3, 2, 1, 1), (2, 2, 3, 1, 1, 1), (2, 2, 3, 1, 2, 2))


@dataclass(frozen=True)
class DenseConf:
    """Everything that defines a dense CNN model and its training.

    Attributes:
        width: channels of the first convolution (2 x width after it).
        dim: descriptor size D.
        clusters: NetVLAD centroids K (embedding K x D).
        alpha: starting assignment sharpness; 0: set from the k-means (see training).
        steps: optimisation steps per texture when no --minutes ends them first.
        batch_size: training images per step; references: references per step (the batch's
            overlapping ones first, the rest at random).
        lr: Adam learning rate of the joint phase (trunk and head, both losses).
        warmup: share of the budget (of ``--minutes``, or of ``steps``) spent first on the
            InfoNCE alone, trunk only; at its end the head is fitted again to the trained
            descriptors (k-means, sharpness, scale). 0: no warm-up; 1 (the default): the
            InfoNCE alone all the way, no joint phase (on the demo and paper-scale floors the joint
            phase lowered held-out recall).
        warmup_lr: Adam learning rate of the warm-up.
        warmup_val_every: steps between validations during the warm-up; each fits the head
            to the descriptors of that step first (the warm-up does not train it).
        positive_weight: overlap-loss weight of an overlapping pair relative to a disjoint one.
        nce_weight: weight of the InfoNCE loss over corresponding dense descriptors (0: off).
        nce_points: descriptor-grid points sampled per overlapping pair for it.
        temperature: InfoNCE temperature.
        val_fraction: held-out tail of each training sequence (validation, never trained on).
        val_every: steps between validations (the best validated model is kept).
        kmeans_iters: k-means iterations of the head's start.
        rotate_deg: rotation augmentation of the training images, +- degrees (0: off).
        photometric: blur, gain, gamma, LED-spot and noise augmentation of the training images.
        wide_augment: also contrast, dim frames, motion blur and JPEG (``augment.photometric``'s
            ``wide``); the generalized model's training sets it.
        isotropic: (without ``c4``) every convolution kernel is radially symmetric (a learned profile over the
            distinct radii of its grid), so the descriptors do not change when the image turns
            (exactly for quarter turns, up to resampling otherwise): queries come at any heading.
        c4: the trunk is a C4 group CNN (``groundret.models.c4_conv``): every kernel at its four
            quarter turns, features with an orientation axis, a rotation-invariant read-out of
            that axis before the last 1x1 convolution. It sees directions, which radially
            symmetric kernels cannot, and stays invariant to quarter turns; ``width`` is then the
            channel count with the orientations (``width / 4`` kernels), so a step costs about
            what the radial trunk's does. ``isotropic`` is not used.
        local_norm: the input's standardisation window, a Gaussian of sigma ``local_norm`` x the
            image width: each pixel minus its local mean, over its local standard deviation, so
            a smooth change of gain (an LED spot at night, another day's light) leaves the input
            as it was (default 0.1). 0: the whole image's mean and deviation, as every checkpoint before
            this field (they load as 0).
        attention: each local descriptor's weight in the aggregation is the length of the
            trunk's output there, over its mean in the image, to this power: a strong response
            is a distinctive spot (as DELF weighs its descriptors, but read from the trunk's
            output rather than learned apart). Default 2, chosen on the demo floors;
            0: every descriptor weighs the same, as every checkpoint before this field (they
            load as 0).
        regions: retrieval's region scale n. Besides the whole image, every image is embedded
            over the windows of 1/n of its side at a stride of 1/(2n) ((2n - 1)^2 windows, each
            aggregated by the same head: ``region_windows``), and a query's distance to a
            reference is the smallest over every pair of their vectors, the whole image's
            included. A reference that overlaps the query by a sliver shares a larger part of
            some window than of the whole image. Training does not use it (it validates on
            the whole image). Default 4, chosen on the demo floors; 0: the whole image
            only, as every checkpoint before this field (they load as 0).
        seed: initial weights, k-means, batches and augmentation.
    """

    width: int = 32
    dim: int = 32
    clusters: int = 128
    alpha: float = 0.0
    steps: int = 2_000
    batch_size: int = 4
    references: int = 12
    lr: float = 2e-4
    warmup: float = 1.0
    warmup_lr: float = 1e-3
    warmup_val_every: int = 1_000
    positive_weight: float = 4.0
    nce_weight: float = 0.2
    nce_points: int = 256
    temperature: float = 0.1
    val_fraction: float = 0.1
    val_every: int = 50
    kmeans_iters: int = 20
    rotate_deg: float = 45.0
    photometric: bool = True
    wide_augment: bool = False
    isotropic: bool = True
    c4: bool = True
    local_norm: float = 0.1
    attention: float = 2.0
    regions: int = 4
    seed: int = 0

    def check(self) -> "DenseConf":
        """Itself, or an InputError naming the first bad setting."""
        for name in ("width", "dim", "clusters", "steps", "batch_size", "references", "nce_points", "val_every",
                     "warmup_val_every", "kmeans_iters"):
            if int(getattr(self, name)) <= 0:
                raise InputError(None, f"cnn {name.replace('_', ' ')} must be positive, got {getattr(self, name)}")
        if not (self.lr > 0 and self.warmup_lr > 0 and self.positive_weight > 0 and self.temperature > 0):
            raise InputError(None, "cnn lr, warm-up lr, positive weight and temperature must be positive")
        if not 0 <= self.warmup <= 1:
            raise InputError(None, f"cnn warm-up must be in [0, 1], got {self.warmup}")
        for name in ("alpha", "nce_weight", "rotate_deg", "local_norm", "attention"):
            if not getattr(self, name) >= 0:
                raise InputError(None, f"cnn {name.replace('_', ' ')} must not be negative, got {getattr(self, name)}")
        if int(self.regions) < 0:
            raise InputError(None, f"cnn regions must not be negative, got {self.regions}")
        if not 0 <= self.val_fraction < 1:
            raise InputError(None, f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        return self

    @property
    def embedding_dim(self) -> int:
        return int(self.clusters) * int(self.dim)


def dense_conf(**overrides: Any) -> DenseConf:
    """Defaults with the given (non-None) fields replaced; unknown keys of a stored config are dropped."""
    known = {f.name for f in fields(DenseConf)}
    return DenseConf(**{k: v for k, v in overrides.items() if v is not None and k in known})


def _classes():
    import torch
    import torch.nn.functional as F
    from torch import nn

    class RadialConv2d(nn.Conv2d):
        """A convolution whose kernels are radially symmetric: weight (out, in, k, k) is read from
        a learned profile (out, in, number of distinct radii) at each tap's radius."""

        def __init__(self, cin: int, cout: int, k: int, stride: int = 1, padding: int = 0, dilation: int = 1) -> None:
            super().__init__(cin, cout, k, stride, padding, dilation)
            yy, xx = torch.meshgrid(torch.arange(k) - k // 2, torch.arange(k) - k // 2, indexing="ij")
            r2 = (yy * yy + xx * xx).flatten()
            radii, index = torch.unique(r2, return_inverse=True)
            self.register_buffer("index", index.view(k, k), persistent=False)
            counts = torch.bincount(index.flatten()).float()
            profile = torch.randn(cout, cin, len(radii)) * math.sqrt(2.0 / (cin * k * k))
            self.profile = nn.Parameter(profile / counts.sqrt())  # each radius's taps share one weight
            del self.weight
            self.weight = None

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            w = self.profile[:, :, self.index]
            return F.conv2d(x, w, self.bias, self.stride, self.padding, self.dilation)

    class DenseTrunk(nn.Module):
        """(B, 1, H, W) gray in [0, 1] -> (B, dim, ceil(H/4), ceil(W/4)) descriptors (not normalised)."""

        def __init__(self, width: int, dim: int, isotropic: bool = True, local_norm: float = 0.0, c4: bool = False) -> None:
            super().__init__()
            self.local_norm = float(local_norm)
            if c4:
                self.net = c4_trunk(width, dim)
                return
            conv = RadialConv2d if isotropic else nn.Conv2d
            self.net = nn.Sequential(*trunk_layers(conv, conv, width), nn.Conv2d(2 * width, dim, 1))
            for m in self.net:
                if isinstance(m, nn.Conv2d):
                    if m.weight is not None:
                        nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                    nn.init.zeros_(m.bias)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            if self.local_norm > 0:
                return self.net(local_standardize(x, self.local_norm * x.shape[-1]))
            mu = x.mean(dim=(2, 3), keepdim=True)
            sd = x.std(dim=(2, 3), keepdim=True).clamp_min(1e-3)
            return self.net((x - mu) / sd)

    class DenseNetVlad(nn.Module):
        """One texture's model. forward: (B, 1, H, W) in [0, 1] -> (B, K * dim) embeddings."""

        def __init__(self, conf: DenseConf) -> None:
            super().__init__()
            self.trunk = DenseTrunk(conf.width, conf.dim, conf.isotropic, conf.local_norm, conf.c4)
            self.head = NetVladHead(conf.clusters, conf.alpha or 1.0, 1, conf.dim)
            self.attention = float(conf.attention)

        @property
        def embedding_dim(self) -> int:
            return self.head.embedding_dim

        def raw(self, x: torch.Tensor) -> torch.Tensor:
            """(B, 1, H, W) -> (B, dim, h, w) the trunk's output, not normalised."""
            if x.ndim != 4 or x.shape[1] != 1:
                raise ValueError(f"expected gray images (B, 1, H, W), got {tuple(x.shape)}")
            return self.trunk(x)

        def dense(self, x: torch.Tensor) -> torch.Tensor:
            """(B, 1, H, W) -> (B, dim, h, w) L2-normalised local descriptors (no weights: the
            InfoNCE and the head's k-means need none)."""
            return F.normalize(self.raw(x), dim=1)

        def dense_and_weight(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
            """(B, 1, H, W) -> (B, dim, h, w) L2-normalised local descriptors, and their
            aggregation weights (B, h, w): the trunk output's length over its image mean, to the
            power ``attention`` (None where ``attention`` is 0)."""
            raw = self.raw(x)
            if not self.attention:
                return F.normalize(raw, dim=1), None
            length = raw.norm(dim=1)                                           # (B, h, w)
            weight = (length / length.mean(dim=(1, 2), keepdim=True).clamp_min(1e-12)) ** self.attention
            return F.normalize(raw, dim=1), weight

        def aggregate(self, d: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
            """(B, dim, h, w) descriptors (and (B, h, w) weights) -> (B, K * dim) embeddings."""
            flat = d.flatten(2).transpose(1, 2)                                # (B, h w, dim)
            return self.head(flat, torch.ones(flat.shape[:2], dtype=torch.bool, device=flat.device),
                             None if weight is None else weight.flatten(1))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.aggregate(*self.dense_and_weight(x))

        def region_embeddings(self, x: torch.Tensor, scale: int) -> torch.Tensor:
            """(B, 1, H, W) -> (B, R, K * dim): the whole image's embedding (``forward``), then one
            per window of ``region_windows(h, w, scale)`` over the descriptor grid, each the
            same head over that window's descriptors and weights alone."""
            d, weight = self.dense_and_weight(x)
            b, _, h, w = d.shape
            flat = d.flatten(2).transpose(1, 2)                                # (B, h w, dim)
            mask = torch.ones(flat.shape[:2], dtype=torch.bool, device=flat.device)
            desc, assign = self.head.assignments(flat, mask, None if weight is None else weight.flatten(1))
            out = [self.head.pool(desc, assign)]
            desc, assign = desc.view(b, h, w, -1), assign.view(b, h, w, -1)   # back on the grid
            for y0, y1, x0, x1 in region_windows(h, w, scale)[1:]:
                cells = (y1 - y0) * (x1 - x0)
                out.append(self.head.pool(desc[:, y0:y1, x0:x1].reshape(b, cells, -1),
                                          assign[:, y0:y1, x0:x1].reshape(b, cells, -1)))
            return torch.stack(out, dim=1)

    def trunk_layers(first: Any, conv: Any, width: int) -> list:
        """The convolutions of ``TRUNK_LAYERS`` made by ``first`` (the first) and ``conv`` (the
        others), ``width`` channels a unit, each followed by a ReLU."""
        layers: list = []
        for i, (cin, cout, k, stride, padding, dilation) in enumerate(TRUNK_LAYERS):
            make = first if i == 0 else conv
            layers += [make(cin * width or 1, cout * width, k, stride, padding, dilation), nn.ReLU(inplace=True)]
        return layers

    def c4_trunk(width: int, dim: int) -> nn.Module:
        """The trunk's layers as C4 group convolutions (the same ``TRUNK_LAYERS``), ``width // 4``
        kernels a unit, then the invariant read-out."""
        from groundret.models.c4_conv import c4_layers

        lift, group, magnitudes = c4_layers()
        b = max(1, width // 4)
        return nn.Sequential(*trunk_layers(lift, group, b), magnitudes(), nn.Conv2d(6 * b, dim, 1))

    return DenseNetVlad


def region_windows(h: int, w: int, scale: int) -> list[tuple[int, int, int, int]]:
    """The regions of an (h, w) grid as (y0, y1, x0, x1), the whole grid first, then, for
    ``scale`` n > 0, the windows of round(side / n) cells (at least 1) at offsets i x side / (2n),
    i = 0 .. 2n - 2, row by row: 1 + (2n - 1)^2 regions (n = 1: the whole grid once)."""
    out = [(0, h, 0, w)]
    if scale <= 1:
        return out
    wh, ww = max(1, round(h / scale)), max(1, round(w / scale))
    ys = [min(round(i * h / (2 * scale)), h - wh) for i in range(2 * scale - 1)]
    xs = [min(round(i * w / (2 * scale)), w - ww) for i in range(2 * scale - 1)]
    return out + [(y, y + wh, x, x + ww) for y in ys for x in xs]


def region_count(scale: int) -> int:
    """R, the vectors an image has at region scale ``scale`` (``region_windows``' length, on any grid)."""
    return len(region_windows(64, 64, scale))


# Local deviations below this (in [0, 1] gray, 2 of 255 levels) are not blown up: flat, dark
# corners of a night frame stay noise, not texture.
LOCAL_STD_FLOOR = 2.0 / 255.0


def local_standardize(x: Any, sigma: float) -> Any:
    """(B, 1, H, W) -> each pixel minus its Gaussian-weighted local mean (sigma px), over the
    local standard deviation (floored at ``LOCAL_STD_FLOOR``); reflected borders. Isotropic, so
    a turned image gives the turned result."""
    h, w = x.shape[-2:]
    r = max(1, min(int(math.ceil(3.0 * sigma)), h - 1, w - 1))
    d = x - gaussian_blur(x, sigma, r, "reflect")
    return d / gaussian_blur(d * d, sigma, r, "reflect").clamp_min(LOCAL_STD_FLOOR ** 2).sqrt()


def gaussian_blur(x: Any, sigma: float, radius: int, padding: str) -> Any:
    """(B, 1, H, W) -> the same shape blurred by a separable Gaussian of ``sigma`` px cut at
    ``radius`` px, borders padded by torch's ``padding`` mode ("reflect", "replicate")."""
    import torch
    import torch.nn.functional as F

    taps = torch.exp(-torch.arange(-radius, radius + 1, dtype=x.dtype, device=x.device) ** 2 / (2.0 * sigma * sigma))
    taps = taps / taps.sum()
    x = F.conv2d(F.pad(x, (radius, radius, 0, 0), mode=padding), taps.view(1, 1, 1, -1))
    return F.conv2d(F.pad(x, (0, 0, radius, radius), mode=padding), taps.view(1, 1, -1, 1))


_CLASS: list = []


def DenseNetVlad(conf: DenseConf):  # noqa: N802 (factory named as the class: torch imported lazily)
    """A fresh (untrained) model of one texture: see ``_classes``."""
    if not _CLASS:
        _CLASS.append(_classes())
    return _CLASS[0](conf)


class DenseModel:
    """The networks of a ``cnn`` checkpoint, with their configuration: ``nets`` maps a floor's
    name, or ``SHARED``, to its network.

    ``input_size``: the fixed input (W, H) of a per-floor model; a shared model (``SHARED`` in
    ``nets``) takes each floor at ``input_size(image size)`` instead (None). ``trained_on``:
    the floors its training saw (the card's list; a per-floor model: its nets)."""

    def __init__(self, nets: dict[str, Any], conf: DenseConf, input_size: tuple[int, int] | None,
                 trained_on: list[str] | None = None) -> None:
        self.nets = nets
        self.conf = conf
        self.input_size = None if input_size is None else (int(input_size[0]), int(input_size[1]))
        self.trained_on = list(trained_on if trained_on is not None else [n for n in nets if n != SHARED])

    @property
    def embedding_dim(self) -> int:
        return self.conf.embedding_dim

    @property
    def shared(self) -> bool:
        return SHARED in self.nets

    def for_texture(self, texture: str, path: Path | None = None) -> Any:
        """That floor's network (its own, else the shared one): forward (B, 1, H, W) in [0, 1] -> (B, K * dim)."""
        if texture in self.nets:
            return self.nets[texture]
        if SHARED in self.nets:
            return self.nets[SHARED]
        raise InputError(path, f"this per-floor cnn model has no network for texture {texture!r} (trained on: "
                               f"{', '.join(sorted(self.nets))}); use a model for every floor (the shipped default), "
                               "or adapt one with groundret train DATA --from-map")

    def input_size_for(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """The input (W, H) at which this model reads images of ``image_size``."""
        return self.input_size if self.input_size is not None else input_size(image_size)

    def eval(self) -> "DenseModel":
        for net in self.nets.values():
            net.eval()
        return self

    def config(self) -> dict:
        """The checkpoint's ``config``."""
        return {"backbone": "cnn", "embedding_dim": self.embedding_dim,
                "input_size": None if self.input_size is None else list(self.input_size),
                "dense": asdict(self.conf), "heads": list(self.nets), "trained_on": self.trained_on}

    def state_dict(self) -> dict:
        return {f"{name}/{key}": value for name, net in self.nets.items() for key, value in net.state_dict().items()}

    @classmethod
    def from_state(cls, config: dict, state: dict, path: Path | None = None) -> "DenseModel":
        """The model of a checkpoint's ``config`` and ``model`` state; a mismatch is an InputError."""
        try:
            # checkpoints from before a field load as they were trained: whole-image norm, radial kernels
            conf = dense_conf(**{"local_norm": 0.0, "c4": False, "attention": 0.0, "regions": 0, **config["dense"]})
            nets = {}
            for name in config["heads"]:
                net = DenseNetVlad(conf)
                net.load_state_dict({k.split("/", 1)[1]: v for k, v in state.items() if k.split("/", 1)[0] == name})
                nets[name] = net
            size = config["input_size"]
            if SHARED not in nets and size is None:
                raise ValueError("a per-floor model needs its input size")
        except (KeyError, TypeError, RuntimeError, IndexError, ValueError) as exc:
            raise InputError(path, f"cnn checkpoint does not fit its configuration ({type(exc).__name__})") from None
        return cls(nets, conf, size, config.get("trained_on")).eval()
