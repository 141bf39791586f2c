"""Stage: map-consistent re-ranking of a retrieval (``groundret map-rerank``).

The references of a map have known poses, so the candidates a query's retrieval returns can be
checked against each other: references that really overlap the query overlap one another on the
map, while a false match lands alone somewhere else. This stage reads a RETRIEVALS.tsv of any
method and, per query:

1. lets the top ``anchors`` candidates vote for *places*: greedily, the candidate whose map
   neighbours (references whose footprints overlap its own) among the remaining top candidates
   carry the most rank weight (1/rank) anchors a place, and those neighbours are its members;
2. puts each place's centre at the rank-weighted mean of its members' image centres and lists
   the place's references: its members in retrieval order, then, where at least ``agree``
   candidates make the place, every map reference whose centre lies within ``reach`` footprint
   diagonals of the centre, nearest first (two W x H footprints can overlap only when their
   centres are less than one diagonal apart);
3. writes the first ``keep`` candidates of the retrieval as they were, then deals the remaining
   slots to the places by highest averages (the next slot goes to the place of largest
   support / (slots it has + 1)), each place giving its next reference not yet listed, and
   finally the rest of the retrieval in its order.

It needs the reference poses only (never a query's pose), so it runs on real queries. The
distances it writes are the new ranks (1, 2, ...), as ``fusion.interleave`` does: a reference
the map adds has no distance of the method's own.
"""
from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from groundret.errors import InputError
from groundret.formats import Retrievals, check_against_dataset, read_retrievals, write_retrievals

SUFFIX = "+map"  # a re-ranked retrieval's method (and, in groundret paper, its name): "<method>+map"


@dataclass(frozen=True)
class MapRerankConf:
    """anchors: how many of a query's top candidates vote for places. keep: how many of the
    retrieval's first candidates stay first whatever the vote (a hedge for a query whose top
    candidates agree on a wrong place). reach: the radius around a place's centre that its
    references are drawn from, in footprint diagonals. agree: how many candidates a place needs
    before its map references are added (a place of one candidate is no agreement: it keeps its
    own slot only)."""

    anchors: int = 10
    keep: int = 0
    reach: float = 1.0
    agree: int = 3

    def check(self) -> "MapRerankConf":
        if self.anchors < 1:
            raise InputError(None, f"--anchors must be a positive integer, got {self.anchors}")
        if self.keep < 0:
            raise InputError(None, f"--keep must be 0 or more, got {self.keep}")
        if self.agree < 1:
            raise InputError(None, f"--agree must be a positive integer, got {self.agree}")
        if not self.reach > 0:
            raise InputError(None, f"--reach must be positive, got {self.reach:g}")
        return self


