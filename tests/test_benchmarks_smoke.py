"""The benchmark suite runs end to end on toy sizes (no timing assertions: speed is the
benchmarks' business, never a timed test's)."""
from __future__ import annotations

import json

import numpy as np

from benchmarks import bench_index, bench_regions, run
from benchmarks.common import growth_exponent


def test_index_section_on_toy_sizes_gives_every_kind_and_the_targets():
    rows = bench_index.measure([200, 800], (32,), n_single=2, kd_max=800, hnsw=False, structured=[])
    names = [r.name for r in rows]
    for kind in ("floor", "brute", "faiss", "kdtree", "faiss-ivf"):
        assert any(kind in n for n in names), kind
    assert any("growth exponent of brute latency" in n for n in names)
    ivf = [r for r in rows if "faiss-ivf single" in r.name]
    assert ivf and ivf[0].extra["recall"] >= 0.95  # nprobe doubled until the target recall
    assert all(np.isfinite(r.value) for r in rows if "growth" not in r.name)


def test_structured_embeddings_are_unit_and_local():
    refs, queries = bench_index.unit_structured(2000, 64, seed=0, n_queries=5)
    assert refs.shape == (2000, 64) and queries.shape == (5, 64)
    assert np.allclose(np.linalg.norm(refs, axis=1), 1, atol=1e-5)


def test_runner_writes_results_for_a_section(tmp_path):
    assert run.main(["--only", "overlap", "--quick", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "results.overlap.json").read_text())
    names = [r["name"] for r in data["rows"]]
    assert "speed-up over shapely loop (same 500 x 4,043 task)" in names
    md = (tmp_path / "results.overlap.md").read_text()
    assert md.startswith("# Benchmark results") and "| plain shapely double loop |" in md
    assert run.main(["--only", "nope"]) == 2
    assert set(run.SECTIONS) >= {"overlap", "index", "embed", "bow", "localize", "scale"}


def test_growth_exponent_of_a_power_law():
    assert abs(growth_exponent([10, 100, 1000], [2.0, 20.0, 200.0]) - 1.0) < 1e-9


def test_gpu_backbones_script_runs_end_to_end_on_the_cpu(tmp_path):
    """The prepared GPU run (``benchmarks/gpu_backbones.py``), its plumbing checked on tiny with
    a small backbone on the CPU: synth, train, retrieve, evaluate, BoW beside it, the summary;
    a failing stage stops it with its exit status."""
    import subprocess
    import sys

    import pytest

    from benchmarks import gpu_backbones
    from cli_runner import run_in_process

    def in_process(args: list[str], env: dict[str, str]) -> int:  # each command as its own process runs it
        return run_in_process("groundret", *args, env=env).code

    out = tmp_path / "gpu"
    args = gpu_backbones.parse_args(["--out", str(out), "--preset", "tiny", "--backbones", "smallcnn",
                                     "--steps", "2", "--k", "5"])
    assert gpu_backbones.main(args, in_process) == out / "summary.md"
    summary = json.loads((out / "summary.json").read_text())
    assert [r["method"] for r in summary["rows"]] == ["smallcnn", "bow"]
    model_row = summary["rows"][0]
    assert model_row["k"] == 5 and model_row["steps"] == 2 and model_row["kept_step"] in (0, 2)
    assert set(model_row["recall"]) == {"0", "20", "40", "60", "80"} and model_row["seconds"]["train"] > 0
    md = (out / "summary.md").read_text()
    assert "| smallcnn |" in md and "| bow |" in md and "R_0@5" in md
    assert f"Made by `python -m benchmarks.gpu_backbones --out {out} --preset tiny --backbones smallcnn --steps 2 --k 5`" in md
    bad = gpu_backbones.parse_args(["--out", str(tmp_path / "bad"), "--preset", "tiny", "--backbones", "resnet50",
                                    "--steps", "1", "--weights-dir", str(tmp_path / "none")])
    with pytest.raises(SystemExit, match="train .* failed"):
        gpu_backbones.main(bad, in_process)
    assert not (tmp_path / "bad" / "summary.md").exists()
    assert subprocess.run([sys.executable, "-m", "benchmarks.gpu_backbones", "--help"], capture_output=True).returncode == 0


def test_regions_section_on_toy_sizes_times_both_paths():
    rows = bench_regions.measure(references=30, regions=5, dim=16, n_queries=3, ks=(4,))
    assert [r.name.split(",")[0] for r in rows] == ["blocked best-pair search", "index + rank_by_best_pair"]
    assert all(r.unit == "ms/query" and np.isfinite(r.value) and r.value > 0 for r in rows)
    assert "regions" in run.SECTIONS
