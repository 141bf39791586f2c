"""`groundret evaluate`: report.json exactly as SPEC section 4, several files, CLI errors."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_runner import CliResult, run_in_process

from groundret.data.dataset import load_dataset
from groundret.geometry.overlap import overlap_shapely
from groundret.formats import Retrievals, write_retrievals

SPEC_TEXTURE_KEYS = {"queries", "recall", "failures", "correct_below_40", "available_below_40",
                     "correct_at_least_40", "available_at_least_40"}


def _cli(*args: str) -> CliResult:
    return run_in_process("groundret", *args)


def _oracle_file(data: Path, out: Path, k: int, method: str = "oracle") -> Path:
    """Retrievals by a known rule: each query's references by true overlap (best first), then the rest."""
    ds = load_dataset(data)
    r = Retrievals(method=method, meta={"k": k})
    for tex in ds.textures.values():
        for name in tex.test_sequences:
            seq = tex.sequences[name]
            dense = overlap_shapely(seq.poses, tex.database.poses, tex.image_size)
            for qi, q in enumerate(seq.paths):
                order = sorted(range(len(tex.database)), key=lambda j: (-dense[qi, j], j))[:k]
                r.add(tex.name, name, q, [tex.database.paths[j] for j in order], [1 - dense[qi, j] for j in order])
    return write_retrievals(out, r)


def _literal(data: Path, tsv_rows: dict, k: int) -> dict:
    """The SPEC numbers of one texture by loops over queries and references (shapely overlaps)."""
    out = {}
    ds = load_dataset(data)
    for tex in ds.textures.values():
        num = {x: 0 for x in (0, 20, 40, 60, 80)}
        den = {x: 0 for x in (0, 20, 40, 60, 80)}
        failures = queries = 0
        band = {"below_40": [0, 0], "at_least_40": [0, 0]}  # [correct, available]: the paper's 40 % split
        for name in tex.test_sequences:
            seq = tex.sequences[name]
            dense = overlap_shapely(seq.poses, tex.database.poses, tex.image_size)
            for qi, q in enumerate(seq.paths):
                queries += 1
                top = set(tsv_rows[(tex.name, name, q)][:k])
                o = {ref: dense[qi, j] for j, ref in enumerate(tex.database.paths)}
                for x in num:
                    good = {ref for ref, v in o.items() if (v > 0 if x == 0 else v >= x / 100)}
                    if good:
                        num[x] += len(top & good)
                        den[x] += min(k, len(good))
                failures += not any(o[ref] > 0 for ref in top)
                for key, inside in (("below_40", lambda v: 0 < v < 0.4), ("at_least_40", lambda v: v >= 0.4)):
                    good = {ref for ref, v in o.items() if inside(v)}
                    band[key][0] += len(top & good)
                    band[key][1] += min(k, len(good))
        out[tex.name] = {"queries": queries, "failures": failures,
                         "recall": {str(x): (num[x] / den[x] if den[x] else None) for x in num},
                         **{f"{w}_{key}": band[key][i] for key in band for i, w in enumerate(("correct", "available"))}}
    return out


def _rows(tsv: Path) -> dict:
    rows: dict = {}
    for line in tsv.read_text().splitlines()[1:]:
        t, s, q, rank, ref, _ = line.split("\t")
        rows.setdefault((t, s, q), []).append(ref)
    return rows


