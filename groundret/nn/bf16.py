"""bfloat16 arithmetic for the exact screens: bit patterns, rounding units, and the checks that
the CPU and this torch build do what the error bounds assume.

bfloat16 is float32's upper half: a value's pattern is its float32 bits rounded to 16, and
the patterns of numbers that are not negative, read as int16, sort as the numbers do.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

BF16_UNIT = 2.0 ** -9   # bfloat16 round-to-nearest: relative error at most 2^-9
FP32_UNIT = 2.0 ** -24


@lru_cache(maxsize=1)
def bf16_supported() -> bool:
    """Whether this CPU has bfloat16 matrix units (where bfloat16 products are fast, not emulated)."""
    import torch

    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # a torch without the probes: assume emulation (slow)
        return False


def half_norm_columns(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``||x||^2 / 2`` of each row of (n, D) ``x`` as two bfloat16 numbers ``hi + lo`` (the second
    holds what the first rounds away): their bit patterns (n,) uint16 each; what they miss,
    ``|hi + lo - ||x||^2 / 2|`` (n,) float64; ``|hi| + |lo|`` (n,) float64; and ``||x||^2 / 2``
    itself (n,) float64."""
    x64 = np.asarray(x, np.float64)
    half = np.einsum("nd,nd->n", x64, x64) / 2.0
    hi = bf16_bits(half)
    hi_value = bf16_value(hi)
    lo = bf16_bits(half - hi_value)
    lo_value = bf16_value(lo)
    return hi, lo, np.abs(half - hi_value - lo_value), np.abs(hi_value) + np.abs(lo_value), half


def as_bf16(bits: np.ndarray) -> Any:
    """uint16 bit patterns -> the torch bfloat16 tensor they spell (no copy)."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(bits).view(np.int16)).view(torch.bfloat16)


def bf16_bits(values: np.ndarray) -> np.ndarray:
    """Finite values -> the uint16 bit patterns of their nearest bfloat16 (ties to even, as
    torch rounds); float64 goes through float32 first, so callers measure the error of what
    they get rather than assume one rounding."""
    bits = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    return ((bits + np.uint32(0x7FFF) + ((bits >> 16) & np.uint32(1))) >> 16).astype(np.uint16)


def bf16_value(bits: np.ndarray) -> np.ndarray:
    """uint16 (or int16) bit patterns of bfloat16 numbers -> their values, float64."""
    return bf16_value32(bits).astype(np.float64)


def bf16_value32(bits: np.ndarray) -> np.ndarray:
    """uint16 (or int16) bit patterns of bfloat16 numbers -> their values, float32 (exact)."""
    return (np.asarray(bits).astype(np.uint16).astype(np.uint32) << 16).view(np.float32)


def key_above(values: np.ndarray) -> np.ndarray:
    """(n,) float64 not negative -> int16 bit patterns of the smallest bfloat16 >= each value
    (+inf past the largest). For bfloat16 numbers that are not negative, the order of their
    bit patterns read as int16 is the order of the values, and all negative numbers come
    below: comparing the patterns (several times faster than comparing values) keeps them."""
    values = np.asarray(values, np.float64)
    with np.errstate(over="ignore"):
        single = values.astype(np.float32)
    single = np.where(single < values, np.nextafter(single, np.float32(np.inf)), single)  # >= value
    bits = single.view(np.uint32)
    # bfloat16 is float32's upper half: truncation rounds down, so up by one where it cut bits.
    return ((bits >> 16) + ((bits & 0xFFFF) != 0)).astype(np.int16)


def check_bf16_accumulation(dim: int) -> None:
    """Fail loudly if bfloat16 products here do not accumulate in float32 (the bound's premise)."""
    import torch

    rng = np.random.default_rng(0)
    a = rng.standard_normal((4, max(dim, 1))).astype(np.float32)
    b = rng.standard_normal((300, max(dim, 1))).astype(np.float32)
    at, bt = torch.from_numpy(a).to(torch.bfloat16), torch.from_numpy(b).to(torch.bfloat16)
    exact = at.double() @ bt.double().T
    for got in ((at @ bt.T).double(), (bt @ at[0]).double()[None, :]):
        ref = exact[: got.shape[0]]
        allowed = 2 * BF16_UNIT * ref.abs() + 1.01 * dim * FP32_UNIT * (at.double().norm(dim=1)[: got.shape[0], None] * bt.double().norm(dim=1)[None, :])
        if bool(((got - ref).abs() > allowed).any()):
            raise ValueError("this torch build's bfloat16 matrix product loses more than float32 accumulation; use index 'brute'")