@dataclass
class MapGeometry:
    """What the re-ranking knows of one texture's map.

    Attributes:
        centres: (R, 2) map coordinates of the reference image centres.
        neighbours: (R, R) CSR of reference-reference overlaps (only pairs with overlap > 0).
        diagonal: the footprint diagonal in map pixels.
    """

    centres: np.ndarray
    neighbours: object
    diagonal: float
    _tree: object = field(default=None, repr=False)

    @classmethod
    def of_texture(cls, poses: np.ndarray, image_size: tuple[int, int]) -> "MapGeometry":
        from groundret.geometry.overlap import centres, overlap_matrix

        poses = np.asarray(poses, np.float64).reshape(-1, 3, 3)
        scale = np.sqrt(np.abs(np.linalg.det(poses[:, :2, :2]))) if len(poses) else np.ones(0)
        diagonal = float(np.hypot(*image_size) * (np.median(scale) if len(scale) else 1.0))
        return cls(centres(poses, image_size), overlap_matrix(poses, poses, image_size).tocsr(), diagonal)

    def tree(self):
        """A k-d tree over ``centres``, built on first use."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.centres)
        return self._tree


def places(top: np.ndarray, geometry: MapGeometry) -> list[tuple[float, list[int], np.ndarray]]:
    """The places the top candidates vote for, strongest first.

    Args:
        top: (A,) reference indices, best first.
    Returns:
        [(support, members, centre)]: support the members' summed rank weights 1/rank, members
        reference indices in retrieval order, centre (2,) their rank-weighted mean centre.
    """
    top = np.asarray(top, np.int64)
    if not len(top):
        return []
    weight = 1.0 / np.arange(1, len(top) + 1)
    adjacent = geometry.neighbours[top][:, top].toarray() > 0
    np.fill_diagonal(adjacent, True)
    left = np.ones(len(top), bool)
    out = []
    while left.any():
        support = (adjacent & left[None, :]) @ (weight * left)
        support[~left] = -1.0
        anchor = int(np.argmax(support))  # the first of equal supports: the better rank
        members = np.flatnonzero(adjacent[anchor] & left)
        w = weight[members]
        centre = (geometry.centres[top[members]] * w[:, None]).sum(0) / w.sum()
        out.append((float(w.sum()), [int(r) for r in top[members]], centre))
        left[members] = False
    return out


def rerank_query(candidates: Sequence[int], geometry: MapGeometry, k: int, conf: MapRerankConf) -> list[int]:
    """One query's re-ranked list (module docstring, steps 1-3).

    Args:
        candidates: reference indices of the retrieval, best first (no repeats).
        k: how many the list must hold at least where the map has them (more come after: the
            rest of ``candidates``).
    Returns:
        reference indices, best first, no repeats: ``candidates``' first ``keep``, the places'
        references up to ``k``, then the rest of ``candidates``.
    """
    candidates = [int(c) for c in candidates]
    if not candidates:
        return []
    chosen: dict[int, None] = dict.fromkeys(candidates[: conf.keep])
    voted = places(np.asarray(candidates[: conf.anchors]), geometry)
    lists = []
    for _, members, centre in voted:
        if len(members) < conf.agree:  # too few candidates agree on it: its own members only
            lists.append(members)
            continue
        near = geometry.tree().query_ball_point(centre, conf.reach * geometry.diagonal)
        near = np.sort(np.asarray(near, np.int64))  # equal distances: the map's order
        order = near[np.argsort(np.linalg.norm(geometry.centres[near] - centre, axis=1), kind="stable")]
        lists.append(members + [int(r) for r in order])
    taken = [0] * len(voted)
    position = [0] * len(voted)
    while len(chosen) < k:
        best = -1
        for p, refs in enumerate(lists):
            while position[p] < len(refs) and refs[position[p]] in chosen:
                position[p] += 1
            if position[p] < len(refs) and (best < 0 or voted[p][0] / (taken[p] + 1) > voted[best][0] / (taken[best] + 1)):
                best = p
        if best < 0:
            break
        chosen[lists[best][position[best]]] = None
        taken[best] += 1
    for c in candidates:
        chosen.setdefault(c, None)
    return list(chosen)


def rerank(retrievals: Retrievals, dataset, k: int | None, conf: MapRerankConf) -> Retrievals:
    """Every query of ``retrievals`` (checked against ``dataset``) re-ranked on its texture's map,
    cut to ``k`` (None: the file's k)."""
    conf.check()
    k = int(k or retrievals.k)
    if k <= 0:
        raise InputError(retrievals.path, "has no retrieved references (k = 0)" if not retrievals.k
                         else f"--k must be a positive integer, got {k}")
    label = retrievals.meta.get("label")
    # "source": the input's sidecar, so a one-image retrieval can redo both steps (MapReranked)
    source = {**retrievals.meta, "method": retrievals.method, "k": retrievals.k}
    out = Retrievals(method=f"{retrievals.method}{SUFFIX}",
                     meta={"k": k, "reranked_from": str(retrievals.path), "map_rerank": asdict(conf), "source": source,
                           **({"label": f"{label} + map"} if label else {})})
    maps: dict[str, tuple[MapGeometry, dict[str, int]]] = {}  # per texture: its geometry, path -> index
    for (texture, sequence), block in retrievals.blocks.items():
        tex = dataset.textures[texture]
        if texture not in maps:
            maps[texture] = (MapGeometry.of_texture(tex.database.poses, tex.image_size),
                             {p: i for i, p in enumerate(tex.database.paths)})
        geometry, index = maps[texture]
        for query, result in block.items():
            refs = rerank_query([index[r] for r in result.references], geometry, k, conf)[:k]
            out.add(texture, sequence, query, [tex.database.paths[r] for r in refs], [float(i + 1) for i in range(len(refs))])
    return out


class MapReranked:
    """A one-image retrieval re-ranked on the map as this stage re-ranks a file: the inner
    retrieval's top ``candidates`` (the input file's k), re-ranked, cut to k. The distances are
    the new ranks, as in the file. ``inner`` is a ``registry.TextureRetriever`` (or another
    ``MapReranked``) of one texture."""

    def __init__(self, inner, conf: MapRerankConf, candidates: int) -> None:
        self.inner, self.conf, self.candidates = inner, conf.check(), int(candidates)
        self.texture = inner.texture
        self.geometry = MapGeometry.of_texture(self.texture.database.poses, self.texture.image_size)

    def __len__(self) -> int:
        return len(self.inner)

    def retrieve(self, image: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(ranks (k,) float64: 1, 2, ..., indices (k,) int64 into ``texture.database``), best first."""
        if int(k) <= 0:
            raise InputError(None, f"k must be positive, got {k}")
        _, ranked = self.inner.retrieve(image, max(self.candidates, 1))
        refs = np.asarray(rerank_query(ranked, self.geometry, int(k), self.conf)[:int(k)], np.int64)
        return np.arange(1, len(refs) + 1, dtype=np.float64), refs

    def reference_distances(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The inner method's distances (a re-ranking has no distance of its own between two references)."""
        return self.inner.reference_distances(a, b)


# ----------------------------------------------------------------------------- stage
def stage(name: str, data: Path, source: Path, out: Path, inputs: dict, k: int | None = None, key_name: str | None = None):
    """The resumable stage ``rerank-<name>`` (``groundret.stages``) of the pipelines that re-rank
    their retrievals (``groundret paper``, ``groundret benchmark``, ``groundviz demo``): ``source``
    re-ranked with the default settings into ``out``, keyed by the caller's ``inputs`` (dataset
    fingerprint, ...), ``k``, the source's digest (taken when the stage comes up: an earlier stage
    writes the file) and the settings."""
    from groundret.cache import file_digest
    from groundret.stages import Stage

    conf = MapRerankConf()
    key = {**inputs, "k": k, "file": lambda: file_digest(source) if Path(source).is_file() else None, "settings": asdict(conf)}
    return Stage(f"rerank-{name}", [out], key, lambda: main(conf, data, source, out, k), key_name)


def main(conf: MapRerankConf, data: Path, retrievals: Path, out: Path, k: int | None = None) -> Path:
    """Re-rank ``retrievals`` on the maps of ``data`` and write ``out`` (RETRIEVALS.tsv and its
    sidecar, atomically). Returns ``out``."""
    from groundret.data.dataset import load_dataset

    conf.check()
    if k is not None and k <= 0:
        raise InputError(None, f"--k must be a positive integer, got {k}")
    parsed = read_retrievals(retrievals)
    dataset = load_dataset(data, parsed.textures() or None, check_images=False)
    check_against_dataset(parsed, dataset)
    return write_retrievals(out, rerank(parsed, dataset, k, conf))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = MapRerankConf()
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout): the reference poses of each map")
    parser.add_argument("retrievals", type=Path, metavar="RETRIEVALS.tsv", help="a retrieval of any method")
    parser.add_argument("--out", type=Path, required=True, help="the re-ranked RETRIEVALS.tsv")
    parser.add_argument("--k", type=int, default=None, help="references per query written (default: the input's k)")
    parser.add_argument("--anchors", type=int, default=defaults.anchors,
                        help=f"top candidates that vote for places (default {defaults.anchors})")
    parser.add_argument("--keep", type=int, default=defaults.keep,
                        help=f"first candidates kept first whatever the vote (default {defaults.keep})")
    parser.add_argument("--agree", type=int, default=defaults.agree,
                        help=f"candidates a place needs before its map neighbours are added (default {defaults.agree})")
    parser.add_argument("--reach", type=float, default=defaults.reach,
                        help=f"radius around a place's centre, in footprint diagonals (default {defaults.reach:g})")


def run(args: argparse.Namespace) -> int:
    path = main(MapRerankConf(args.anchors, args.keep, args.reach, args.agree), args.data, args.retrievals, args.out, args.k)
    print(path)
    return 0
