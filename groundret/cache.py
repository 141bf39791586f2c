"""Content-keyed caches: a cached file is trusted only if its key covers everything that made it.

The key is a hash of a JSON description of the inputs (dataset fingerprint, checkpoint
hash, preprocessing, parameters). Files are written atomically and carry their key, which
is checked on load, so a killed run or a changed input never leaves anything trusted.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from groundret.io import atomic_save_npz


def cache_root() -> Path:
    """``$GROUNDRET_CACHE`` or ``~/.cache/groundret``."""
    env = os.environ.get("GROUNDRET_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "groundret"


def make_key(**parts: Any) -> str:
    """A stable hash of keyword parts (JSON-serialisable; Paths become strings)."""
    blob = json.dumps(parts, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def file_digest(path: str | Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def cached_arrays(kind: str, key: str, compute: Callable[[], dict[str, np.ndarray]], root: Path | None = None) -> dict[str, np.ndarray]:
    """Load ``kind/key.npz`` if it is whole and carries ``key``; else compute, store, return."""
    path = (root or cache_root()) / kind / f"{key}.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as data:
                if str(data["__key__"]) == key:
                    return {k: data[k] for k in data.files if k != "__key__"}
        except Exception:  # a corrupt or foreign file is never trusted: recompute
            pass
    arrays = compute()
    try:
        atomic_save_npz(path, __key__=np.array(key), **arrays)
    except OSError:
        pass  # an unwritable cache only costs time
    return arrays
