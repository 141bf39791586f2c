"""``groundret paper``: end to end on tiny, bad input, and resumption after SIGKILL at three stages."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

PAPER = ["--textures", "carpet", "--k", "5", "--families", "sift_netvlad,cnn,smallcnn", "--family-steps", "1",
         "--sweep-features", "sift", "--sweep-keypoints", "150", "--sweep-queries", "6", "--geo-soft", "1,2",
         "--geo-weights", "0,1", "--loc-queries", "2"]
BASE_METHODS = ("dml", "dml-cnn", "dml-smallcnn", "bow", "bow-geo", "random")
# every retrieval but random's is also re-ranked on the map (the default --map-rerank)
METHODS = (*BASE_METHODS, *(f"{m}+map" for m in BASE_METHODS if m != "random"))
# the default --localize: NetVLAD's and the cnn family's top k both, the cnn's re-ranked on the map too
LOCALIZED = ("all", "dml", "dml-cnn", "dml-cnn+map", "bow")


def _check_outputs(out: Path) -> None:
    from groundret.evaluation.paper_report import THRESHOLDS
    from groundret.markdown import percent

    md = (out / "results.paper.md").read_text()
    summary = json.loads((out / "paper.json").read_text())
    for method in METHODS:
        rep = json.loads((out / "retrieval" / method / "report.json").read_text())
        assert rep["k"] == 5 and set(rep["textures"]) == {"carpet"}  # SPEC section 4
        assert set(rep["mean"]["recall"]) == {"0", "20", "40", "60", "80"} and "failures" in rep["mean"]
        # the summary and the table quote this run's own evaluation of the method
        m = rep["mean"]
        assert summary["retrieval"][method] == {"recall": m["recall"], "failures": m["failures"]}, method
        assert " | ".join([percent(m["recall"][str(x)]) for x in THRESHOLDS] + [str(m["failures"])]) + " |" in md, method
    for mode in LOCALIZED:
        loc = json.loads((out / "localization" / mode / "localization.json").read_text())
        assert loc["textures"]["carpet"]["queries"] > 0
        mean = loc["mean"]
        assert f"| {percent(mean['success_rate'])} | {mean['time_ms']['matching']:.1f} | " in md, mode
    for png in ("recall_at_k.png", "below_above_40.png"):
        assert (out / "evaluation" / png).stat().st_size > 0
    for text in ("55.7", "22.7", "286.47", "15.25", "Cut from the paper's scale", "Peak memory", "improved BoW",
                 "DML (cnn, trained here, compact): top 5", "DML (NetVLAD over SIFT, trained here): top 5",
                 "DML (cnn, trained here, compact), re-ranked on the map: top 5",
                 "improved BoW (soft assignment + angle vote, tuned), re-ranked on the map |",
                 f"Compact rows: `dml-cnn` searched the output of `groundret project {out / 'models' / 'cnn.pt'} DATA --dims 320"):
        assert text in md, text
    from groundret.models.checkpoint import load_model

    # the cnn family's retrieval searched its compact form (the default --compact), of the shipped default's kind
    assert load_model(out / "models" / "cnn_compact.pt").projection.storage == "pq"
    assert load_model(out / "models" / "cnn.pt").projection is None
    for family in ("sift_netvlad", "cnn", "smallcnn"):  # every card names the command that trained it
        card = json.loads((out / "models" / f"{family}.json").read_text())
        assert card["command"] == f"groundret paper (family {family})", card["command"]
    assert summary["wall_s"] > 0 and summary["peak_rss_mb"] > 0 and set(summary["retrieval"]) == set(METHODS)


@pytest.fixture(scope="module")
def paper_run(tiny_data, tmp_path_factory, torch_threads):
    """One uninterrupted ``groundret paper`` run on tiny: (its output folder, which the end-to-end
    test goes on changing, and its reports as they were when it finished)."""
    from cli_runner import run_in_process

    out = tmp_path_factory.mktemp("paper") / "paper"
    # the session's cache, as every test's (a module fixture runs before the per-test one that sets it)
    res = run_in_process("groundret", "paper", tiny_data, "--out", out, *PAPER,
                         env={"GROUNDRET_CACHE": str(tmp_path_factory.getbasetemp() / "cache"), "GROUNDRET_CACHE_MAX_GB": "1000"},
                         torch_threads=torch_threads)
    assert res.code == 0, res.stderr
    reports = {("retrieval", m): json.loads((out / "retrieval" / m / "report.json").read_text()) for m in METHODS}
    reports.update({("localization", mode): json.loads((out / "localization" / mode / "localization.json").read_text())
                    for mode in LOCALIZED})
    return out, reports


def test_paper_end_to_end_on_tiny(paper_run, tiny_data, run_cli, tmp_path, monkeypatch, capsys):
    """End to end, then reused whole; then with one family's default changed (the cnn's input
    norm), only that family's training and what reads its model run again."""
    import argparse
    import dataclasses

    from groundret.evaluation import paper
    from groundret.models import dense_cnn

    out = paper_run[0]
    _check_outputs(out)
    again = run_cli("groundret", "paper", tiny_data, "--out", out, *PAPER)
    assert again.code == 0 and "ran" not in [line.split()[-1] for line in again.stderr.splitlines() if "paper:" in line]
    assert "localize-bow: up to date, reused" in again.stderr

    from groundret.training import dense, train

    real = dense_cnn.dense_conf
    changed = lambda **kw: dataclasses.replace(real(**kw), local_norm=0.05)  # noqa: E731
    for module in (dense_cnn, dense, train):  # every binding of the name, each restored after the test
        monkeypatch.setattr(module, "dense_conf", changed)
    parser = argparse.ArgumentParser()
    paper.add_arguments(parser)
    capsys.readouterr()
    assert paper.run(parser.parse_args([str(tiny_data), "--out", str(out), *map(str, PAPER)])) == 0
    err = capsys.readouterr().err
    assert "train-cnn: up to date" not in err and "retrieve-dml-cnn: up to date" not in err
    assert "project-cnn: up to date" not in err
    for kept in ("train-sift_netvlad", "train-smallcnn", "retrieve-bow", "localize-bow"):
        assert f"{kept}: up to date, reused" in err, kept
    from groundret.models.checkpoint import load_model

    assert load_model(out / "models" / "cnn.pt").config["dense"]["local_norm"] == 0.05  # retrained with it

    # a changed localization default reruns the localization stages only: their key holds the
    # pipeline's resolved settings, not only the options given
    from groundret.localization import conf as localize_conf

    real_make = localize_conf.make_conf
    monkeypatch.setattr(localize_conf, "make_conf", lambda c: dataclasses.replace(real_make(c), min_inliers=7))
    capsys.readouterr()
    assert paper.run(parser.parse_args([str(tiny_data), "--out", str(out), *map(str, PAPER)])) == 0
    err = capsys.readouterr().err
    for mode in LOCALIZED:
        assert f"localize-{mode}: up to date" not in err, mode
    for kept in ("train-cnn", "project-cnn", "retrieve-dml-cnn", "retrieve-bow", "evaluate-bow"):
        assert f"{kept}: up to date, reused" in err, kept

    # a top k's setting reruns the top-k stages, not the one against all references
    monkeypatch.setattr(localize_conf, "make_conf", lambda c: dataclasses.replace(real_make(c), min_inliers=7,
                                                                                  expand_candidates=1))
    capsys.readouterr()
    assert paper.run(parser.parse_args([str(tiny_data), "--out", str(out), *map(str, PAPER)])) == 0
    err = capsys.readouterr().err
    for mode in LOCALIZED:
        assert (f"localize-{mode}: up to date" in err) == (mode == "all"), mode

    # so does --first-candidates, which reaches the stages' localization.json
    capsys.readouterr()
    assert paper.run(parser.parse_args([str(tiny_data), "--out", str(out), *map(str, PAPER), "--first-candidates", "1"])) == 0
    err = capsys.readouterr().err
    for mode in LOCALIZED:
        assert (f"localize-{mode}: up to date" in err) == (mode == "all"), mode
        recorded = json.loads((out / "localization" / mode / "localization.json").read_text())["conf"]["first_candidates"]
        assert recorded == (0 if mode == "all" else 1), mode

    # the cnn family is trained as the paper trains its DML: one network for every texture
    assert load_model(out / "models" / "cnn.pt").model.shared

    # --models: a model trained elsewhere adds its retrieval (here this run's compact cnn model,
    # copied away: the same file searched again gives the same report); nothing else reruns
    import shutil

    elsewhere = tmp_path / "elsewhere.pt"
    shutil.copyfile(out / "models" / "cnn_compact.pt", elsewhere)
    capsys.readouterr()
    assert paper.run(parser.parse_args([str(tiny_data), "--out", str(out), *map(str, PAPER), "--first-candidates", "1",
                                        "--models", f"given={elsewhere}", "--localize", "all,dml-given"])) == 0
    err = capsys.readouterr().err
    for kept in ("train-cnn", "retrieve-dml-cnn", "retrieve-bow", "localize-all"):
        assert f"{kept}: up to date, reused" in err, kept
    given = json.loads((out / "retrieval" / "dml-given" / "report.json").read_text())["mean"]
    assert given == json.loads((out / "retrieval" / "dml-cnn" / "report.json").read_text())["mean"]
    md = (out / "results.paper.md").read_text()
    assert "DML (given: `elsewhere.pt`, not trained here)" in md and "DML (given: `elsewhere.pt`, not trained here), re-ranked on the map" in md
    assert (out / "localization" / "dml-given" / "localization.json").is_file()


