"""A map's reference vectors in Milvus: embedded Milvus Lite from a local file, or a Milvus
server or cluster at ``http://HOST:19530``, reached by the same client and the same code.

One collection holds the maps of many floors, one row per reference vector:

* ``id``: a 63-bit hash of (texture, image, row), so a rerun writes the same rows again;
* ``texture``, ``image``: the floor and the reference image (its path in the dataset);
* ``row``: which of the reference's m vectors (m = 1, the regions R of the cnn family, or the
  NetVLAD variants V); ``x``, ``y``, ``theta``: the reference's pose (map px, degrees);
* ``vector``: the vector as the model stores it (a compact model's reconstruction, float32).

Each floor is a partition of the collection (``partition_of``), and a search reads only its
floor's. The collection's properties keep what made it (``CollectionInfo``: the model's SHA-256,
its vector form, m and the dimension); a model that does not match is refused, never searched. The engine's own index is ``FLAT`` (exact) by default or ``IVF_FLAT``
(approximate, ``nlist`` cells of which ``nprobe`` are scanned per query; measure its recall
against exact search before using it, ``benchmarks/bench_vector_db.py``).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from groundret.errors import InputError

DEFAULT_COLLECTION = "groundret_maps"
ENGINE_INDEXES = ("flat", "ivf")
# Milvus' largest top k of one search
MAX_LIMIT = 16384
INFO_VERSION = 1
INFO_PROPERTY = "groundret.collection_info"  # the collection property that keeps CollectionInfo


@dataclass(frozen=True)
class CollectionInfo:
    """What made a collection's vectors; kept as JSON in its description."""

    model_sha256: str
    model: str          # the file's name, for messages
    form: str           # "flat", "variants" or "regions"
    rows_per_reference: int
    dim: int
    index: str = "flat"  # ENGINE_INDEXES
    nlist: int = 0
    nprobe: int = 0
    map_whitening: int = 0  # the rows' map whitening (retrieval.whitening) dims; 0: as the model made them
    version: int = INFO_VERSION

    def check_same(self, other: "CollectionInfo", where: str) -> None:
        """InputError unless ``other`` (the model now asked for) made vectors like these."""
        if (self.model_sha256, self.form, self.rows_per_reference, self.dim, self.map_whitening) != \
                (other.model_sha256, other.form, other.rows_per_reference, other.dim, other.map_whitening):
            raise InputError(where, f"this collection was built by model {self.model} (sha256 {self.model_sha256[:12]}, "
                                    f"{self.form}, {self.rows_per_reference} vectors of {self.dim} a reference, map whitening "
                                    f"{self.map_whitening}), not by {other.model} (sha256 {other.model_sha256[:12]}, {other.form}, "
                                    f"{other.rows_per_reference} of {other.dim}, map whitening {other.map_whitening}); build another collection (groundret index --collection NAME)")


def is_server_uri(uri: str) -> bool:
    return str(uri).startswith(("http://", "https://", "tcp://", "grpc://"))


def row_ids(texture: str, images: Iterable[str], rows: int) -> np.ndarray:
    """(len(images) * rows,) int64 ids: image-major, row-minor."""
    out = []
    for image in images:
        for j in range(rows):
            h = hashlib.blake2b(f"{texture}\0{image}\0{j}".encode(), digest_size=8).digest()
            out.append(int.from_bytes(h, "little") & ((1 << 63) - 1))
    return np.asarray(out, np.int64)


def partition_of(texture: str) -> str:
    """A floor's partition name (Milvus allows letters, digits and underscores only)."""
    return "floor_" + hashlib.blake2b(texture.encode(), digest_size=12).hexdigest()


def _quoted(value: str) -> str:
    return json.dumps(str(value))  # a Milvus filter string literal (double quotes, escapes)


