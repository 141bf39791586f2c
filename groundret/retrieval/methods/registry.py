"""Retrieval methods, one module each, registered by name in ``REGISTRY``.

A method module defines:

* ``Options``: a frozen dataclass of its options with their defaults. A field's ``arg``
  metadata names its argparse destination where that differs from the field name
  (``--bow-feature`` -> ``bow_feature``); only the command line (``retrieve.options_from_args``)
  reads parsed arguments;
* ``add_arguments(parser)``: its own options (prefixed by the method name where they could clash);
* ``retrieve_texture(texture, sequences, k, options) -> dict[str, tuple[np.ndarray, np.ndarray]]``:
  for each sequence name, ``(distances (Q, k) float64, indices (Q, k) int64 into texture.database)``
  (the order of ``Index.search``), best first, smaller distance closer. Q is the length of the
  sequence, in file order.
* ``describe(options) -> dict``: what made the retrievals (model file, parameters) for the sidecar.

A learned or local-feature family (``dml``, ``bow``) is also one object, ``FAMILIES[name](options)``,
with ``encode_references(texture) -> references`` (``search(queries, k)``, ``distances(a, b)``)
and ``encode_queries(texture, paths or (Q, H, W) uint8 images)``; its ``retrieve_texture`` is
built on it, and so is ``TextureRetriever``, the viewer's one-image retrieval, which therefore
gives the same top k as ``groundret retrieve`` for an image of the dataset. Its module also has
``options_from_meta(meta)``: the options a RETRIEVALS sidecar records.

Modules are imported lazily so that one method's heavy dependencies never slow another.
"""
from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

import numpy as np

from groundret.data.dataset import Texture
from groundret.errors import InputError

REGISTRY: dict[str, str] = {
    "dml": "groundret.retrieval.methods.dml",
    "bow": "groundret.retrieval.methods.bow",
    "imagenet": "groundret.retrieval.methods.imagenet",
    "random": "groundret.retrieval.methods.random",
}

# other names a method answers to: ``cnn`` is the SPEC's name of the ImageNet-features baseline
ALIASES: dict[str, str] = {"cnn": "imagenet"}
# the methods that are one object per family (module attribute of their class)
FAMILIES: dict[str, str] = {"dml": "DML", "bow": "BoW"}


def canonical_name(name: str) -> str:
    """A method's registry name (an alias resolved; unknown names unchanged)."""
    return ALIASES.get(name, name)


def load_method(name: str) -> ModuleType:
    name = canonical_name(name)
    if name not in REGISTRY:
        raise KeyError(f"unknown method {name!r} (known: {', '.join(REGISTRY)})")
    module = importlib.import_module(REGISTRY[name])
    for attr in ("Options", "add_arguments", "retrieve_texture", "describe"):
        if not hasattr(module, attr):
            raise TypeError(f"method module {module.__name__} lacks {attr}")
    return module


def open_family(name: str, options: Any = None) -> Any:
    """The family object of method ``name`` (``FAMILIES``) with ``options`` (its ``Options``, a
    mapping of some of its fields, or None for the defaults)."""
    name = canonical_name(name)
    if name not in FAMILIES:
        raise InputError(None, f"one-image retrieval supports {', '.join(FAMILIES)}, not {name!r}")
    module = load_method(name)
    if not isinstance(options, module.Options):
        options = module.Options(**dict(options or {}))
    return getattr(module, FAMILIES[name])(options)


class TextureRetriever:
    """One floor's retrieval by one family, its reference side encoded once; then any (H, W)
    image, gray or RGB uint8, one at a time (an uploaded file, a crop of the map)."""

    def __init__(self, texture: Texture, method: str, options: Any = None) -> None:
        self.texture, self.method = texture, canonical_name(method)
        self.family = open_family(method, options)
        self.references = self.family.encode_references(texture)

    def __len__(self) -> int:
        return len(self.texture.database)

    def retrieve(self, image: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances (k,) float64, indices (k,) int64 into ``texture.database``), best first."""
        k = min(int(k), len(self))
        if k <= 0:
            raise InputError(None, f"k must be positive, got {k}")
        queries = self.family.encode_queries(self.texture, gray_image(image)[None])
        dist, idx = self.references.search(queries, k)
        return dist[0], idx[0]

    def reference_distances(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(P,) float64 distances of reference pairs (a[i], b[i]), ``a`` taken as the query."""
        return self.references.distances(a, b)


def for_retrievals(texture: Texture, method: str, meta: dict) -> Any:
    """The one-image retrieval that made a RETRIEVALS file of ``method`` with sidecar ``meta``:
    a ``TextureRetriever`` of dml or bow, or, for a file of ``groundret map-rerank``, its
    source's retrieval re-ranked on the map (``map_rerank.MapReranked``)."""
    if meta.get("map_rerank") is not None:
        from groundret.retrieval.map_rerank import MapRerankConf, MapReranked

        source = dict(meta.get("source") or {})
        if not source.get("method"):
            raise InputError(None, f"{method!r} is a map re-ranking written before its sidecar kept its source's; "
                                   "run groundret map-rerank again")
        inner = for_retrievals(texture, str(source["method"]), source)
        return MapReranked(inner, MapRerankConf(**meta["map_rerank"]), int(source.get("k") or meta.get("k") or 1))
    base = canonical_name(str(meta.get("method") or method))
    if base not in FAMILIES:
        raise InputError(None, f"live queries need a dml or bow RETRIEVALS file (or its map re-ranking); {method!r} is {base!r}")
    return TextureRetriever(texture, base, load_method(base).options_from_meta(meta))


def gray_image(image: np.ndarray) -> np.ndarray:
    """An (H, W) or (H, W, 3|4) RGB(A) image -> (H, W) uint8 gray."""
    image = np.asarray(image)
    if image.ndim == 3:
        import cv2

        image = cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY)
    if image.ndim != 2:
        raise InputError(None, f"expected an (H, W) image, got shape {image.shape}")
    return np.ascontiguousarray(image, dtype=np.uint8)