def test_report_json_is_the_spec_shape_and_values(tiny_data, tmp_path):
    from groundret.retrieval import retrieve

    tsv = tmp_path / "random.tsv"
    retrieve.main({"method": "random", "k": 4, "textures": None, "sequence": None, "options": {"seed": 3}}, tiny_data, tsv)
    res = _cli("evaluate", tiny_data, tsv, "--out", tmp_path / "ev")
    assert res.code == 0, res.stderr
    report = json.loads((tmp_path / "ev" / "report.json").read_text())
    assert list(report) == ["method", "k", "thresholds", "textures", "mean"]
    assert report["method"] == "random" and report["k"] == 4 and report["thresholds"] == [0, 20, 40, 60, 80]
    assert set(report["mean"]) == {"recall", "failures"}
    assert set(report["mean"]["recall"]) == {"0", "20", "40", "60", "80"}
    want = _literal(tiny_data, _rows(tsv), 4)
    assert set(report["textures"]) == set(want)
    for name, t in report["textures"].items():
        assert set(t) == SPEC_TEXTURE_KEYS
        assert t["queries"] == want[name]["queries"] and t["failures"] == want[name]["failures"]
        for x, v in want[name]["recall"].items():
            assert (t["recall"][x] is None) == (v is None)
            if v is not None:
                assert t["recall"][x] == pytest.approx(v, abs=1e-12)
        for key in ("correct_below_40", "available_below_40", "correct_at_least_40", "available_at_least_40"):
            assert t[key] == want[name][key], (name, key)
        assert t["correct_at_least_40"] <= t["available_at_least_40"]
        if t["recall"]["40"] is not None:  # correct/available at >= 40 % is R_40@k by definition
            assert t["correct_at_least_40"] / t["available_at_least_40"] == pytest.approx(t["recall"]["40"])
    vals = [t["recall"]["0"] for t in report["textures"].values() if t["recall"]["0"] is not None]
    assert report["mean"]["recall"]["0"] == pytest.approx(np.mean(vals))
    assert report["mean"]["failures"] == sum(t["failures"] for t in report["textures"].values())
    for png in ("recall_at_k.png", "below_above_40.png"):
        assert (tmp_path / "ev" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "R_0@4" in (tmp_path / "ev" / "report.md").read_text()


def test_oracle_scores_one_and_comparison_of_several(tiny_data, tmp_path):
    k = 3
    oracle = _oracle_file(tiny_data, tmp_path / "oracle.tsv", k)
    other = _oracle_file(tiny_data, tmp_path / "oracle2.tsv", k)  # same method name twice: labels by file
    res = _cli("evaluate", tiny_data, oracle, other, "--out", tmp_path / "ev", "--no-plots")
    assert res.code == 0, res.stderr
    comp = json.loads((tmp_path / "ev" / "comparison.json").read_text())
    assert comp["methods"] == ["oracle (oracle)", "oracle (oracle2)"]
    for label in comp["methods"]:
        rep = comp["reports"][label]
        for t in rep["textures"].values():
            # Perfect ranking: R_x@k = 1 wherever defined, no failures unless a query overlaps nothing.
            assert all(v is None or v == pytest.approx(1.0) for v in t["recall"].values())
            assert t["recall"]["0"] == pytest.approx(1.0) and t["failures"] == 0  # every query overlaps some reference
    assert (tmp_path / "ev" / "oracle_oracle" / "report.json").exists()
    md = (tmp_path / "ev" / "report.md").read_text()
    assert "| oracle (oracle) | 100.0 |" in md


@pytest.mark.parametrize("content,needle", [
    ("texture\tsequence\tquery\trank\treference\tdistance\nwood\ttest\tnope.png\t1\tdatabase/x.png\t0.1\n", "is not listed"),
    ("bad header\n", "bad header"),
    ("texture\tsequence\tquery\trank\treference\tdistance\nwood\ttest\ta\t2\tb\t0.1\n", "missing rank"),
])
def test_cli_errors_exit_2_with_one_line(tiny_data, tmp_path, content, needle):
    tsv = tmp_path / "bad.tsv"
    tsv.write_text(content)
    out = tmp_path / "ev"
    res = _cli("evaluate", tiny_data, tsv, "--out", out)
    assert res.code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "bad.tsv" in lines[0], res.stderr
    assert not out.exists()  # no partial output


def test_missing_file_and_bad_k(tiny_data, tmp_path):
    res = _cli("evaluate", tiny_data, tmp_path / "none.tsv", "--out", tmp_path / "ev")
    assert res.code == 2 and "file not found" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    tsv = _oracle_file(tiny_data, tmp_path / "o.tsv", 2)
    res = _cli("evaluate", tiny_data, tsv, "--out", tmp_path / "ev", "--k", "0")
    assert res.code == 2 and "--k" in res.stderr


def test_sequence_without_poses_is_not_scored(tiny_copy, tmp_path):
    tsv = _oracle_file(tiny_copy, tmp_path / "o.tsv", 2)
    for tex in tiny_copy.iterdir():
        (tex / "test.txt").unlink()
    res = _cli("evaluate", tiny_copy, tsv, "--out", tmp_path / "ev")
    assert res.code == 2 and "nothing to score" in res.stderr
