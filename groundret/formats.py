"""The files stages hand to each other (SPEC section 4): one reader and one writer each.

- RETRIEVALS.tsv: one row per retrieved reference, ranks from 1; a sidecar
  ``RETRIEVALS.tsv.json`` records what made the file (method, k, model, options);
- poses.tsv: one row per localized query (position and orientation of its image centre);
- details.tsv: one row per localized query (counts, failure reason, step timings, 3x3 pose);
- localization.json: the localize stage's summary per texture.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from groundret.errors import InputError
from groundret.io import atomic_write, atomic_write_json, read_text_lines

HEADER = ("texture", "sequence", "query", "rank", "reference", "distance")  # RETRIEVALS.tsv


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
    lines = read_text_lines(path)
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


# ----------------------------------------------------------------------------- localization
QueryKey = tuple[str, str, str]  # (texture, sequence, query)

# Per-query timing steps of localize: details.tsv's ``<step>_ms`` columns and the keys of
# localization.json's ``time_ms`` and ``time_ms_median``.
LOCALIZE_STEPS = ("features", "matching", "voting", "ransac", "total")

POSES_HEADER = ("texture", "sequence", "query", "success", "x_px", "y_px", "theta_deg",
                "translation_error_mm", "rotation_error_deg")
POSES_DIGITS = (4, 4, 5, 5, 5)  # decimals written in x_px ... rotation_error_deg

DETAILS_HEADER = ("texture", "sequence", "query", "status", "reason", "candidates", "query_keypoints",
                  "matches", "votes", "inliers", *(f"{s}_ms" for s in LOCALIZE_STEPS), "pose")


@dataclass(frozen=True)
class PoseRow:
    """One row of poses.tsv after its key; NaN where a cell is empty (no pose, or no ground truth)."""

    success: bool
    x_px: float = math.nan
    y_px: float = math.nan
    theta_deg: float = math.nan
    translation_error_mm: float = math.nan
    rotation_error_deg: float = math.nan

    @property
    def has_pose(self) -> bool:
        return math.isfinite(self.x_px) and math.isfinite(self.y_px) and math.isfinite(self.theta_deg)

    def numbers(self) -> tuple[float, float, float, float, float]:
        return (self.x_px, self.y_px, self.theta_deg, self.translation_error_mm, self.rotation_error_deg)


def write_poses(path: str | Path, rows: Iterable[tuple[QueryKey, PoseRow]]) -> Path:
    """Write poses.tsv atomically, rows in the order given."""
    path = Path(path)
    with atomic_write(path) as handle:
        handle.write("\t".join(POSES_HEADER) + "\n")
        for (texture, sequence, query), row in rows:
            cells = ("" if math.isnan(v) else f"{v:.{d}f}" for v, d in zip(row.numbers(), POSES_DIGITS))
            handle.write("\t".join((texture, sequence, query, str(int(row.success)), *cells)) + "\n")
    return path


def _number_or_nan(text: str, path: Path, line: int, column: str) -> float:
    text = text.strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise InputError(path, f"column {column} is not a number: {text!r}", line) from None


def read_poses(path: str | Path) -> dict[QueryKey, PoseRow]:
    """Parse poses.tsv (the header line may be missing; cells are stripped); problems are
    InputErrors naming file and line."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file not found (a localization folder holds poses.tsv)")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise InputError(path, "not UTF-8 text") from None
    out: dict[QueryKey, PoseRow] = {}
    start = 1 if lines and lines[0].split("\t")[0].strip() == "texture" else 0
    if start and tuple(c.strip() for c in lines[0].split("\t")) != POSES_HEADER:
        raise InputError(path, "bad header; expected " + " ".join(POSES_HEADER) + " separated by tabs", 1)
    for lineno, line in enumerate(lines[start:], start=start + 1):
        if not line.strip():
            continue
        cols = line.split("\t")
        if len(cols) != len(POSES_HEADER):
            raise InputError(path, f"expected {len(POSES_HEADER)} tab-separated columns, found {len(cols)}", lineno)
        if cols[3].strip() not in ("0", "1"):
            raise InputError(path, f"success must be 0 or 1, found {cols[3]!r}", lineno)
        nums = [_number_or_nan(c, path, lineno, POSES_HEADER[4 + i]) for i, c in enumerate(cols[4:])]
        out[(cols[0], cols[1], cols[2])] = PoseRow(cols[3].strip() == "1", *nums)
    return out