def test_paper_bad_input_is_one_line(tiny_data, run_cli, tmp_path):
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--families", "nonsense").assert_input_error("--families", "nonsense")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--k", "0").assert_input_error("--k")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--models", "x=nowhere.pt").assert_input_error(
        "nowhere.pt", "no such model file")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--models", "random=nowhere.pt").assert_input_error(
        "--models", "'random'")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--family-minutes", "5,nonsense=3").assert_input_error("--family-minutes", "nonsense")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--family-minutes", "5,cnn=0").assert_input_error("--family-minutes", "cnn=0")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--localize", "all,dml-nonsense").assert_input_error("--localize", "dml-nonsense")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--map-rerank", "bow,nonsense").assert_input_error("--map-rerank", "nonsense")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--families", "cnn", "--compact", "sift_netvlad").assert_input_error("--compact", "sift_netvlad")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--compact-dims", "320", "--compact-pq", "7").assert_input_error("--compact-pq")
    run_cli("groundret", "paper", tiny_data, "--out", tmp_path / "o", "--first-candidates", "-1").assert_input_error("--first-candidates")
    run_cli("groundret", "paper", tmp_path / "missing", "--out", tmp_path / "o").assert_input_error()
    assert not (tmp_path / "o" / "results.paper.md").exists()


def test_family_minutes_gives_each_family_its_own_budget_or_the_shared_one():
    from groundret.evaluation.paper import DEFAULT_FAMILY_MINUTES, family_minutes, minutes_of

    given = {"family_minutes": family_minutes("5,cnn=20")}
    assert given["family_minutes"] == {"*": 5.0, "cnn": 20.0}
    assert minutes_of(given, "cnn") == 20.0 and minutes_of(given, "sift_netvlad") == 5.0
    assert minutes_of({"family_minutes": family_minutes("cnn=20")}, "sift_netvlad") == DEFAULT_FAMILY_MINUTES
    assert minutes_of({"family_minutes": 7}, "cnn") == 7.0  # a plain number (main called from code): every family
    from groundret.evaluation.paper_report import cuts

    said = cuts({"families": ["sift_netvlad", "cnn"], "family_budgets": {"sift_netvlad": 5.0, "cnn": 20.0}}, 100, [])
    assert any("sift_netvlad 5, cnn 20" in line for line in said), said


