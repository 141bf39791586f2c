"""Durable writes, watched with strace: every output is fsynced before its rename onto the
final name, and its folder after it (a power cut leaves the old file or the new one, whole).
Synthetic images are synced at once (``syncfs``) before the pose files that list them."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import cli_command

pytestmark = pytest.mark.skipif(shutil.which("strace") is None, reason="needs strace")
QUOTED = re.compile(r'"([^"]*)"')


def _trace(cmd: list[str], log: Path) -> list[str]:
    proc = subprocess.run(["strace", "-f", "-qq", "-y", "-o", str(log), "-e",
                           "trace=fsync,fdatasync,syncfs,rename,renameat,renameat2", *cmd],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return log.read_text().splitlines()


def assert_durable(lines: list[str], final: Path) -> None:
    """``final`` was renamed into place after an fsync of the file renamed and before one of its folder."""
    final = Path(os.path.realpath(final))
    renames = [i for i, ln in enumerate(lines) if "rename" in ln and QUOTED.findall(ln)[-1:] == [str(final)]]
    assert renames, f"{final} was not renamed into place"
    i = renames[-1]
    tmp = QUOTED.findall(lines[i])[-2]
    assert any(f"<{tmp}>" in ln and ("fsync(" in ln or "fdatasync(" in ln) for ln in lines[:i]), f"{tmp} not synced before its rename"
    assert any(f"<{final.parent}>" in ln and "fsync(" in ln for ln in lines[i + 1:]), f"{final.parent} not synced after the rename"


def test_checkpoints_reports_caches_and_stage_records_are_durable(tmp_path):
    script = f"""
import numpy as np, torch
from pathlib import Path
from groundret.io import atomic_write_json, atomic_write_text
from groundret.models.checkpoint import write_state
from groundret.cache import cached_arrays
from groundret.stages import Runner, Stage
out = Path({str(tmp_path)!r})
write_state(out / "ckpt" / "model.pt", {{"w": torch.zeros(3)}})
atomic_write_json(out / "report.json", {{"a": 1}})
atomic_write_text(out / "report.md", "# r\\n")
cached_arrays("kind", "key", lambda: {{"a": np.arange(3)}}, root=out / "cache")
Runner(out / "bench", print).run(Stage("s", [out / "report.md"], {{}}, lambda: None))
"""
    lines = _trace([sys.executable, "-c", script], tmp_path / "strace.log")
    for rel in ("ckpt/model.pt", "report.json", "report.md", "bench/stages/s.json"):
        assert_durable(lines, tmp_path / rel)
    (entry,) = (tmp_path / "cache" / "kind").glob("*.npz")
    assert_durable(lines, entry)
    # the new folders' entries are synced too
    assert any(f"<{os.path.realpath(tmp_path)}>" in ln and "fsync(" in ln for ln in lines)


def test_recordings_and_synthetic_datasets_are_durable(tiny_data, run_cli, tmp_path):
    tsv = tmp_path / "r.tsv"
    assert run_cli("groundret", "retrieve", tiny_data, "--method", "random", "--textures", "wood", "--k", "3", "--out", tsv).code == 0
    rrd = tmp_path / "run.rrd"
    lines = _trace(cli_command("groundviz", "log", tiny_data, "--retrievals", tsv, "--out", rrd), tmp_path / "log1")
    assert_durable(lines, rrd)
    data = tmp_path / "data"
    lines = _trace(cli_command("groundret", "synth", data, "--preset", "tiny", "--textures", "wood", "--area-m2", "0.1"),
                   tmp_path / "log2")
    db = data / "wood" / "database.txt"
    assert_durable(lines, db)
    first_db = next(i for i, ln in enumerate(lines) if "rename" in ln and str(os.path.realpath(db)) in ln)
    assert any("syncfs(" in ln for ln in lines[:first_db]), "images not synced before the pose files"


def test_a_checkpoint_written_to_a_full_device_is_one_line_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    """torch.save onto /dev/full (a real write failure, ENOSPC) -> one OSError naming the
    checkpoint, no file or temporary left, and the command line's one line with exit status 1."""
    import torch

    from groundret.cli import guarded
    from groundret.models.checkpoint import write_state

    real_save = torch.save
    monkeypatch.setattr(torch, "save", lambda obj, _target: real_save(obj, "/dev/full"))
    target = tmp_path / "model.pt"
    code = guarded("groundret", lambda: write_state(target, {"w": torch.zeros(100_000)}) and 0)
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and str(target) in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []
