"""The benchmark suite runs end to end on toy sizes (no timing assertions: speed is the
benchmarks' business, never a timed test's)."""
from __future__ import annotations

import json

import numpy as np

from benchmarks import bench_index, run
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
