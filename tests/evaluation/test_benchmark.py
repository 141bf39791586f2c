"""`groundret benchmark` end to end on the tiny preset, and its resumability."""
from __future__ import annotations

import json

import pytest
from cli_runner import run_in_process

from groundret.evaluation.benchmark import dml_missing_heads, main as benchmark_main
from groundret.evaluation.benchmark_report import condition_table, sequence_rates
from groundret.retrieval.methods.dml import default_model


def _conf(**kw):
    conf = {"textures": ["carpet", "wood"], "sweep_features": ["orb", "sift"], "sweep_keypoints": [100, 200],
            "sweep_queries": 10, "timing_queries": 2, "k": 3, "imagenet_backbone": "smallcnn",
            "methods": ["bow", "imagenet", "random"]}  # dml has its own tests; the shipped model may be retrained meanwhile
    conf.update(kw)
    return conf


@pytest.mark.slow
def test_benchmark_tiny_end_to_end_and_resume(tiny_data, tmp_path):
    out = tmp_path / "bench"
    report = benchmark_main(_conf(), tiny_data, out)
    text = report.read_text()
    bench = json.loads((out / "benchmark.json").read_text())
    assert bench["k"] == 3
    assert {"bow", "bow+map", "random"} <= set(bench["retrieval"])
    # the re-ranked row is groundret map-rerank's re-ranking of the bow row
    from groundret.formats import read_retrievals
    from groundret.retrieval import map_rerank

    again = map_rerank.main(map_rerank.MapRerankConf(), tiny_data, out / "retrievals" / "bow.tsv", tmp_path / "again.tsv")
    assert (out / "retrievals" / "bow+map.tsv").read_bytes() == again.read_bytes()
    assert read_retrievals(again).method == "bow+map"
    assert any(label.startswith("imagenet (untrained") for label in bench["retrieval"])
    for name in ("all", "opencv", "all-faiss", "bow", "bow-faiss", "random"):  # no dml: bow takes its faiss row
        assert name in bench["localization"]
        loc = json.loads((out / "localization" / name / "localization.json").read_text())
        assert loc["pipeline"] == ("opencv" if name == "opencv" else "groundret")
        if name.endswith("-faiss"):
            assert loc["conf"]["matcher"] == "faiss"
        # Per condition: every test sequence of both textures, and the pooled rate.
        assert set(bench["localization"][name]["sequences"]) == {"test", "all"}
        assert bench["localization"][name]["time_ms_median"] is not None
    # The plain baseline localizes tiny's clean queries; BoW top-3 mostly holds an overlapping reference.
    assert bench["localization"]["opencv"]["sequences"]["all"] > 0.8
    assert bench["localization"]["bow"]["overlap_counts"]["hit"]["queries"] > 0
    assert "### Success rate per condition (%)" in text and "| OpenCV baseline, all references |" in text
    assert "total median (ms)" in text and "first query (ms)" in text and "Success given an overlapping candidate" in text
    # the whole-map fallback's count: none against all references, a number for a top k
    loc_table = text.split("## Localization\n\n", 1)[1].split("\n\n", 1)[0].splitlines()
    rows = {line.split(" | ")[0]: line for line in loc_table}
    assert loc_table[0].endswith("| queries | to the whole map |")
    assert rows["| all references"].endswith("| – |") and rows["| random top-k"].split(" | ")[-1].rstrip(" |").isdigit()
    # BoW clearly beats random (tiny maps: 16 references, so the margin is modest).
    assert bench["retrieval"]["bow"]["recall"]["0"] > bench["retrieval"]["random"]["recall"]["0"]
    assert "| bow |" in text and "R_0@3" in text and "## Localization" in text and "extraction (ms/image)" in text
    assert (out / "evaluation" / "recall_at_k.png").exists() and (out / "sweep" / "sweep.json").exists()
    tuned = json.loads((out / "sweep" / "sweep.json").read_text())["best"]
    assert set(tuned) == {"carpet", "wood"}

    # Second run: every stage is reused.
    benchmark_main(_conf(), tiny_data, out)
    again = json.loads((out / "benchmark.json").read_text())
    assert set(again["reused"]) == set(again["stage_seconds"])

    # A lost output re-runs its stage and those that read it, nothing else.
    (out / "retrievals" / "random.tsv").unlink()
    benchmark_main(_conf(), tiny_data, out)
    third = json.loads((out / "benchmark.json").read_text())
    rerun = set(third["stage_seconds"]) - set(third["reused"])
    # The seeded baseline rewrites the same bytes, so the stages reading it (keyed by its digest) are reused.
    assert rerun == {"retrieve-random"}
    assert "sweep-bow" in third["reused"] and "retrieve-bow" in third["reused"]


def test_benchmark_cli_errors(tiny_data, tmp_path):
    res = run_in_process("groundret", "benchmark", tiny_data, "--out", tmp_path / "b", "--bow-tuned", tmp_path / "missing.json")
    assert res.code == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "missing.json: tuned BoW settings file not found" in res.stderr
    assert not (tmp_path / "b").exists()


