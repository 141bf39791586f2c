"""Candidate fusion (``groundret.retrieval.fusion``) against a literal loop, and through
``groundret localize`` with two ``--retrievals`` files."""
from __future__ import annotations

import json

import numpy as np
import pytest

from groundret.errors import InputError
from groundret.formats import Retrievals, read_retrievals
from groundret.retrieval.fusion import interleave


def _random_retrievals(rng: np.random.Generator, method: str, queries: list[str], n_refs: int, k: int) -> Retrievals:
    r = Retrievals(method=method)
    for q in queries:
        refs = [f"database/{i:06d}.png" for i in rng.permutation(n_refs)[:k]]
        r.add("carpet", "test", q, refs, np.sort(rng.random(k)))
    return r


def test_interleave_matches_a_literal_loop():
    rng = np.random.default_rng(0)
    queries = [f"test/{i:06d}.png" for i in range(20)]
    runs = [_random_retrievals(rng, m, queries, 12, 8) for m in ("dml", "bow", "random")]
    for k in (1, 3, 8):
        fused = interleave(runs, k)
        assert fused.method == "dml+bow+random" and fused.k == 3 * k
        for q in queries:
            want: list[str] = []
            for rank in range(k):
                for r in runs:
                    ref = r.blocks[("carpet", "test")][q].references[rank]
                    if ref not in want:
                        want.append(ref)
            got = fused.blocks[("carpet", "test")][q]
            assert got.references == want
            assert list(got.distances) == list(range(1, len(want) + 1))  # ranks: the methods' distances don't compare
    one = interleave(runs[:1], 2).blocks[("carpet", "test")][queries[0]]
    assert one.references == runs[0].blocks[("carpet", "test")][queries[0]].references[:2]


def test_interleave_of_nothing_is_empty_and_mismatched_queries_are_refused(tmp_path):
    assert interleave([], 5).blocks == {}
    rng = np.random.default_rng(1)
    a = _random_retrievals(rng, "dml", ["test/000000.png", "test/000001.png"], 6, 3)
    b = _random_retrievals(rng, "bow", ["test/000000.png"], 6, 3)
    b.path = tmp_path / "bow.tsv"
    with pytest.raises(InputError, match="no rows for query 'test/000001.png'"):
        interleave([a, b], 3)
    with pytest.raises(InputError, match="--k"):
        interleave([a, a], 0)


def test_localize_reranks_the_union_of_two_methods(tiny_data, run_cli, tmp_path):
    """Two --retrievals files: every query is matched against the union of their top k, and
    reranked.tsv orders exactly that union."""
    files = {}
    for method, extra in (("bow", []), ("random", ["--seed", "5"])):
        files[method] = tmp_path / f"{method}.tsv"
        res = run_cli("groundret", "retrieve", tiny_data, "--method", method, *extra, "--textures", "carpet",
                      "--k", "3", "--out", files[method])
        assert res.code == 0, res.stderr
    out = tmp_path / "loc"
    res = run_cli("groundret", "localize", tiny_data, "--retrievals", files["bow"], "--retrievals", files["random"],
                  "--k", "3", "--rerank", "--max-queries", "4", "--out", out)
    assert res.code == 0, res.stderr
    assert "fewer than k" not in res.stderr
    report = json.loads((out / "localization.json").read_text())
    assert report["retrievals"]["method"] == "bow+random" and report["k"] == 6
    reranked, bow, rnd = (read_retrievals(p) for p in (out / "reranked.tsv", files["bow"], files["random"]))
    block = reranked.blocks[("carpet", "test")]
    assert len(block) == 4
    for query, result in block.items():
        union = set(bow.blocks[("carpet", "test")][query].references) | set(rnd.blocks[("carpet", "test")][query].references)
        assert sorted(result.references) == sorted(union)
    bad = run_cli("groundret", "localize", tiny_data, "--retrievals", files["bow"], "--retrievals", tmp_path / "missing.tsv",
                  "--k", "3", "--out", tmp_path / "bad")
    bad.assert_input_error("missing.tsv")
    assert not (tmp_path / "bad" / "localization.json").exists()
