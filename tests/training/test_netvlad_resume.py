"""``groundret train --backbone sift_netvlad --resume``: a killed or interrupted run continues
exactly, to the weights and history of an uninterrupted run (README: "Interrupted work")."""
from __future__ import annotations

import signal

import pytest

ARGS = ["--backbone", "sift_netvlad", "--textures", "concrete,wood", "--set", "clusters=8", "--set", "descriptors=200",
        "--steps", "30", "--set", "batch_size=8", "--threads", "1"]


def _state(path):
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError):
        return None


def _at(partial, texture: str, step: int, finished: int):
    """Kill point: the saved state has ``finished`` heads and ``texture`` at ``step`` or later."""
    def ready(_lines) -> bool:
        state = _state(partial) if partial.exists() else None
        cur = state and state["current"]
        return bool(cur) and len(state["finished"]) == finished and cur["texture"] == texture and cur["step"] >= step
    return ready


@pytest.mark.slow
def test_killed_then_interrupted_training_resumes_to_the_uninterrupted_weights(tiny_data, tmp_path, run_cli, stop_cli_when):
    import torch

    from groundret.models.checkpoint import read_checkpoint

    from groundret.models.netvlad import conf_with
    from groundret.training.netvlad import main as train

    clean = tmp_path / "clean.pt"  # the uninterrupted run, in this process (the same options as ARGS)
    train(conf_with(clusters=8, descriptors=200, steps=30, batch_size=8), tiny_data, clean, ["concrete", "wood"], threads=1)
    out = tmp_path / "nv.pt"
    partial = tmp_path / "nv.pt.partial"
    args = ["train", tiny_data, "--out", out, *ARGS, "--set", "checkpoint_every=2"]
    # 1. SIGKILL in the middle of the first head: up to two steps are lost and redone.
    stopped = stop_cli_when("groundret", args, _at(partial, "concrete", 6, 0))
    assert stopped.code == -signal.SIGKILL and not out.exists()
    # 2. Ctrl-C in the middle of the second head: the state of the step in progress is saved.
    stopped = stop_cli_when("groundret", [*args, "--resume"], _at(partial, "wood", 4, 1), signal.SIGINT)
    line = stopped.assert_interrupted("groundret train", "--resume")
    assert "resuming" in stopped.stderr and "concrete at step" in stopped.stderr, line
    saved = _state(partial)
    assert list(saved["finished"]) == ["concrete"] and saved["current"]["texture"] == "wood" and not out.exists()
    assert len(saved["current"]["history"]) and saved["current"]["step"] >= 4
    # The unfinished state is no model: refused where one is expected.
    run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", partial, "--textures", "concrete",
            "--out", tmp_path / "r.tsv").assert_input_error("nv.pt.partial", "not a groundret DML checkpoint")
    # A resume with another model option is refused, and the state is left as it was.
    run_cli("groundret", "train", tiny_data, "--out", out, *ARGS, "--resume", "--set", "clusters=4").assert_input_error(
        "nv.pt.partial", "clusters", "cannot resume")
    # 3. --resume finishes: the uninterrupted run's weights and history, bit for bit.
    res = run_cli("groundret", *args, "--resume")
    assert res.code == 0, res.stderr
    assert f"1 of 2 textures trained, wood at step {saved['current']['step']}" in res.stderr
    a, b = read_checkpoint(clean), read_checkpoint(out)
    assert a["model"].keys() == b["model"].keys() and all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert a["history"] == b["history"] and a["config"] == b["config"]
    assert not partial.exists()  # a finished run leaves only its checkpoint