def test_condition_table_sums_over_textures():
    rep = {"textures": {"a": {"queries": 4, "successes": 3, "sequences": {"test": {"queries": 2, "successes": 2},
                                                                       "test_night": {"queries": 2, "successes": 1}}},
                        "b": {"queries": 2, "successes": 0, "sequences": {"test": {"queries": 2, "successes": 0}}}}}
    assert sequence_rates(rep) == {"test": 0.5, "test_night": 0.5, "all": 0.5}
    old = {"textures": {"a": {"queries": 4, "successes": 1}}}  # a localization.json from before per-sequence counts
    assert sequence_rates(old) == {"all": 0.25}
    text = condition_table({"opencv": rep, "all": old}, 9)
    assert text.splitlines()[0] == "| mode | test | test_night | all |"
    assert "| OpenCV baseline, all references | 50.0 | 50.0 | 50.0 |" in text and "| all references | – | – | 25.0 |" in text


def test_dml_heads_decide_whether_dml_runs(smallcnn_model):
    if not default_model().is_file():
        pytest.skip("no shipped DML model in this checkout")
    # the default is one model for every floor: it embeds any floor, whatever its name
    assert dml_missing_heads(default_model(), ["carpet", "moon", "ihc", "dock_3"]) == []
    models = default_model().parent
    assert dml_missing_heads(models / "dml_cnn_compact_demo.pt", ["carpet", "moon", "ihc"]) == ["moon", "ihc"]
    for per_texture in ("dml_netvlad_demo.pt", "dml_cnn_demo.pt", "dml_cnn_photos.pt"):  # a head / network a texture
        assert dml_missing_heads(models / per_texture, ["carpet", "moon"]) == (["carpet"] if "photos" in per_texture else ["moon"])
    assert dml_missing_heads(smallcnn_model, ["moon"]) == []  # an image CNN embeds any texture


@pytest.mark.slow
def test_benchmark_skips_dml_on_textures_without_heads(tiny_copy, tmp_path, run_cli):
    """A per-floor model without a network for a floor: the benchmark warns and skips dml there;
    the default, a model for every floor, runs dml on it."""
    per_floor = default_model().parent / "dml_cnn_compact_demo.pt"
    if not per_floor.is_file() or not default_model().is_file():
        pytest.skip("no shipped DML models in this checkout")
    (tiny_copy / "carpet").rename(tiny_copy / "moon")
    common = ["--textures", "moon", "--methods", "dml,bow,random", "--k", "3", "--sweep-features", "orb",
              "--sweep-keypoints", "100", "--sweep-queries", "5", "--timing-queries", "1", "--no-localization"]
    res = run_cli("groundret", "benchmark", tiny_copy, "--out", tmp_path / "b", *common, "--model", per_floor, timeout=600)
    assert res.code == 0, res.stderr
    warnings = [ln for ln in res.stderr.splitlines() if "warning" in ln and "DML" in ln]
    assert len(warnings) == 1 and "moon" in warnings[0] and "--model" in warnings[0]
    bench = json.loads((tmp_path / "b" / "benchmark.json").read_text())
    assert "dml" not in bench["retrieval"] and "bow" in bench["retrieval"]
    res = run_cli("groundret", "benchmark", tiny_copy, "--out", tmp_path / "d", *common, timeout=600)
    assert res.code == 0, res.stderr
    assert not [ln for ln in res.stderr.splitlines() if "warning" in ln and "DML" in ln]
    assert "dml" in json.loads((tmp_path / "d" / "benchmark.json").read_text())["retrieval"]


@pytest.mark.slow
def test_benchmark_killed_with_sigkill_resumes_from_finished_stages(tiny_data, tmp_path, run_cli, sigkill_cli_when):
    args = ["--textures", "carpet", "--methods", "bow,random", "--k", "3", "--sweep-features", "orb",
            "--sweep-keypoints", "100", "--sweep-queries", "5", "--timing-queries", "1"]
    clean = tmp_path / "clean"
    assert run_cli("groundret", "benchmark", tiny_data, "--out", clean, *args, timeout=600).code == 0
    out = tmp_path / "killed"
    stages = out / "stages"
    sigkill_cli_when(["benchmark", tiny_data, "--out", out, *args], lambda: stages.is_dir() and any(stages.glob("*.json")))
    done_before = {p.stem for p in stages.glob("*.json")}
    assert done_before and not (out / "report.md").exists()
    assert run_cli("groundret", "benchmark", tiny_data, "--out", out, *args, timeout=600).code == 0
    resumed = json.loads((out / "benchmark.json").read_text())
    assert done_before <= set(resumed["reused"])  # finished stages were not redone
    reference = json.loads((clean / "benchmark.json").read_text())
    assert resumed["retrieval"] == reference["retrieval"]  # and the result is the uninterrupted one