@pytest.mark.slow
def test_paper_killed_at_three_stages_resumes_to_the_results_of_one_run(paper_run, tiny_data, run_cli, sigkill_cli_when, tmp_path):
    clean = paper_run[1]  # the reports of one uninterrupted run
    out = tmp_path / "out"
    args = ["paper", tiny_data, "--out", out, *PAPER]
    started = lambda stage: (lambda: (out / "stages" / f"{stage}.started").exists())  # noqa: E731
    for stage in ("train-smallcnn", "retrieve-bow-geo", "localize-all"):
        sigkill_cli_when(args, started(stage))
        assert not (out / "results.paper.md").exists()
    finished = {p.stem for p in (out / "stages").glob("*.json")}
    assert {"train-sift_netvlad", "sweep-bow-geo", "retrieve-bow", "evaluate"} <= finished
    kept = {p: p.stat().st_mtime_ns for p in [out / "models" / "sift_netvlad.pt", out / "retrievals" / "bow.tsv"]}
    res = run_cli("groundret", *args)
    assert res.code == 0, res.stderr
    for stage in finished:
        assert f"{stage}: up to date, reused" in res.stderr, stage
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # finished work was kept, not redone
    _check_outputs(out)
    for method in METHODS:
        got, want = json.loads((out / "retrieval" / method / "report.json").read_text()), clean["retrieval", method]
        assert got == want, method
    for mode in LOCALIZED:
        got, want = json.loads((out / "localization" / mode / "localization.json").read_text()), clean["localization", mode]
        assert got["textures"]["carpet"]["successes"] == want["textures"]["carpet"]["successes"], mode
