"""Deep metric learning retrieval: embed references and queries, k nearest by L2 distance.

The default model is the shipped one, ``assets/models/dml_general_compact.pt``: the cnn family,
one network for every floor (trained on the procedural floors at several seeds and
resolutions and on the real-photo check set; its card lists them), with region vectors
projected and product-quantised to 8,000 bytes a reference by ``groundret project``. It embeds
any floor, whatever its name. It is found at ``Path(__file__).resolve().parents[3] /
"assets/models/"``: the repository root of a source checkout or an editable install (``pip
install -e .``). A wheel install does not carry ``assets/``; pass ``--model`` there.

``DML(options)`` is the one object that batch retrieval (``retrieve_texture``), the paper runner
and the viewer's live query (``registry.TextureRetriever``) call:
``encode_references(texture) -> References`` once per floor, ``encode_queries(texture, paths or
images)`` per batch and ``References.search(queries, k)``. The vectors follow the model:

* flat: one vector an image (an image CNN, the cnn family without regions), compact models'
  vectors projected (references as stored: float16 values or product-quantiser reconstructions);
* variants (NetVLAD): every reference as V vectors, sharp and blurred, with their penalties;
  the first k distinct references of the V k nearest vectors (``groundret.models.netvlad``);
* regions (the cnn family's ``DenseConf.regions``): every image as R vectors, references ranked
  by their best pair (``groundret.nn.best_pair``), compact ones held as their codes.

Flat and region vectors are searched in the map's own whitening (``Options.map_whitening``,
``groundret.retrieval.whitening``): fitted once per floor on its reference vectors (cached), applied
to references and queries alike; the RETRIEVALS sidecar records it.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from groundret.data.dataset import ImageSequence, Texture
from groundret.errors import InputError
from groundret.ranking import first_distinct
from groundret.retrieval import whitening as map_whitening

DEFAULT_INDEX = "brute"
DEFAULT_MODEL = "dml_general_compact.pt"  # in assets/models/; its card: dml_general_compact.json
ROW_CACHE = 1024  # references whose stored rows an engine search keeps (50 x 320 float32: 64 KB each)


@dataclass(frozen=True)
class Options:
    model: Path | None = None  # None: the shipped default_model()
    index: str = DEFAULT_INDEX
    batch_size: int = 256
    regions: int | None = None  # the cnn family's region scale; None: the model's own (DenseConf.regions)
    index_uri: str | None = None  # a vector database (groundret index): Milvus Lite file or server URI; None: in-process
    collection: str = "groundret_maps"
    map_whitening: int = map_whitening.DIMS  # dims of the map's own whitening (retrieval.whitening); 0: the model's vectors as they are


def default_model() -> Path:
    return Path(__file__).resolve().parents[3] / "assets" / "models" / DEFAULT_MODEL


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, default=None,
                        help=f"DML checkpoint (default: the shipped assets/models/{DEFAULT_MODEL}, the cnn family, one "
                             "network for every floor, region vectors in 8,000 bytes a reference)")
    parser.add_argument("--index", choices=["kdtree", "brute", "brute-bf16", "faiss", "faiss-hnsw"], default=DEFAULT_INDEX,
                        help="nearest-neighbour index (exact: kdtree = brute = brute-bf16 = faiss; faiss-hnsw "
                             "approximate; default brute; brute-bf16 is fastest for big maps on CPUs with bfloat16 units)")
    parser.add_argument("--batch-size", type=int, default=Options.batch_size, help="images per forward pass when embedding (default 256)")
    parser.add_argument("--regions", type=int, default=None, metavar="N",
                        help="cnn-family models: besides the whole image, embed every image over windows of 1/N of its "
                             "side at a stride of 1/(2N) and rank references by their best pair of vectors "
                             "(default: the model's own, 4 for models trained since the option; 0: the whole image only)")
    parser.add_argument("--index-uri", default=None, metavar="URI",
                        help="search the references in a vector database made by groundret index: a Milvus Lite file "
                             "or a Milvus server's http://HOST:19530 (default: in-process search)")
    parser.add_argument("--collection", default=Options.collection,
                        help=f"the vector database's collection (default {Options.collection})")
    parser.add_argument("--map-whitening", type=int, default=Options.map_whitening, metavar="DIMS",
                        help="search in a PCA whitening of the model's vectors fitted on each map's own reference images "
                             "(no poses, no training; cnn-family and image models), keeping DIMS dimensions "
                             f"(default {Options.map_whitening}; 0: the vectors as the model makes them)")


def _model_path(options: Options) -> Path:
    path = options.model
    if path is None:
        path = default_model()
        if not path.is_file():
            raise InputError(path, "the shipped default model is missing (source checkout or editable install needed); pass --model CKPT")
    return Path(path)


def describe(options: Options) -> dict:
    from groundret.cache import file_digest

    path = _model_path(options)
    out = {"model": str(path), "model_sha256": file_digest(path) if path.is_file() else None,
           "index": options.index}
    if options.index_uri is not None:
        out["index_uri"], out["collection"] = str(options.index_uri), options.collection
    if options.regions is not None:
        out["regions"] = int(options.regions)
    out["map_whitening"] = int(options.map_whitening)
    if path.is_file():
        from groundret.models.checkpoint import read_checkpoint, reads_local_features

        raw = read_checkpoint(path)
        if reads_local_features(raw["config"]):  # its rows are variants (DML.__init__): searched as they are
            out["map_whitening"] = searched_whitening(_Variants, options.map_whitening)
        out.update(describe_projection(raw))
    return out


def describe_projection(raw: dict) -> dict:
    """Retrieval metadata of a projected model's raw checkpoint ({} for a full-embedding one)."""
    conf = raw.get("projection_config")
    if conf is None:
        return {}
    dims = sorted({int(e["dims"]) for e in conf["entries"].values()})
    return {"projection": {"format": conf["format"], "storage": conf["storage"], "scope": conf["scope"], "dims": dims}}


