"""Convolutions equivariant to quarter turns (the cyclic group C4), for the cnn family's trunk.

A downward camera sees the floor at any heading, so a descriptor must not change when the
image turns. Radially symmetric kernels (``dense_cnn.RadialConv2d``) get that by seeing no
direction at all: a corner and a blob of the same radial profile look alike. A C4 group CNN
keeps directions (Cohen and Welling 2016, *Group Equivariant Convolutional Networks*): every
kernel is applied at its four quarter turns, features carry an orientation axis of length 4,
and turning the image by 90 degrees turns every feature map and shifts that axis by one. A
rotation-invariant read-out of the axis (``invariant_magnitudes``) ends the trunk.

Layout: a C4 feature tensor is (B, C * 4, H, W), channel c at orientation r in row ``4 c + r``.
"""
from __future__ import annotations

import math
from typing import Any


def _classes():
    import torch
    import torch.nn.functional as F
    from torch import nn

    class C4Conv2d(nn.Module):
        """What both C4 convolutions share: a kernel tensor of ``shape`` (He-initialised over
        ``fan_in``), one bias per output channel for all its orientations, and the convolution
        with the full kernel bank that ``full_weight`` expands it to."""

        def __init__(self, shape: tuple[int, ...], fan_in: int, stride: int, padding: int, dilation: int) -> None:
            super().__init__()
            self.stride, self.padding, self.dilation = stride, padding, dilation
            self.weight = nn.Parameter(torch.randn(*shape) * math.sqrt(2.0 / fan_in))
            self.bias = nn.Parameter(torch.zeros(shape[0]))

        def full_weight(self) -> torch.Tensor:
            raise NotImplementedError

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return F.conv2d(x, self.full_weight(), self.bias.repeat_interleave(4), self.stride, self.padding, self.dilation)

    class C4LiftConv2d(C4Conv2d):
        """(B, cin, H, W) plain features -> (B, cout * 4, H', W') C4 features: each of the
        ``cout`` kernels (cout, cin, k, k) at its quarter turns 0..3."""

        def __init__(self, cin: int, cout: int, k: int, stride: int = 1, padding: int = 0, dilation: int = 1) -> None:
            super().__init__((cout, cin, k, k), cin * k * k, stride, padding, dilation)

        def full_weight(self) -> torch.Tensor:
            w = torch.stack([torch.rot90(self.weight, r, dims=(2, 3)) for r in range(4)], dim=1)  # (cout, 4, cin, k, k)
            return w.flatten(0, 1)

    class C4GroupConv2d(C4Conv2d):
        """(B, cin * 4, H, W) -> (B, cout * 4, H', W') C4 features. Output orientation r uses
        the kernels (cout, cin, 4, k, k) turned r quarters, their orientation axis shifted by r,
        so that turning the input turns the output and shifts its orientations by one."""

        def __init__(self, cin: int, cout: int, k: int, stride: int = 1, padding: int = 0, dilation: int = 1) -> None:
            super().__init__((cout, cin, 4, k, k), cin * 4 * k * k, stride, padding, dilation)

        def full_weight(self) -> torch.Tensor:
            turns = []
            for r in range(4):
                shifted = torch.roll(self.weight, shifts=r, dims=2)  # input orientation s reads kernel (s - r) mod 4
                turns.append(torch.rot90(shifted, r, dims=(3, 4)))
            w = torch.stack(turns, dim=1)                              # (cout, 4, cin, 4, k, k)
            return w.flatten(0, 1).flatten(1, 2)

    class InvariantMagnitudes(nn.Module):
        """``invariant_magnitudes`` as a layer."""

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return invariant_magnitudes(x)

    return C4LiftConv2d, C4GroupConv2d, InvariantMagnitudes


_CLASSES: list = []


def c4_layers() -> tuple[Any, Any, Any]:
    """(C4LiftConv2d, C4GroupConv2d, InvariantMagnitudes): see ``_classes`` (torch imported on first use)."""
    if not _CLASSES:
        _CLASSES.append(_classes())
    return _CLASSES[0]


def invariant_magnitudes(x: Any) -> Any:
    """(B, C * 4, H, W) C4 features -> (B, C * 3, H, W) features that a cyclic shift of the
    orientation axis leaves unchanged: per channel the magnitudes of the axis's discrete
    Fourier transform, F0 (the mean), |F1| and F2 (|F3| = |F1| for real input)."""
    import torch

    b, c4, h, w = x.shape
    f = x.view(b, c4 // 4, 4, h, w)
    f0 = f.mean(2)
    f2 = (f[:, :, 0] - f[:, :, 1] + f[:, :, 2] - f[:, :, 3]).abs() * 0.25
    f1 = torch.sqrt(((f[:, :, 0] - f[:, :, 2]) ** 2 + (f[:, :, 1] - f[:, :, 3]) ** 2) * 0.0625 + 1e-8)
    return torch.cat([f0, f1, f2], 1)
