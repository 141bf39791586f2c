"""Stage: a dataset's reference vectors into a vector database (``groundret index``).

Every reference of the selected floors is embedded by the DML model (the shipped one by
default) as the model stores it, and written to one collection of a Milvus database
(``groundret.nn.vector_db``): an embedded Milvus Lite file by default, or a Milvus server or
cluster where ``--uri`` is ``http://HOST:19530``. ``groundret retrieve --method dml --index-uri
URI`` then searches it and writes the same RETRIEVALS.tsv as in-process search.

Resumable: a rerun adds only the references whose rows are missing (a killed run leaves whole
batches behind it; an upsert of the same ids overwrites any partly written reference). A
collection made by another model, vector form or size is refused, with nothing written.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundret.data.dataset import load_dataset, parse_name_list
from groundret.errors import InputError
from groundret.nn.vector_db import DEFAULT_COLLECTION, ENGINE_INDEXES, MapCollection, ivf_settings

ON_INTERRUPT = "the references written so far are kept; rerun the same command to add the rest"
WRITE_BATCH = 128  # references per insert


@dataclass(frozen=True)
class IndexConf:
    model: Path | None = None         # None: the shipped default (retrieval.methods.dml.default_model)
    regions: int | None = None        # the cnn family's region scale; None: the model's own
    textures: tuple[str, ...] | None = None
    collection: str = DEFAULT_COLLECTION
    engine_index: str = "flat"        # ENGINE_INDEXES: exact FLAT, or IVF_FLAT (approximate)
    batch_size: int = 256


def main(conf: IndexConf, data: Path, uri: str) -> str:
    """Write (or complete) the collection ``conf.collection`` at ``uri``; returns ``uri``."""
    from groundret.retrieval.methods.dml import DML, Options

    if conf.engine_index not in ENGINE_INDEXES:
        raise InputError(None, f"--engine-index must be one of {', '.join(ENGINE_INDEXES)}, got {conf.engine_index!r}")
    dataset = load_dataset(data, list(conf.textures) if conf.textures else None)
    textures = list(dataset.textures.values())
    if not textures:
        raise InputError(data, "no texture to index")
    dml = DML(Options(model=conf.model, regions=conf.regions, batch_size=conf.batch_size))
    forms = {t.name: dml.vectors_for(t) for t in textures}
    first = forms[textures[0].name]
    nlist = nprobe = 0
    if conf.engine_index == "ivf":
        nlist, nprobe = ivf_settings(sum(len(t.database) for t in textures) * first.rows_per_reference)
    want = dml.collection_info(first, conf.engine_index, nlist, nprobe)
    collection = MapCollection.open(uri, conf.collection, want, create=True)
    written = 0
    for texture in textures:
        done = collection.complete_images(texture.name)
        paths = list(texture.database.paths)
        todo = [i for i, p in enumerate(paths) if p not in done]
        if not todo:
            continue
        vectors, rows = dml.reference_rows(texture)
        poses = np.asarray(texture.database.poses, np.float64)
        for a in range(0, len(todo), WRITE_BATCH):
            pick = np.asarray(todo[a:a + WRITE_BATCH], np.int64)
            collection.write(texture.name, [paths[i] for i in pick], poses[pick], np.asarray(rows[pick], np.float32))
            written += len(pick)
            print(f"groundret index: {texture.name}: {a + len(pick)}/{len(todo)} references written", file=sys.stderr, flush=True)
        collection.flush()
    total = sum(len(t.database) for t in textures)
    print(f"groundret index: {conf.collection}: {written} references added, {total} of {len(textures)} floor(s) stored",
          file=sys.stderr)
    return str(uri)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    parser.add_argument("--uri", required=True,
                        help="the vector database: a Milvus Lite file (made if missing, e.g. maps.db) or a Milvus "
                             "server's http://HOST:19530")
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


def run(args: argparse.Namespace) -> int:
    conf = IndexConf(model=args.model, regions=args.regions, textures=tuple(parse_name_list(args.textures) or ()) or None,
                     collection=args.collection, engine_index=args.engine_index, batch_size=args.batch_size)
    print(main(conf, args.data, args.uri))
    return 0
