"""Candidate fusion: the top k of several retrieval methods, interleaved into one list.

Used by ``groundret localize --retrievals A.tsv --retrievals B.tsv --rerank``: the candidates
a query is matched against are rank 1 of A, rank 1 of B, rank 2 of A, ... with repeats dropped,
so a reference either method ranks high is verified. Two methods fail on different queries
(a learned embedding and Bag-of-Words look at different evidence), so the union misses fewer.
"""
from __future__ import annotations

from typing import Sequence

from groundret.errors import InputError
from groundret.formats import Retrievals


def interleave(retrievals: Sequence[Retrievals], k: int) -> Retrievals:
    """The top ``k`` of each of ``retrievals`` interleaved rank by rank, repeats dropped.

    Every file must hold the same (texture, sequence, query) rows; the queries come in the
    first file's order. The fused "distances" are the fused ranks (1, 2, ...): the methods'
    own distances are not comparable. A single input is returned cut to its top ``k``.
    """
    if k <= 0:
        raise InputError(None, f"--k must be a positive integer, got {k}")
    if not retrievals:
        return Retrievals(method="fused", meta={"k": 0})
    first = retrievals[0]
    fused = Retrievals(method="+".join(r.method for r in retrievals),
                       meta={"k": k * len(retrievals), "fused_from": [str(r.path) for r in retrievals]})
    for other in retrievals[1:]:
        for key, block in first.blocks.items():
            theirs = other.blocks.get(key, {})
            missing = [q for q in block if q not in theirs]
            if missing:
                raise InputError(other.path, f"has no rows for query {missing[0]!r} of {key[0]}/{key[1]} "
                                             f"(in {first.path}): fused retrievals must cover the same queries")
    for key, block in first.blocks.items():
        for query in block:
            lists = [r.blocks[key][query].references[:k] for r in retrievals]
            merged: dict[str, None] = {}
            for rank in range(k):
                for refs in lists:
                    if rank < len(refs):
                        merged.setdefault(refs[rank], None)
            fused.add(key[0], key[1], query, list(merged), [float(i + 1) for i in range(len(merged))])
    return fused