def connect(uri: str, create: bool = False) -> Any:
    """A ``MilvusClient`` for ``uri``: a local Milvus Lite file (made only where ``create``) or a
    server. One InputError line where it cannot be reached or opened."""
    import logging

    from pymilvus import MilvusClient

    # pymilvus and Milvus Lite log every failure on their own; the caller's one line says what went wrong
    for name in ("pymilvus", "milvus_lite"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    where = str(uri)
    if not is_server_uri(where):
        path = Path(where)
        if not path.exists() and not create:
            raise InputError(path, "no such vector database (make one with groundret index DATA --uri FILE)")
        if path.exists() and path.is_file():
            raise InputError(path, "not a Milvus Lite database (a file, where Milvus Lite keeps a folder)")
        if path.parent and not path.parent.exists():
            raise InputError(path, "its folder does not exist")
        if _locked_elsewhere(path):
            raise InputError(path, "in use by another process (Milvus Lite opens a database from one process at a "
                                   "time; a Milvus server serves many)")
    try:
        return MilvusClient(uri=where, timeout=10)
    except Exception as exc:  # pymilvus raises MilvusException, grpc errors, OSError, ValueError
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(where, f"cannot reach Milvus ({reason[:200]})") from None


def _locked_elsewhere(path: Path) -> bool:
    """Whether another process holds Milvus Lite's lock on the database folder ``path``."""
    import fcntl
    import os

    from milvus_lite.db import LOCK_FILENAME
    from milvus_lite.server_manager import server_manager_instance

    lock = path / LOCK_FILENAME
    if not lock.exists() or str(path.resolve()) in getattr(server_manager_instance, "_servers", {}):
        return False
    fd = os.open(lock, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


class MapCollection:
    """One collection of a vector database: write references' rows, search a floor's."""

    def __init__(self, client: Any, name: str, uri: str) -> None:
        self.client, self.name, self.uri = client, name, str(uri)
        self._info: CollectionInfo | None = None  # read once: a collection's CollectionInfo never changes

    def close(self) -> None:
        """Close the client; a Milvus Lite database is released for other processes."""
        self.client.close()
        if not is_server_uri(self.uri):
            from milvus_lite.server_manager import server_manager_instance

            server_manager_instance.release_server(self.uri)

    # ------------------------------------------------------------------ making
    @classmethod
    def open(cls, uri: str, name: str = DEFAULT_COLLECTION, want: CollectionInfo | None = None,
             create: bool = False) -> "MapCollection":
        """The collection ``name`` at ``uri``, checked against ``want`` (refused if another model
        made it); made with ``want``'s settings where ``create`` and it does not exist."""
        client = connect(uri, create=create)
        out = cls(client, name, uri)
        if not client.has_collection(name):
            if not create:
                raise InputError(uri, f"no collection {name!r} (build it with groundret index DATA --uri {uri})")
            if want is None:
                raise ValueError("creating a collection needs its CollectionInfo")
            out._create(want)
        elif want is not None:
            out.info().check_same(want, f"{uri} collection {name}")
        client.load_collection(name)
        return out

    def _create(self, info: CollectionInfo) -> None:
        from pymilvus import DataType

        schema = self.client.create_schema(auto_id=False)
        schema.add_field("id", DataType.INT64, is_primary=True)
        schema.add_field("texture", DataType.VARCHAR, max_length=512)
        schema.add_field("image", DataType.VARCHAR, max_length=2048)
        schema.add_field("row", DataType.INT64)
        for f in ("x", "y", "theta"):
            schema.add_field(f, DataType.DOUBLE)
        schema.add_field("vector", DataType.FLOAT_VECTOR, dim=int(info.dim))
        params = self.client.prepare_index_params()
        if info.index == "flat":
            params.add_index(field_name="vector", index_type="FLAT", metric_type="L2")
        else:
            params.add_index(field_name="vector", index_type="IVF_FLAT", metric_type="L2", params={"nlist": int(info.nlist)})
        self.client.create_collection(self.name, schema=schema, index_params=params,
                                      properties={INFO_PROPERTY: json.dumps(asdict(info))})

    def info(self) -> CollectionInfo:
        if self._info is not None:
            return self._info
        desc = (self.client.describe_collection(self.name).get("properties") or {}).get(INFO_PROPERTY) or ""
        try:
            got = json.loads(desc)
            self._info = CollectionInfo(**{k: got[k] for k in CollectionInfo.__dataclass_fields__ if k in got})
        except (ValueError, TypeError, KeyError):
            raise InputError(self.uri, f"collection {self.name!r} was not made by groundret index") from None
        return self._info

    # ------------------------------------------------------------------ writing
    def complete_images(self, texture: str) -> set[str]:
        """The images of ``texture`` whose every row is stored."""
        rows = self.info().rows_per_reference
        counts: dict[str, int] = {}
        if not self.client.has_partition(self.name, partition_of(texture)):
            return set()
        for rec in self._query(f"texture == {_quoted(texture)}", ["image"], partition=partition_of(texture)):
            counts[rec["image"]] = counts.get(rec["image"], 0) + 1
        return {im for im, c in counts.items() if c >= rows}

    def _query(self, filt: str, fields: list[str], ids: list[int] | None = None, partition: str | None = None) -> list[dict]:
        """Every record matching ``filt`` (or the ``ids``), in pages (Milvus caps one query)."""
        out: list[dict] = []
        parts = None if partition is None else [partition]
        if ids is not None:
            for a in range(0, len(ids), MAX_LIMIT):
                out += self.client.get(self.name, ids=[int(i) for i in ids[a:a + MAX_LIMIT]], output_fields=fields,
                                       partition_names=parts)
            return out
        offset = 0
        while True:
            page = self.client.query(self.name, filter=filt, output_fields=fields, limit=MAX_LIMIT, offset=offset,
                                     partition_names=parts)
            out += page
            if len(page) < MAX_LIMIT:
                return out
            offset += len(page)

    def write(self, texture: str, images: list[str], poses: np.ndarray, vectors: np.ndarray) -> None:
        """Store references ``images`` of ``texture`` with their (n, 3, 3) ``poses`` and (n, m, d)
        ``vectors`` (upserted: a reference written before is overwritten, never doubled)."""
        n, m, _ = vectors.shape
        ids = row_ids(texture, images, m)
        theta = np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
        records = []
        for i, image in enumerate(images):
            for j in range(m):
                records.append({"id": int(ids[i * m + j]), "texture": texture, "image": image, "row": j,
                                "x": float(poses[i, 0, 2]), "y": float(poses[i, 1, 2]), "theta": float(theta[i]),
                                "vector": np.asarray(vectors[i, j], np.float32).tolist()})
        if records:
            part = partition_of(texture)
            if not self.client.has_partition(self.name, part):
                self.client.create_partition(self.name, part)
            self.client.upsert(self.name, records, partition_name=part)

    def flush(self) -> None:
        if hasattr(self.client, "flush"):
            self.client.flush(self.name)

    # ------------------------------------------------------------------ searching
    def search_rows(self, texture: str, queries: np.ndarray, limit: int) -> list[list[tuple[int, float]]]:
        """For each (Q, d) query vector its ``limit`` nearest rows of ``texture``'s partition:
        [(row id, squared L2 distance)], nearest first (``row_ids`` names the rows)."""
        info = self.info()
        limit = max(1, min(int(limit), MAX_LIMIT))
        params = {"params": {"nprobe": int(info.nprobe)}} if info.index == "ivf" else {}
        out: list[list[tuple[int, float]]] = []
        q = np.ascontiguousarray(queries, np.float32)
        for a in range(0, len(q), 16):
            hits = self.client.search(self.name, data=q[a:a + 16].tolist(), limit=limit, search_params=params,
                                      partition_names=[partition_of(texture)], output_fields=[])
            out += [[(int(h["id"]), float(h["distance"])) for h in row] for row in hits]
        return out

    def vectors_of(self, texture: str, images: list[str], rows: int) -> np.ndarray:
        """(len(images), rows, d) float32: the stored rows of those references."""
        ids = row_ids(texture, images, rows)
        got = {int(r["id"]): r["vector"] for r in self._query("", ["vector"], ids=list(ids), partition=partition_of(texture))}
        missing = [images[i // rows] for i, j in enumerate(ids) if int(j) not in got]
        if missing:
            raise InputError(self.uri, f"collection {self.name!r} lacks reference {missing[0]!r} of {texture} "
                                       "(run groundret index again)")
        return np.asarray([got[int(j)] for j in ids], np.float32).reshape(len(images), rows, -1)


def ivf_settings(rows: int) -> tuple[int, int]:
    """(nlist, nprobe) of the IVF index for ``rows`` vectors: 4 sqrt(rows) cells (at least 1), of
    which 1/8 are scanned (at least 16, at most all)."""
    nlist = max(1, int(4 * math.sqrt(max(rows, 1))))
    return nlist, min(nlist, max(16, nlist // 8))
