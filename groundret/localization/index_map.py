"""Stage: a map's stores (``groundret index``): its references' vectors in a vector database,
and their local features in an on-disk feature store.

Every reference of the selected floors is embedded by the DML model (the shipped one by
default) as the model stores it, and written to one collection of a Milvus database
(``groundret.nn.vector_db``): an embedded Milvus Lite file by default, or a Milvus server or
cluster where ``--uri`` is ``http://HOST:19530``. ``groundret retrieve --method dml --index-uri
URI`` then searches it and writes the same RETRIEVALS.tsv as in-process search.

With ``--feature-store DIR`` the references' local features, at every scale the localize
stage's tries use (``LocalizeConf.coarse`` and full resolution), go into an HDF5 feature store
(``groundret.models.feature_store``), which ``groundret localize --feature-store DIR`` reads a
query's candidates from.

Resumable: a rerun adds only the references whose rows are missing (a killed run leaves whole
batches behind it; an upsert of the same ids overwrites any partly written reference) and the
feature store's missing parts. A collection made by another model, vector form or size is
refused, with nothing written.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from groundret import parallel
from groundret.data.dataset import load_dataset, parse_name_list
from groundret.errors import InputError
from groundret.nn.vector_db import DEFAULT_COLLECTION, ENGINE_INDEXES, MapCollection, ivf_settings
from groundret.retrieval.whitening import DIMS as WHITENING_DIMS

ON_INTERRUPT = "the references written so far are kept; rerun the same command to add the rest"
WRITE_BATCH = 128  # references per insert


@dataclass(frozen=True)
class IndexConf:
    uri: str | None = None            # the vector database; None: none written
    feature_store: Path | None = None  # the feature store; None: none written
    feature: str = "sift"             # the localize stage's feature type (its default settings otherwise)
    model: Path | None = None         # None: the shipped default (retrieval.methods.dml.default_model)
    regions: int | None = None        # the cnn family's region scale; None: the model's own
    textures: tuple[str, ...] | None = None
    collection: str = DEFAULT_COLLECTION
    engine_index: str = "flat"        # ENGINE_INDEXES: exact FLAT, or IVF_FLAT (approximate)
    batch_size: int = 256
    map_whitening: int = WHITENING_DIMS  # the rows' map whitening (retrieve --map-whitening); 0: as the model makes them
    ray: parallel.RayConf = field(default_factory=parallel.RayConf)


def main(conf: IndexConf, data: Path) -> list[str]:
    """Write (or complete) the collection ``conf.collection`` at ``conf.uri`` and the feature
    store ``conf.feature_store``; returns what was written (the URI, the store folder)."""
    if conf.uri is None and conf.feature_store is None:
        raise InputError(None, "give --uri (a vector database) or --feature-store (a feature store), or both")
    if conf.engine_index not in ENGINE_INDEXES:
        raise InputError(None, f"--engine-index must be one of {', '.join(ENGINE_INDEXES)}, got {conf.engine_index!r}")
    dataset = load_dataset(data, list(conf.textures) if conf.textures else None)
    textures = list(dataset.textures.values())
    if not textures:
        raise InputError(data, "no texture to index")
    out = []
    with parallel.cluster(conf.ray) as pool:
        if conf.uri is not None:
            out.append(index_vectors(conf, textures, conf.uri, pool))
        if conf.feature_store is not None:
            out.append(str(store_features(conf, textures, Path(conf.feature_store), pool)))
    return out


@dataclass(frozen=True)
class StorePart:
    root: Path
    feature: Any
    texture: Any
    part: int


def store_part(job: StorePart) -> int:
    """A Ray task: one part of a texture's features extracted and written to the store."""
    from groundret.models.feature_store import FeatureStore

    return FeatureStore(job.root).write(job.feature, job.texture, parts=[job.part])


def store_features(conf: IndexConf, textures: list, root: Path, pool: Any = None) -> Path:
    """Every texture's reference features at the localize stage's scales into the store ``root``
    (a part a Ray task where ``pool`` is given)."""
    from groundret.localization.conf import make_conf
    from groundret.models.feature_store import FeatureStore

    lconf = make_conf({"feature": conf.feature}).check()
    store = FeatureStore(root)
    store.entries()  # a folder that is not a store is refused before anything is written
    for texture in textures:
        size = texture.image_size
        for level in (level for levels in lconf.tries(size) for level in levels):
            feature = level.reference_feature(size)

            def progress(done: int, total: int) -> None:
                print(f"groundret index: {texture.name}: features ({feature.name} x{feature.downscale:g}): part {done}/{total} "
                      "written", file=sys.stderr, flush=True)

            if pool is None:
                store.write(feature, texture, progress=progress)
            else:
                store.register(feature)
                missing = store.missing_parts(feature, texture)
                pool.map(store_part, [StorePart(root, feature, texture, p) for p in missing])
                progress(len(missing), len(missing))
    store.close()
    return root


@dataclass(frozen=True)
class EmbedBatch:
    texture: Any
    conf: IndexConf
    paths: list[str]