def options_from_meta(meta: dict) -> Options:
    """The ``Options`` a RETRIEVALS sidecar records (``describe``'s output); the fields it does
    not name keep their defaults."""
    given: dict[str, Any] = {}
    if meta.get("model"):
        given["model"] = Path(meta["model"])
    if meta.get("index"):
        given["index"] = str(meta["index"])
    if meta.get("regions") is not None:
        given["regions"] = int(meta["regions"])
    given["map_whitening"] = int(meta.get("map_whitening") or 0)  # files from before the option: none
    return Options(**given)


def ranking_inputs(options: dict | None = None) -> dict:
    """The options (fields of ``Options``; the rest at their defaults) that change a DML ranking
    besides the model file: a resumable stage's inputs beside the model's digest."""
    given = Options(**dict(options or {}))
    return {"map_whitening": int(given.map_whitening), "regions": given.regions}


def region_scale(loaded: Any, override: int | None) -> int:
    """The region scale a retrieval uses: ``override`` (--regions) where given, else the model's."""
    if override is not None:
        return int(override)
    conf = getattr(loaded.model, "conf", None)
    return int(getattr(conf, "regions", 0) or 0)


def searched_whitening(form: type, dims: int) -> int:
    """The map-whitening dims a ``_Vectors`` form is searched in under ``--map-whitening dims``:
    NetVLAD's variant rows carry their penalties and are searched as they are (0)."""
    return 0 if form is _Variants else int(dims)


