"""Interrupted work resumes (README: "Interrupted work").

Each long command is stopped at several points chosen by its progress (files appearing,
lines printed), by Ctrl-C (SIGINT to its whole process group, as a terminal sends it) or by
SIGKILL. Every stop is followed by a rerun of the same command, itself stopped at the next
point, and the last rerun finishes: its outputs must equal those of an uninterrupted run, and
what was finished before a stop must have been kept, not redone.
"""
from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest

from golden import _drop_timing
from outputs import assert_same_outputs

SYNTH = ["--preset", "tiny", "--textures", "concrete,wood,carpet", "--seed", "2", "--jobs", "2"]


def _pngs(folder: Path) -> int:
    return len(list(folder.glob("*.png"))) if folder.is_dir() else 0


def _mtimes(folder: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*.png")}


@pytest.mark.slow
def test_synth_stopped_three_times_resumes_to_the_bytes_of_one_run(run_cli, stop_cli_when, tmp_path):
    clean = tmp_path / "clean"
    assert run_cli("groundret", "synth", clean, *SYNTH).code == 0
    out = tmp_path / "out"
    args = ["synth", out, *SYNTH]
    # 1. Ctrl-C while the first texture's references are drawn (by two worker processes).
    stop_cli_when("groundret", args, lambda _: _pngs(out / "concrete" / "database") >= 3, signal.SIGINT) \
        .assert_interrupted("groundret synth", "rerun the same command")
    assert not (out / "concrete" / "database.txt").exists()
    before = _mtimes(out / "concrete")
    # 2. SIGKILL while the second texture is drawn: the first is finished.
    stopped = stop_cli_when("groundret", args, lambda _: _pngs(out / "wood" / "train") >= 2)
    assert stopped.code == -signal.SIGKILL and "concrete: kept" in stopped.stderr
    assert (out / "concrete" / "database.txt").is_file() and not (out / "wood" / "database.txt").exists()
    before = {**_mtimes(out / "concrete"), **_mtimes(out / "wood")}
    # 3. Ctrl-C again while the last texture's training images are drawn.
    stopped = stop_cli_when("groundret", args, lambda _: _pngs(out / "carpet" / "train") >= 2, signal.SIGINT)
    stopped.assert_interrupted()
    assert "concrete: kept, finished" in stopped.stderr and "wood: kept" in stopped.stderr
    before.update(_mtimes(out / "carpet" / "database"))
    res = run_cli("groundret", "synth", *args[1:])
    assert res.code == 0, res.stderr
    assert "wood: kept, finished" in res.stderr and "carpet: kept" in res.stderr
    assert_same_outputs(out, clean)  # no marker or temporary file is left either
    assert {p: t for p, t in _mtimes(out).items() if p in before} == before  # kept, never drawn again


def test_synth_rerun_over_another_world_redraws_it(run_cli, stop_cli_when, tmp_path):
    """Images left by a stopped run of other options are never kept."""
    out = tmp_path / "out"
    stop_cli_when("groundret", ["synth", out, "--preset", "tiny", "--textures", "wood", "--seed", "5"],
                  lambda _: _pngs(out / "wood" / "database") >= 2, signal.SIGINT).assert_interrupted()
    clean = tmp_path / "clean"
    for folder in (out, clean):
        assert run_cli("groundret", "synth", folder, "--preset", "tiny", "--textures", "wood", "--seed", "6").code == 0
    assert_same_outputs(out, clean)


DEMO = ["--no-serve", "--preset", "tiny", "--textures", "concrete,wood", "--methods", "random", "--localize", "random",
        "--k", "5"]


def _printed(text: str):
    return lambda lines: any(text in line for line in lines)


@pytest.mark.slow
def test_demo_stopped_in_every_stage_resumes_to_the_outputs_of_one_run(run_cli, stop_cli_when, tmp_path):
    clean = tmp_path / "clean"
    assert run_cli("groundviz", "demo", "--out", clean, *DEMO).code == 0
    out = tmp_path / "out"
    args = ["demo", "--out", out, *DEMO]
    # 1. Ctrl-C while the data is drawn (the case that used to leave a folder the rerun refused).
    stop_cli_when("groundviz", args, lambda _: _pngs(out / "data" / "concrete" / "database") >= 2, signal.SIGINT) \
        .assert_interrupted("groundviz demo", "rerun the same command")
    # 2. SIGKILL while the data's second texture is drawn.
    stopped = stop_cli_when("groundviz", args, lambda _: _pngs(out / "data" / "wood" / "train") >= 2)
    assert stopped.code == -signal.SIGKILL and "concrete: kept" in stopped.stderr and "not made by" not in stopped.stderr
    # 3. SIGKILL during localization: the data and the retrievals are finished.
    stopped = stop_cli_when("groundviz", args, _printed("localize-random ..."))
    assert "retrieve-random: done" in stopped.stderr
    finished = {p: p.stat().st_mtime_ns for p in [*(out / "data").rglob("*.png"), out / "retrievals" / "random.tsv"]}
    # 4. Ctrl-C while the recording is written.
    stopped = stop_cli_when("groundviz", args, _printed("record ..."), signal.SIGINT)
    stopped.assert_interrupted("groundviz demo")
    assert "data: reusing" in stopped.stderr and "retrieve-random: reusing" in stopped.stderr
    assert not (out / "demo.rrd").exists()
    res = run_cli("groundviz", *args)
    assert res.code == 0, res.stderr
    for stage in ("data", "retrieve-random", "localize-random"):
        assert f"{stage}: reusing" in res.stderr, stage
    assert "record: done" in res.stderr
    assert_same_outputs(out, clean, skip=("stages",))
    assert {p: p.stat().st_mtime_ns for p in finished} == finished  # finished work was kept, not redone


BENCH = ["--textures", "carpet", "--methods", "bow,random", "--k", "3", "--sweep-features", "orb",
         "--sweep-keypoints", "100", "--sweep-queries", "5", "--timing-queries", "1"]


@pytest.mark.slow
def test_benchmark_stopped_at_three_stages_resumes_to_the_results_of_one_run(tiny_data, run_cli, stop_cli_when, tmp_path):
    clean = tmp_path / "clean"
    assert run_cli("groundret", "benchmark", tiny_data, "--out", clean, *BENCH).code == 0
    out = tmp_path / "out"
    args = ["benchmark", tiny_data, "--out", out, *BENCH]
    stop_cli_when("groundret", args, _printed("sweep-bow ..."), signal.SIGINT) \
        .assert_interrupted("groundret benchmark", "finished stages are reused")
    assert stop_cli_when("groundret", args, _printed("localize-all ...")).code == -signal.SIGKILL
    stopped = stop_cli_when("groundret", args, _printed("evaluate ..."), signal.SIGINT)
    stopped.assert_interrupted()
    finished = {p.stem for p in (out / "stages").glob("*.json")}
    assert {"sweep-bow", "retrieve-bow", "localize-all", "localize-random"} <= finished
    res = run_cli("groundret", *args)
    assert res.code == 0, res.stderr
    got, want = (json.loads((d / "benchmark.json").read_text()) for d in (out, clean))
    assert finished <= set(got["reused"]) and "evaluate" not in got["reused"]
    assert _drop_timing(got["retrieval"]) == _drop_timing(want["retrieval"])
    assert _drop_timing(got["localization"]) == _drop_timing(want["localization"])
    # report.md and benchmark.json hold the stage times; everything else equals the uninterrupted run
    assert_same_outputs(out, clean, skip=("stages", "report.md", "benchmark.json"))



def test_deferred_holds_ctrl_c_and_kill_back_to_the_next_safe_point():
    """Real signals sent to this process: SIGTERM stops like Ctrl-C; within ``deferred`` the
    first one waits for ``check()``, a second one stops at once; handlers are restored after."""
    import os

    from groundret.interrupts import deferred, terminate_interrupts

    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    with terminate_interrupts():
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
        with deferred() as interrupt:
            os.kill(os.getpid(), signal.SIGINT)
            assert interrupt.pending  # held back: the step in progress goes on
            with pytest.raises(KeyboardInterrupt):
                interrupt.check()
            interrupt.pending = False
        with pytest.raises(KeyboardInterrupt):
            with deferred():
                os.kill(os.getpid(), signal.SIGINT)
            pytest.fail("a held-back interrupt must be raised when the block ends")
        with pytest.raises(KeyboardInterrupt), deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGINT)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