def embed_batch(batch: EmbedBatch) -> np.ndarray:
    """A Ray task: the (n, m, D) float32 rows of some references as the model stores them, before
    the map's whitening (which the driver fits once and applies: a task never reads the whole map)."""
    from groundret.retrieval.methods.dml import DML, Options

    dml = DML(Options(model=batch.conf.model, regions=batch.conf.regions, batch_size=batch.conf.batch_size, map_whitening=0))
    return np.asarray(dml.reference_rows(batch.texture, batch.paths)[1][:], np.float32)


def index_vectors(conf: IndexConf, textures: list, uri: str, pool: Any = None) -> str:
    """Every texture's reference vectors into the collection ``conf.collection`` at ``uri``
    (embedded a batch a Ray task where ``pool`` is given)."""
    from groundret.retrieval.methods.dml import DML, Options

    dml = DML(Options(model=conf.model, regions=conf.regions, batch_size=conf.batch_size, map_whitening=conf.map_whitening))
    first = dml.vectors_for(textures[0])  # every floor's vectors have its form, rows and size
    nlist = nprobe = 0
    if conf.engine_index == "ivf":
        nlist, nprobe = ivf_settings(sum(len(t.database) for t in textures) * first.rows_per_reference)
    want = dml.collection_info(first, conf.engine_index, nlist, nprobe)
    collection = MapCollection.open(uri, conf.collection, want, create=True)
    written = 0
    for texture in textures:
        vectors = dml.vectors_for(texture)
        floor = vectors.engine_floor  # the floor and its whitening: rows of another whitening are never topped up
        done = collection.complete_images(floor)
        paths = list(texture.database.paths)
        todo = [i for i, p in enumerate(paths) if p not in done]
        if not todo:
            continue
        poses = np.asarray(texture.database.poses, np.float64)
        batches = [np.asarray(todo[a:a + WRITE_BATCH], np.int64) for a in range(0, len(todo), WRITE_BATCH)]
        if pool is None:
            rows = vectors.reference_rows()
            embedded = (np.asarray(rows[pick], np.float32) for pick in batches)
        else:  # one Ray task a batch; the single process's rows, the batches written in their order
            raw = pool.map(embed_batch, [EmbedBatch(texture, conf, [paths[i] for i in pick]) for pick in batches])
            embedded = (np.asarray(vectors.white(got), np.float32) for got in raw)
        for a, (pick, got) in enumerate(zip(batches, embedded)):
            collection.write(floor, [paths[i] for i in pick], poses[pick], got)
            written += len(pick)
            print(f"groundret index: {texture.name}: {written}/{len(todo)} references written", file=sys.stderr, flush=True)
        collection.flush()
    collection.close()
    total = sum(len(t.database) for t in textures)
    print(f"groundret index: {conf.collection}: {written} references added, {total} of {len(textures)} floor(s) stored",
          file=sys.stderr)
    return str(uri)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    parser.add_argument("--uri", default=None,
                        help="the vector database to write: a Milvus Lite file (made if missing, e.g. maps.db) or a "
                             "Milvus server's http://HOST:19530 (default: none)")
    parser.add_argument("--feature-store", type=Path, default=None, metavar="DIR",
                        help="write the references' local features (the localize stage's, every scale it tries) "
                             "into this HDF5 feature store folder, for localize --feature-store (default: none)")
    parser.add_argument("--feature", default="sift", help="the feature store's local feature type (default sift)")
    parser.add_argument("--model", type=Path, default=None,
                        help="DML checkpoint (default: the shipped assets/models/dml_general_compact.pt)")
    parser.add_argument("--regions", type=int, default=None, metavar="N",
                        help="cnn-family models: the region scale, as retrieve --regions (default: the model's own)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")
    parser.add_argument("--collection", default=DEFAULT_COLLECTION, help=f"collection name (default {DEFAULT_COLLECTION})")
    parser.add_argument("--engine-index", choices=ENGINE_INDEXES, default="flat",
                        help="the engine's index of a new collection: flat (exact, the same top k as in-process "
                             "search) or ivf (IVF_FLAT, approximate; faster on large maps) (default flat)")
    parser.add_argument("--batch-size", type=int, default=256, help="images per forward pass when embedding (default 256)")
    parser.add_argument("--map-whitening", type=int, default=WHITENING_DIMS, metavar="DIMS",
                        help=f"store the vectors in each map's own whitening, as retrieve searches them (default {WHITENING_DIMS}; "
                             "0: as the model makes them, for retrieve --map-whitening 0)")
    parallel.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    conf = IndexConf(uri=args.uri, feature_store=args.feature_store, feature=args.feature, model=args.model,
                     regions=args.regions, textures=tuple(parse_name_list(args.textures) or ()) or None,
                     collection=args.collection, engine_index=args.engine_index, batch_size=args.batch_size,
                     map_whitening=args.map_whitening, ray=parallel.from_args(args))
    for written in main(conf, args.data):
        print(written)
    return 0