class DML:
    """A DML model loaded once: ``encode_references(texture)`` and ``encode_queries(texture, ...)``."""

    def __init__(self, options: Options | None = None) -> None:
        from groundret.models.checkpoint import load_model

        self.options = options = options or Options()
        self.batch = int(options.batch_size or 256)
        if self.batch <= 0:
            raise InputError(None, f"--batch-size must be positive, got {self.batch}")
        self.loaded = load_model(_model_path(options))
        self.scale = 0
        if hasattr(self.loaded.model, "for_texture"):  # the cnn family (groundret.models.dense_cnn)
            self.scale = region_scale(self.loaded, options.regions)
            if self.scale < 0:
                raise InputError(None, f"--regions must not be negative, got {self.scale}")
        elif options.regions is not None:
            raise InputError(self.loaded.path, "--regions applies to cnn-family models (groundret train --backbone cnn) only")
        if options.map_whitening < 0:
            raise InputError(None, f"--map-whitening must not be negative, got {options.map_whitening}")
        self._whitenings: dict[int, tuple[Texture, Any]] = {}  # id(texture) -> (texture, its map's whitening)

    def vectors_for(self, texture: Texture) -> "_Vectors":
        loaded = self.loaded.for_texture(texture)
        form = _Regions if self.scale > 1 else _Variants if loaded.on_local_features else _Flat
        vectors = form(texture, loaded, self.batch, self.scale)
        dims = searched_whitening(form, self.options.map_whitening)
        if dims:
            held = self._whitenings.get(id(texture))
            if held is None or held[0] is not texture:
                held = self._whitenings[id(texture)] = (texture, vectors.fit_whitening(dims))
            vectors.whitening = held[1]
        return vectors

    def encode_references(self, texture: Texture) -> "References":
        """The reference side of one floor: its vectors (cached) in the index of ``options.index``,
        or, with ``options.index_uri``, that vector database's rows of the floor."""
        if self.options.index_uri is not None:
            from groundret.nn.vector_db import MapCollection

            vectors = self.vectors_for(texture)
            collection = MapCollection.open(self.options.index_uri, self.options.collection, self.collection_info(vectors))
            return engine_references(texture, vectors, collection)
        return self.vectors_for(texture).references(self.options.index)

    def collection_info(self, vectors: "_Vectors", index: str = "flat", nlist: int = 0, nprobe: int = 0) -> Any:
        """The ``vector_db.CollectionInfo`` of this model's vectors."""
        from groundret.nn.vector_db import CollectionInfo

        return CollectionInfo(model_sha256=self.loaded.digest, model=self.loaded.path.name, form=vectors.form,
                              rows_per_reference=vectors.rows_per_reference, dim=vectors.row_dim,
                              index=index, nlist=nlist, nprobe=nprobe,
                              map_whitening=searched_whitening(type(vectors), self.options.map_whitening))

    def reference_rows(self, texture: Texture, paths: list[str] | None = None) -> tuple["_Vectors", Any]:
        """The floor's vector form and its references' (of ``paths``, default all) (N, m, d)
        rows as stored (an array, or ``CodedVectors`` decoded a slice at a time)."""
        vectors = self.vectors_for(texture)
        return vectors, vectors.reference_rows(paths)

    def encode_queries(self, texture: Texture, queries: Sequence[str] | np.ndarray) -> np.ndarray:
        """Query vectors of ``queries``: image paths of ``texture`` (embedded through the cache),
        or (Q, H, W) uint8 gray images at the floor's resolution. (Q, D) for flat models, (Q, R, D)
        for region vectors."""
        vectors = self.vectors_for(texture)
        if isinstance(queries, np.ndarray):
            return vectors.of_images(queries)
        return vectors.of_paths(list(queries))


