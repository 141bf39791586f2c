"""One-image retrieval: load a method's model and reference index for one texture once, then
retrieve any (H, W) uint8 image against the texture's references, one at a time.

``SingleQuery(texture, "dml" | "bow", options)`` gives the same top k as ``groundret retrieve``
for an image of the dataset (same preprocessing, same reference vectors and index, same
tie-breaking), and for any other image (an uploaded file, a crop of the map) the answer the
batch stage would give were it in a sequence. It is built from the public functions of the
method modules (``groundret.retrieval.embed``, ``groundret.models.netvlad``,
``groundret.retrieval.bow``), so the reference side is read from their caches.

``reference_distances(a, b)`` is the method's distance between reference pairs (reference
``a`` taken as the query): the embedding distance for DML, 1 - cosine for BoW.
``options_from_meta`` rebuilds the options that made a RETRIEVALS file from its sidecar.

Supported: DML (pixel backbones, the cnn family's per-texture networks and their compact form with
region vectors, NetVLAD) and plain BoW; ``for_retrievals`` adds a file's map re-ranking on top.
Other compact-embedding models and the improved (soft / angle-vote) BoW raise ``InputError``.
"""
from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from groundret.data.dataset import Texture
from groundret.errors import InputError
from groundret.retrieval.methods.registry import load_method

METHODS = ("dml", "bow")


def options_from_meta(method: str, meta: dict) -> Any:
    """The method's ``Options`` recorded by a RETRIEVALS sidecar (``describe``'s output); the
    fields the sidecar does not name keep their defaults."""
    module = load_method(method)
    given: dict[str, Any] = {}
    if method == "dml":
        if meta.get("model"):
            given["model"] = Path(meta["model"])
        if meta.get("index"):
            given["index"] = str(meta["index"])
        if meta.get("regions") is not None:
            given["regions"] = int(meta["regions"])
    elif method == "bow":
        names = {f.name for f in fields(module.Options)}
        given = {k: v for k, v in dict(meta.get("bow") or {}).items() if k in names}
        if meta.get("bow_tuned"):
            given["tuned"] = Path(meta["bow_tuned"])
        improved = dict(meta.get("bow_improved") or {})
        for key, field_name in (("soft", "soft"), ("sigma", "sigma"), ("geo_weight", "geo_weight"), ("candidates", "geo_candidates")):
            if key in improved:
                given[field_name] = improved[key]
    return module.Options(**given)


def for_retrievals(texture: Texture, method: str, meta: dict) -> Any:
    """The one-image retrieval that made a RETRIEVALS file of ``method`` with sidecar ``meta``:
    a ``SingleQuery`` of dml or bow, or, for a file of ``groundret map-rerank``, its source's
    retrieval re-ranked on the map (``map_rerank.MapReranked``)."""
    if meta.get("map_rerank") is not None:
        from groundret.retrieval.map_rerank import MapRerankConf, MapReranked

        source = dict(meta.get("source") or {})
        if not source.get("method"):
            raise InputError(None, f"{method!r} is a map re-ranking written before its sidecar kept its source's; "
                                   "run groundret map-rerank again")
        inner = for_retrievals(texture, str(source["method"]), source)
        return MapReranked(inner, MapRerankConf(**meta["map_rerank"]), int(source.get("k") or meta.get("k") or 1))
    base = str(meta.get("method") or method)
    if base not in METHODS:
        raise InputError(None, f"live queries need a dml or bow RETRIEVALS file (or its map re-ranking); {method!r} is {base!r}")
    return SingleQuery(texture, base, options_from_meta(base, meta))


