"""bfloat16 numbers as bit patterns, for the exact screen of ``descriptor_search``.

bfloat16 is float32's upper half: a value's pattern is its float32 bits rounded to 16, and
the patterns of numbers that are not negative, read as int16, sort as the numbers do.
"""
from __future__ import annotations

from typing import Any

import numpy as np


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