class References:
    """One floor's references as a model stores and searches them.

    ``search(queries, k) -> (dist (Q, k) float64, idx (Q, k) int64)``, best first (the order of
    ``Index.search``); ``distances(a, b) -> (P,)`` the embedding distance of reference pairs
    (``a`` taken as the query; region models: the whole images' vectors)."""

    def __init__(self, count: int, search: Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray]],
                 distances: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> None:
        self.count, self._search, self._distances = count, search, distances

    def __len__(self) -> int:
        return self.count

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        dist, idx = self._search(queries, min(int(k), self.count))
        return np.asarray(dist, np.float64), np.asarray(idx, np.int64)

    def distances(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self._distances(np.asarray(a, np.int64).ravel(), np.asarray(b, np.int64).ravel())


def _l2_rows(vectors: Callable[[], np.ndarray]) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Pair distances over the rows of ``vectors()`` (computed on first use, then kept)."""
    held: list[np.ndarray] = []

    def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        if not held:
            held.append(np.asarray(vectors()))
        rows = held[0]
        return np.sqrt(np.sum((np.asarray(rows[a], np.float64) - np.asarray(rows[b], np.float64)) ** 2, axis=1))

    return distances


class _Vectors:
    """How one floor's network makes vectors: references, queries from paths, queries from images.

    ``whitening`` (set by ``DML.vectors_for``): the map's ``whitening.MapWhitening``, which every
    reference and query row then goes through, or None (the rows as the model makes them)."""

    whitening: Any = None

    def __init__(self, texture: Texture, loaded: Any, batch: int, scale: int) -> None:
        self.texture, self.loaded, self.batch, self.scale = texture, loaded, batch, scale
        self.proj = None if loaded.projection is None else loaded.projection.for_texture(texture.name, loaded.path)
        self.storage = "float32" if loaded.projection is None else loaded.projection.storage

    @property
    def row_dim(self) -> int:
        """The dimension of one stored row: the whitening's, else the projection's, else the embedding's."""
        if self.whitening is not None:
            return int(self.whitening.dims)
        return int(self.proj.dims) if self.proj is not None else int(self.loaded.model.embedding_dim)

    def raw_reference_rows(self, paths: list[str] | None = None) -> Any:
        """(N, m, D) the references' (of ``paths``, default all) rows as the model stores them,
        before any whitening."""
        raise NotImplementedError

    def reference_rows(self, paths: list[str] | None = None) -> Any:
        """(N, m, d) the references' rows as searched: ``raw_reference_rows`` through the map's whitening."""
        return self.white(self.raw_reference_rows(paths))

    @property
    def engine_floor(self) -> str:
        """The floor's name in a vector database: the texture's, and its whitening's digest (rows
        of another whitening, say of the map before references were added, are another floor)."""
        return self.texture.name if self.whitening is None else f"{self.texture.name}@{self.whitening.digest[:16]}"

    def fit_whitening(self, dims: int) -> Any:
        """The map's ``MapWhitening`` of ``dims`` fitted on the raw rows of the references that
        ``whitening.fit_paths`` picks (cached), or None."""
        from groundret.cache import cached_arrays, make_key
        from groundret.data.images import digest_paths

        sample = map_whitening.fit_paths(list(self.texture.database.paths), self.rows_per_reference)
        key = make_key(kind="map-whitening", checkpoint=self.loaded.digest, texture=self.texture.map_fingerprint(),
                       paths=digest_paths(sample), form=self.form, scale=int(self.scale), dims=int(dims),
                       power=map_whitening.POWER, shrinkage=map_whitening.SHRINKAGE)

        def fit() -> dict[str, np.ndarray]:
            found = map_whitening.fit_map_whitening(self.raw_reference_rows(sample), dims)
            return {"none": np.zeros(0)} if found is None else found.arrays()

        arrays = cached_arrays("embeddings", key, fit)
        return None if "none" in arrays else map_whitening.MapWhitening.from_arrays(arrays)

    def white(self, rows: Any) -> Any:
        """``rows`` (..., D) through the map's whitening (an array in, an array out; lazily
        decoded rows such as ``CodedVectors`` in, ``WhitenedRows`` out), or as they are."""
        if self.whitening is None:
            return rows
        if isinstance(rows, np.ndarray):
            return self.whitening.apply(rows)
        return map_whitening.WhitenedRows(rows, self.whitening)

    def _held(self, rows: Any) -> Any:
        """Whitened reference rows held at the model's storage precision (a float16 model's in
        float16); rows whitened on reading, and unwhitened ones, as they are."""
        if self.whitening is not None and self.storage == "float16" and isinstance(rows, np.ndarray):
            return rows.astype(np.float16)
        return rows

    def _resized(self, images: np.ndarray) -> np.ndarray:
        """(Q, H, W) uint8 -> (Q, h, w) uint8 at the model's input size, as the image store."""
        import cv2

        w, h = self.loaded.input_size
        if len(images) == 0:
            return np.zeros((0, h, w), np.uint8)
        return np.stack([cv2.resize(np.ascontiguousarray(im), (w, h), interpolation=cv2.INTER_AREA) for im in images])

    def of_paths(self, paths: list[str]) -> np.ndarray:
        from groundret.retrieval.embed import embed_texture, projected_embeddings

        if self.proj is None:
            return embed_texture(self.texture, paths, self.loaded, self.batch)
        return projected_embeddings(self.texture, paths, self.loaded, self.batch)

    def _stored(self, blur_sigma: float = 0.0, paths: list[str] | None = None) -> np.ndarray:
        """The references' vectors (of ``paths``, default all) as the model stores them."""
        from groundret.retrieval.embed import embed_texture, projected_embeddings

        paths = list(self.texture.database.paths if paths is None else paths)
        if self.proj is None:
            return embed_texture(self.texture, paths, self.loaded, self.batch, blur_sigma=blur_sigma)
        return projected_embeddings(self.texture, paths, self.loaded, self.batch, blur_sigma=blur_sigma, store=True)


class _Flat(_Vectors):
    form = "flat"

    @property
    def rows_per_reference(self) -> int:
        return 1

    def raw_reference_rows(self, paths: list[str] | None = None) -> np.ndarray:
        return np.asarray(self._stored(paths=paths), np.float32)[:, None]

    def query_rows(self, queries: np.ndarray) -> np.ndarray:
        return np.asarray(queries, np.float32)[:, None]

    def references(self, index_name: str) -> References:
        from groundret.nn.index import build_stored_index

        refs = self._held(self.white(self._stored()))
        index = build_stored_index(index_name, refs, self.storage)
        return References(len(refs), index.search, _l2_rows(lambda: refs))

    def of_paths(self, paths: list[str]) -> np.ndarray:
        return self.white(super().of_paths(paths))

    def of_images(self, images: np.ndarray) -> np.ndarray:
        from groundret.retrieval.embed import embed_pixels

        out = embed_pixels(self.loaded.model, self._resized(images))
        return self.white(out if self.proj is None else np.asarray(self.proj.apply(out), np.float32))


class _Variants(_Vectors):
    """NetVLAD: every reference as V vectors ``[e, sqrt(penalty)]`` (``netvlad.augmented_references``)."""

    form = "variants"

    @property
    def rows_per_reference(self) -> int:
        return 1 + len(self.loaded.model.conf.reference_blur)

    @property
    def row_dim(self) -> int:
        return 1 + super().row_dim  # and the variant's penalty

    def _augmented(self, paths: list[str] | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        """(V N, D + 1) rows of the references (``paths``, default all), variant-major, their owners, and N."""
        from groundret.models.netvlad import augmented_references

        conf = self.loaded.model.conf
        variants = [self._stored(paths=paths)] + [self._stored(s, paths) for s in conf.reference_blur]
        penalty = self.proj.penalty if self.proj is not None and self.proj.penalty is not None else \
            self.loaded.model.head(self.texture.name, self.loaded.path).variant_penalty.numpy()
        rows, owner = augmented_references([np.asarray(v, np.float32) for v in variants], penalty)
        return rows, owner, len(variants[0])

    def reference_rows(self, paths: list[str] | None = None) -> np.ndarray:
        rows, _, n = self._augmented(paths)
        return np.ascontiguousarray(rows.reshape(-1, n, rows.shape[1]).transpose(1, 0, 2))

    def query_rows(self, queries: np.ndarray) -> np.ndarray:
        from groundret.models.netvlad import query_vectors

        return query_vectors(np.asarray(queries, np.float32))[:, None]

    def references(self, index_name: str) -> References:
        from groundret.models.netvlad import query_vectors
        from groundret.nn.index import build_stored_index

        conf = self.loaded.model.conf
        rows, owner, n = self._augmented()
        index = build_stored_index(index_name, rows, self.storage)
        dim = rows.shape[1] - 1

        def search(queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
            dist, idx = index.search(query_vectors(queries), min(len(rows), conf.variants * k))
            refs_i, refs_d = first_distinct(owner, idx, dist, k)
            return refs_d, refs_i

        def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            # the nearest of b's vectors (sharp and blurred, with their penalties), as a query sees it
            q = np.asarray(rows[a, :dim], np.float64)
            best = np.full(len(a), np.inf)
            for v in range(len(rows) // max(n, 1)):
                r = np.asarray(rows[v * n + b], np.float64)
                best = np.minimum(best, np.sum((q - r[:, :dim]) ** 2, axis=1) + r[:, dim] ** 2)
            return np.sqrt(best)

        return References(n, search, distances)

    def of_images(self, images: np.ndarray) -> np.ndarray:
        from groundret.models.local_features import Extractor, FeatureSet
        from groundret.models.netvlad import embed_descriptors, padded_descriptors

        conf = self.loaded.model.conf
        head = self.loaded.model.head(self.texture.name, self.loaded.path)
        extractor = Extractor(conf.feature())
        out = np.zeros((len(images), head.embedding_dim), np.float32)
        for i, image in enumerate(images):
            kp, desc = extractor(image)
            x, mask = padded_descriptors(FeatureSet(kp, desc, np.array([0, len(kp)], np.int64)), conf.descriptors)
            out[i] = embed_descriptors(head, x, mask)[0]
        return out if self.proj is None else np.asarray(self.proj.apply(out), np.float32)


class _Regions(_Vectors):
    """The cnn family's region vectors: (N, R, D), references ranked by their best pair."""

    form = "regions"

    @property
    def rows_per_reference(self) -> int:
        from groundret.models.dense_cnn import region_count

        return region_count(self.scale)

    def raw_reference_rows(self, paths: list[str] | None = None) -> Any:
        return self._regions(list(self.texture.database.paths if paths is None else paths), True)

    def query_rows(self, queries: np.ndarray) -> np.ndarray:
        return np.asarray(queries, np.float32)

    def _regions(self, paths: list[str], references: bool) -> np.ndarray:
        from groundret.retrieval.embed import compact_regions, embed_regions

        if self.proj is None:
            return embed_regions(self.texture, paths, self.loaded, self.scale, self.batch)
        return compact_regions(self.texture, paths, self.loaded, self.scale, self.batch, self.proj, references)

    def references(self, index_name: str) -> References:
        from groundret.nn.best_pair import RegionSearch
        from groundret.retrieval.embed import embed_texture

        stored = self._held(self.reference_rows())
        search = RegionSearch(stored, index_name, self.storage)

        def whole() -> np.ndarray:
            """The whole images' vectors: as searched where whitened, else the full ones (never
            the map's N x R full vectors)."""
            if self.whitening is not None or self.proj is None:
                return np.ascontiguousarray(np.asarray(stored[:, 0], np.float32))
            return embed_texture(self.texture, self.texture.database.paths, self.loaded, self.batch)

        def ranked(queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
            refs_i, refs_d = search.search(queries, k)
            return refs_d, refs_i

        return References(len(stored), ranked, _l2_rows(whole))

    def of_paths(self, paths: list[str]) -> np.ndarray:
        return self.white(self._regions(paths, False))

    def of_images(self, images: np.ndarray) -> np.ndarray:
        import torch

        from groundret.retrieval.embed import project_regions

        px = torch.from_numpy(self._resized(images)).float().div_(255.0)
        with torch.inference_mode():
            emb = self.loaded.model.region_embeddings(px[:, None], self.scale).numpy()
        return self.white(project_regions(emb, self.proj))


def engine_references(texture: Texture, vectors: _Vectors, collection: Any) -> References:
    """A floor's references in a vector database (``vector_db.MapCollection``), searched as
    in-process: the exact top k by best pair, ties to the lower reference index, found by a
    threshold search over the engine's per-vector neighbour lists.

    Each query vector asks the engine for its nearest rows (max(16, 2 (k + margin) / the query's
    vectors) of them, then four times as many for the vectors whose list still binds). A
    reference seen in a list has an upper bound on its best pair (its nearest row seen); the
    references whose bound is among the k + margin smallest are re-ranked by the exact float64
    best pair of their stored rows (a flat model's one pair; NetVLAD's penalties are a
    coordinate of the rows). A list binds while it ends nearer than the k-th of them and holds
    fewer than k + margin distinct references (``top_k`` says why that is enough). With the
    engine's exact ``flat`` index that is the top k of in-process search; the rows of the last
    references re-ranked are kept (``ROW_CACHE`` references), as a sequence's queries share most
    of their candidates.
    """
    from collections import OrderedDict

    from groundret.nn.index_base import RERANK_MARGIN
    from groundret.nn.vector_db import MAX_LIMIT as MAX_ROWS, row_ids

    names = {p: i for i, p in enumerate(texture.database.paths)}
    m = vectors.rows_per_reference
    floor = vectors.engine_floor
    owner = {int(r): i // m for i, r in enumerate(row_ids(floor, texture.database.paths, m))}
    stored = collection.complete_images(floor)
    missing = [p for p in names if p not in stored]
    if missing:
        raise InputError(collection.uri, f"collection {collection.name!r} lacks {len(missing)} of the {len(names)} references "
                                         f"of {texture.name} (first {missing[0]!r}); run groundret index again")
    cache: OrderedDict[int, np.ndarray] = OrderedDict()  # reference -> its (m, d) stored rows

    def stored_rows(refs: list[int]) -> np.ndarray:
        """(len(refs), m, d) float32 stored rows, from the cache where they are."""
        new = [r for r in refs if r not in cache]
        if new:
            got = collection.vectors_of(floor, [texture.database.paths[r] for r in new], m)
            for r, rows in zip(new, got):
                cache[r] = rows
        for r in refs:
            cache.move_to_end(r)
        while len(cache) > ROW_CACHE:
            cache.popitem(last=False)
        return np.stack([cache[r] for r in refs]) if refs else np.zeros((0, m, 0), np.float32)

    def best_pair(q: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """(m', d) query rows, (c, m, d) reference rows -> (c,) float64 best-pair L2 distances."""
        q64, r64 = np.asarray(q, np.float64), np.asarray(rows, np.float64).reshape(-1, rows.shape[-1])
        sq = (q64 * q64).sum(1)[:, None] + (r64 * r64).sum(1)[None, :] - 2.0 * (q64 @ r64.T)
        return np.sqrt(np.maximum(sq.reshape(len(q64), len(rows), m).min(axis=(0, 2)), 0.0))

    def top_k(q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """One query's (m', d) rows -> its k best references and their best pairs.

        A true top-k reference t is re-ranked: if the list of t's best-pair row holds that
        pair, fewer than k references are seen nearer, so t is within the cut; if not, that
        list ended nearer than t's best pair (it binds, and is deepened) or holds keep distinct
        references, all nearer than t (then t is not in the top k)."""
        total = len(names) * m
        keep = min(len(names), k + RERANK_MARGIN)
        deepest = min(total, MAX_ROWS, keep * m)  # keep * m rows hold keep distinct references
        limit = min(deepest, max(16, -(-2 * keep // len(q))))
        lists: list[list[tuple[int, float]]] = [[] for _ in range(len(q))]
        tau = np.zeros(len(q))       # each list's last squared distance: every row not in it is as far
        full = np.zeros(len(q), bool)  # the list holds every row, or keep distinct references
        exact: dict[int, float] = {}
        todo = list(range(len(q)))
        while True:
            for i, found in zip(todo, collection.search_rows(floor, q[todo], limit)):
                lists[i] = found
                tau[i] = found[-1][1] if found else np.inf
                full[i] = len(found) < limit or limit >= deepest or len({owner.get(row, -1) for row, _ in found}) >= keep
            seen: dict[int, float] = {}  # reference -> its nearest row seen (at least its best pair)
            for found in lists:
                for row, d in found:
                    ref = owner.get(row, -1)
                    if ref < 0:
                        raise InputError(collection.uri, f"collection {collection.name!r} holds a reference of {texture.name} "
                                                         "that is not in its map now: rebuild it (groundret index)")
                    if d < seen.get(ref, np.inf):
                        seen[ref] = d
            upper = sorted(seen.values())
            cut = upper[keep - 1] if len(upper) >= keep else np.inf
            want = sorted(r for r, d in seen.items() if d <= cut * (1 + 1e-5) and r not in exact)
            if want:
                for r, d in zip(want, best_pair(q, stored_rows(want))):
                    exact[r] = float(d)
            order = sorted(exact, key=lambda r: (exact[r], r))
            kth = exact[order[k - 1]] ** 2 if len(order) >= k else np.inf
            todo = [i for i in range(len(q)) if not full[i] and tau[i] <= kth * (1 + 1e-4) + 1e-9]
            if not todo:
                idx = np.array(order[:k], np.int64)
                return idx, np.array([exact[r] for r in idx], np.float64)
            limit = min(deepest, 4 * limit)

    def search(queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        rows = vectors.query_rows(queries)
        rows = rows.reshape(len(rows), rows.shape[1] if rows.ndim == 3 else 1, rows.shape[-1])
        k = max(0, min(int(k), len(names)))
        out_d, out_i = np.zeros((len(rows), k)), np.zeros((len(rows), k), np.int64)
        for qi in range(len(rows) if k else 0):
            out_i[qi], out_d[qi] = top_k(rows[qi], k)
        return out_d, out_i

    def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.array([best_pair(stored_rows([int(i)])[0], stored_rows([int(j)]))[0] for i, j in zip(a, b)])

    return References(len(names), search, distances)


def retrieve_texture(texture: Texture, sequences: list[ImageSequence], k: int, options: Options) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{sequence: (dist (Q, k) float64, idx (Q, k) int64)} of one floor's sequences."""
    dml = DML(options)
    refs = dml.encode_references(texture)
    return {seq.name: refs.search(dml.encode_queries(texture, list(seq.paths)), k) for seq in sequences}
