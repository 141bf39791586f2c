"""RETRIEVALS.tsv (SPEC section 4): one row per retrieved reference, ranks from 1.

A sidecar ``RETRIEVALS.tsv.json`` records what made the file (method, k, model, options).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from groundret.errors import InputError
from groundret.io import atomic_write, atomic_write_json

HEADER = ("texture", "sequence", "query", "rank", "reference", "distance")


@dataclass
class QueryResult:
    """Ranked references of one query (best first) and their method-specific distances."""

    references: list[str]
    distances: np.ndarray  # (k,) float64


@dataclass
class Retrievals:
    """Parsed RETRIEVALS.tsv: ``blocks[(texture, sequence)][query] -> QueryResult`` (file order kept)."""

    method: str
    blocks: dict[tuple[str, str], dict[str, QueryResult]] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def k(self) -> int:
        return int(self.meta.get("k") or max((len(r.references) for b in self.blocks.values() for r in b.values()), default=0))

    def textures(self) -> list[str]:
        return list(dict.fromkeys(t for t, _ in self.blocks))

    def sequences(self, texture: str) -> list[str]:
        return [s for t, s in self.blocks if t == texture]

    def add(self, texture: str, sequence: str, query: str, references: list[str], distances: Iterable[float]) -> None:
        self.blocks.setdefault((texture, sequence), {})[query] = QueryResult(list(references), np.asarray(list(distances), dtype=np.float64))


def format_distance(d: float) -> str:
    return f"{d:.6g}"


def write_retrievals(path: str | Path, retrievals: Retrievals) -> Path:
    """Write the TSV and its sidecar atomically."""
    path = Path(path)
    with atomic_write(path) as handle:
        handle.write("\t".join(HEADER) + "\n")
        for (texture, sequence), block in retrievals.blocks.items():
            for query, result in block.items():
                for rank, (ref, dist) in enumerate(zip(result.references, result.distances), start=1):
                    handle.write(f"{texture}\t{sequence}\t{query}\t{rank}\t{ref}\t{format_distance(float(dist))}\n")
    meta = {"method": retrievals.method, **{k: v for k, v in retrievals.meta.items() if k != "method"}}
    atomic_write_json(sidecar_path(path), meta)
    return path


def sidecar_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".json")


def read_retrievals(path: str | Path) -> Retrievals:
    """Parse and check a RETRIEVALS.tsv; every problem is an InputError naming file and line."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(path, "not UTF-8 text", line=raw[: exc.start].count(b"\n") + 1) from None
    lines = text.splitlines()
    if not lines:
        raise InputError(path, "is empty; expected the header line " + "\\t".join(HEADER))
    if tuple(lines[0].split("\t")) != HEADER:
        raise InputError(path, "bad header; expected " + " ".join(HEADER) + " separated by tabs", line=1)
    meta: dict = {}
    side = sidecar_path(path)
    if side.exists():
        try:
            meta = json.loads(side.read_text(encoding="utf-8"))
            if not isinstance(meta, dict):
                raise ValueError
        except (ValueError, UnicodeDecodeError):
            raise InputError(side, "invalid JSON sidecar (expected an object)") from None
    method = str(meta.get("method") or path.stem)
    out = Retrievals(method=method, meta=meta, path=path)
    last_rank: dict[tuple[str, str, str], int] = {}
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cols = line.split("\t")
        if len(cols) != 6:
            raise InputError(path, f"expected 6 tab-separated columns, found {len(cols)}", line=lineno)
        texture, sequence, query, rank_text, ref, dist_text = cols
        try:
            rank = int(rank_text)
        except ValueError:
            raise InputError(path, f"rank {rank_text!r} is not an integer", line=lineno) from None
        try:
            dist = float(dist_text)
        except ValueError:
            raise InputError(path, f"distance {dist_text!r} is not a number", line=lineno) from None
        if not math.isfinite(dist):
            raise InputError(path, "distance is not finite", line=lineno)
        key = (texture, sequence, query)
        expected = last_rank.get(key, 0) + 1
        if rank != expected:
            what = "duplicate" if rank < expected else "missing"
            raise InputError(path, f"rank {rank} for query {query!r}: {what} rank (expected {expected}; ranks run 1, 2, ... per query)", line=lineno)
        last_rank[key] = rank
        block = out.blocks.setdefault((texture, sequence), {})
        result = block.get(query)
        if result is None:
            result = block[query] = QueryResult([], np.zeros(0))
        result.references.append(ref)
        result.distances = np.append(result.distances, dist)
    if not out.blocks:
        raise InputError(path, "has a header but no rows")
    return out


def check_against_dataset(retrievals: Retrievals, dataset) -> None:
    """Every texture, sequence, query and reference named must exist in ``dataset``."""
    path = retrievals.path
    for (texture, sequence), block in retrievals.blocks.items():
        if texture not in dataset.textures:
            raise InputError(path, f"names texture {texture!r}, which is not in {dataset.root}")
        tex = dataset.textures[texture]
        if sequence not in tex.sequences:
            raise InputError(path, f"names sequence {sequence!r}, which texture {texture!r} does not have")
        known_queries = set(tex.sequences[sequence].paths)
        known_refs = set(tex.database.paths)
        for query, result in block.items():
            if query not in known_queries:
                raise InputError(path, f"query {query!r} is not listed in {texture}/{sequence}.test")
            for ref in result.references:
                if ref not in known_refs:
                    raise InputError(path, f"reference {ref!r} is not in {texture}/database.txt")