class SingleQuery:
    """One texture's reference side of one method, built once; ``retrieve(image, k)`` per image."""

    def __init__(self, texture: Texture, method: str, options: Any = None) -> None:
        if method not in METHODS:
            raise InputError(None, f"one-image retrieval supports {', '.join(METHODS)}, not {method!r}")
        module = load_method(method)
        self.texture, self.method = texture, method
        self.options = options if isinstance(options, module.Options) else module.Options(**dict(options or {}))
        (self._setup_dml if method == "dml" else self._setup_bow)()

    # ------------------------------------------------------------------ DML
    def _setup_dml(self) -> None:
        from groundret.models.checkpoint import load_model
        from groundret.retrieval.embed import embed_texture
        from groundret.nn.index import build_index
        from groundret.retrieval.methods.dml import default_model

        path = Path(self.options.model or default_model())
        if not path.is_file():
            raise InputError(path, "DML model not found")
        loaded = load_model(path)
        self.regions = 0
        if hasattr(loaded.model, "for_texture"):  # the cnn family (groundret.models.dense_cnn)
            from groundret.retrieval.methods.dml_regions import region_scale

            self.regions = max(0, region_scale(loaded, self.options.regions))
            loaded = loaded.for_texture(self.texture)
        if loaded.projection is not None and self.regions <= 1:
            raise InputError(path, "compact-embedding models are supported by one-image retrieval for the cnn family "
                                   "with region vectors only")
        # a compact region model: its vectors projected (references as stored), as retrieve_regions
        self.projection = None if loaded.projection is None else loaded.projection.for_texture(self.texture.name, path)
        self.loaded = loaded
        batch = int(self.options.batch_size or 256)
        refs = self.texture.database.paths
        if loaded.on_local_features:
            from groundret.models.local_features import Extractor
            from groundret.models.netvlad import augmented_references

            conf = loaded.model.conf
            self.head = loaded.model.head(self.texture.name, loaded.path)
            variants = [embed_texture(self.texture, refs, loaded, batch)]
            variants += [embed_texture(self.texture, refs, loaded, batch, blur_sigma=s) for s in conf.reference_blur]
            self.vectors, self.owner = augmented_references(variants, self.head.variant_penalty.numpy())
            self.embeddings = variants[0]
            self.variants = conf.variants
            self.extractor = Extractor(conf.feature())
        elif self.regions > 1:  # region vectors, ranked by the best pair (groundret.retrieval.methods.dml_regions)
            from groundret.models.dense_cnn import region_count
            from groundret.retrieval.methods.dml_regions import RegionSearch, compact_regions, embed_regions

            self.owner, self.variants = None, region_count(self.regions)
            if self.projection is None:
                stored = embed_regions(self.texture, refs, loaded, self.regions, batch)
                self.embeddings = np.ascontiguousarray(stored[:, 0])  # whole-image vectors (the scatter's distances)
                storage = "float32"
            else:  # retrieve's cache of the compact form (codes), never the map's N x R full vectors
                stored = compact_regions(self.texture, refs, loaded, self.regions, batch, self.projection, True)
                self.embeddings = embed_texture(self.texture, refs, loaded, batch)  # full whole-image vectors
                storage = loaded.projection.storage
            self.index = RegionSearch(stored, self.options.index, storage)
            return  # no flat index: the best-pair search keeps its own
        else:
            self.vectors = self.embeddings = embed_texture(self.texture, refs, loaded, batch)
            self.owner, self.variants = None, 1
        self.index = build_index(self.options.index, self.vectors)

    def embed(self, image: np.ndarray) -> np.ndarray:
        """(D,) float32 DML embedding of one (H, W) uint8 image (query side)."""
        image = _gray(image)
        if self.loaded.on_local_features:
            from groundret.models.local_features import FeatureSet
            from groundret.models.netvlad import embed_descriptors, padded_descriptors

            kp, desc = self.extractor(image)
            x, mask = padded_descriptors(FeatureSet(kp, desc, np.array([0, len(kp)], np.int64)), self.loaded.model.conf.descriptors)
            return embed_descriptors(self.head, x, mask)[0]
        import cv2

        from groundret.retrieval.embed import embed_pixels

        w, h = self.loaded.input_size
        return embed_pixels(self.loaded.model, cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)[None])[0]

    # ------------------------------------------------------------------ BoW
    def _setup_bow(self) -> None:
        from groundret.models.local_features import Extractor
        from groundret.retrieval import bow
        from groundret.retrieval.methods.bow import texture_confs

        conf, geo = texture_confs(self.texture, self.options)
        if geo.active:
            raise InputError(None, "the improved BoW (--bow-soft / --bow-geo-weight) is not supported by one-image retrieval")
        self.bow = bow.build_index(self.texture, conf)
        self.extractor = Extractor(conf.extraction())  # as the batch path: strongest first, cut to n by the index

    # ------------------------------------------------------------------ both
    def __len__(self) -> int:
        return len(self.texture.database)

    def retrieve(self, image: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances (k,) float64, indices (k,) int64 into ``texture.database``) of one image, best first."""
        k = min(int(k), len(self))
        if k <= 0:
            raise InputError(None, f"k must be positive, got {k}")
        image = _gray(image)
        if self.method == "bow":
            from groundret.models.local_features import FeatureSet

            kp, desc = self.extractor(image)
            dist, idx = self.bow.search(self.bow.vectors(FeatureSet(kp, desc, np.array([0, len(kp)], np.int64))), k)
            return dist[0].astype(np.float64), idx[0].astype(np.int64)
        if self.regions > 1:  # self.index is a RegionSearch
            refs_i, refs_d = self.index.search(self._region_vectors(image)[None], k)
            return refs_d[0].astype(np.float64), refs_i[0].astype(np.int64)
        q = self.embed(image)[None]
        if self.owner is None:
            dist, idx = self.index.search(q, k)
            return dist[0].astype(np.float64), idx[0].astype(np.int64)
        from groundret.models.netvlad import query_vectors
        from groundret.ranking import first_distinct

        dist, idx = self.index.search(query_vectors(q), min(len(self.vectors), self.variants * k))
        refs_i, refs_d = first_distinct(self.owner, idx, dist, k)
        return refs_d[0].astype(np.float64), refs_i[0].astype(np.int64)

    def _region_vectors(self, image: np.ndarray) -> np.ndarray:
        """(R, D) region embeddings of one (H, W) uint8 image (cnn family with regions; (R, d) projected
        for a compact model)."""
        import cv2
        import torch

        from groundret.retrieval.methods.dml_regions import project_regions

        w, h = self.loaded.input_size
        px = torch.from_numpy(cv2.resize(_gray(image), (w, h), interpolation=cv2.INTER_AREA)).float().div_(255.0)
        with torch.inference_mode():
            emb = self.loaded.model.region_embeddings(px[None, None], self.regions).numpy()
        return project_regions(emb, self.projection)[0]

    def reference_distances(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(P,) float64 distances of reference pairs (a[i], b[i]), ``a`` taken as the query.
        A cnn model with regions: the whole images' embedding distance (the best pair of R x R
        would cost R^2 times more for every pair of the scatter)."""
        a, b = np.asarray(a, np.int64).ravel(), np.asarray(b, np.int64).ravel()
        if self.method == "bow":
            refs = self.bow.refs
            return np.maximum(1.0 - np.asarray(refs[a].multiply(refs[b]).sum(axis=1), np.float64).ravel(), 0.0)
        q = np.asarray(self.embeddings[a], np.float64)
        if self.owner is None:  # also a cnn model with regions
            return np.sqrt(np.sum((q - np.asarray(self.embeddings[b], np.float64)) ** 2, axis=1))
        # NetVLAD: the nearest of b's vectors (sharp and blurred, with their penalties), as a query sees it.
        n, dim = len(self), q.shape[1]
        best = np.full(len(a), np.inf)
        for v in range(len(self.vectors) // n):
            rows = np.asarray(self.vectors[v * n + b], np.float64)
            d2 = np.sum((q - rows[:, :dim]) ** 2, axis=1) + rows[:, dim] ** 2
            best = np.minimum(best, d2)
        return np.sqrt(best)


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        import cv2

        image = cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2GRAY)
    if image.ndim != 2:
        raise InputError(None, f"expected an (H, W) image, got shape {image.shape}")
    return np.ascontiguousarray(image, dtype=np.uint8)