@dataclass
class DetailRow:
    """One row of details.tsv after its key: how localizing one query went."""

    reason: str                  # "" when a pose was found
    candidates: int              # candidate references
    query_keypoints: int
    matches: int                 # matches passing the ratio test
    votes: int                   # matches in the winning voting neighbourhood
    inliers: int
    times_ms: dict[str, float]   # LOCALIZE_STEPS -> ms
    pose: np.ndarray | None      # (3, 3) image -> map

    @property
    def status(self) -> str:
        return "failed" if self.pose is None else "ok"


def write_details(path: str | Path, rows: Iterable[tuple[QueryKey, DetailRow]]) -> Path:
    """Write details.tsv atomically, rows in the order given."""
    path = Path(path)
    with atomic_write(path) as handle:
        handle.write("\t".join(DETAILS_HEADER) + "\n")
        for (texture, sequence, query), row in rows:
            pose = "" if row.pose is None else " ".join(f"{v:.10g}" for v in row.pose.reshape(9))
            cells = (texture, sequence, query, row.status, row.reason,
                     *(str(n) for n in (row.candidates, row.query_keypoints, row.matches, row.votes, row.inliers)),
                     *(f"{row.times_ms[s]:.3f}" for s in LOCALIZE_STEPS), pose)
            handle.write("\t".join(cells) + "\n")
    return path


def read_details(path: str | Path) -> dict[QueryKey, DetailRow]:
    """Parse details.tsv; every problem is an InputError naming file and line."""
    path = Path(path)
    lines = read_text_lines(path)
    if not lines or tuple(lines[0].split("\t")) != DETAILS_HEADER:
        raise InputError(path, "bad header; expected " + " ".join(DETAILS_HEADER) + " separated by tabs", line=1)
    out: dict[QueryKey, DetailRow] = {}
    steps = len(LOCALIZE_STEPS)
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cols = line.split("\t")
        if len(cols) != len(DETAILS_HEADER):
            raise InputError(path, f"expected {len(DETAILS_HEADER)} tab-separated columns, found {len(cols)}", line=lineno)
        texture, sequence, query, status, reason = cols[:5]
        try:
            counts = [int(c) for c in cols[5:10]]
            times = {s: float(c) for s, c in zip(LOCALIZE_STEPS, cols[10:10 + steps])}
        except ValueError:
            raise InputError(path, "a count or time column is not a number", line=lineno) from None
        pose = None
        if cols[-1]:
            try:
                pose = np.array([float(v) for v in cols[-1].split()]).reshape(3, 3)
            except ValueError:
                raise InputError(path, "pose must be 9 numbers separated by spaces", line=lineno) from None
        row = DetailRow(reason, *counts, times, pose)
        if status != row.status:
            raise InputError(path, f"status {status!r} does not agree with the pose column", line=lineno)
        out[(texture, sequence, query)] = row
    return out


def write_localization_summary(path: str | Path, summary: dict) -> Path:
    """Write localization.json atomically."""
    return atomic_write_json(path, summary)


def read_localization_summary(path: str | Path) -> dict:
    """Parse localization.json; a missing file, bad JSON or a non-object is an InputError."""
    path = Path(path)
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except (ValueError, UnicodeDecodeError):
        raise InputError(path, "invalid JSON") from None
    if not isinstance(summary, dict):
        raise InputError(path, "expected a JSON object")
    return summary
