"""A warehouse floor in bounded memory: generate, embed (streamed to disk), index, query.

``groundret synth --preset warehouse`` (one concrete texture at 160x120; 1,000 m^2 and
~41,000 references with ``--full``, a smaller floor of the same kind otherwise), then the
reference embeddings streamed chunk by chunk into an .npy on disk (decode, INTER_AREA
resize, smallcnn forward; seeded untrained weights: only the time matters here), then a
sharded exact index over the memory-mapped file and the test queries' top-100. Each step
runs in its own process; its wall time and the peak RSS of its process tree (psutil,
sampled every 50 ms, worker processes included) go in the table.

Then the same floor end to end with the shipped NetVLAD model in its compact form: ``groundret
project`` (PCA-whitening fitted on the floor's training images and a sample of its references,
``COMPACT_DIMS`` per vector, float16 storage), then ``groundret retrieve --method dml --k 100``
over every reference (SIFT of each image and of its blurred copy, embedded and projected
``STREAM_CHUNK`` images at a time: the 32,768-d embeddings are never all held), its cache in the
temporary folder.

    python -m benchmarks.bench_scale STEP DATA   (a step alone: generate AREA | embed | index | project | retrieve)
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import Row

SECTION = "scale"
CHUNK = 1024  # images decoded and embedded at a time: bounds the memory of the embed step
FULL_AREA_M2 = 1000.0
COMPACT_DIMS = 2048  # per vector; 2 vectors (sharp + blurred) per reference: 4,096 stored numbers


def step_generate(data: Path, area: float) -> dict:
    from groundret.data.synth import generate

    generate(data, preset="warehouse", area_m2=area, progress=False)
    return {}


def step_embed(data: Path) -> dict:
    """Reference embeddings -> DATA/../refs.npy, CHUNK images at a time (never all in memory)."""
    import cv2
    import torch

    from groundret.data.dataset import load_dataset
    from groundret.retrieval.embed import embed_pixels
    from groundret.models.backbones import build_model, get_spec

    torch.manual_seed(0)
    model = build_model("smallcnn").eval()
    w, h = get_spec("smallcnn").input_size
    tex = load_dataset(data).textures["concrete"]
    paths = list(tex.database.paths)
    out = np.lib.format.open_memmap(data.parent / "refs.npy", mode="w+", dtype=np.float32,
                                    shape=(len(paths), model.embedding_dim))
    for a in range(0, len(paths), CHUNK):
        chunk = paths[a:a + CHUNK]
        pixels = np.stack([cv2.resize(tex.load_image(p), (w, h), interpolation=cv2.INTER_AREA) for p in chunk])
        out[a:a + len(chunk)] = embed_pixels(model, pixels)
    out.flush()
    queries = list(tex.sequences["test"].paths)
    q = np.stack([cv2.resize(tex.load_image(p), (w, h), interpolation=cv2.INTER_AREA) for p in queries])
    np.save(data.parent / "queries.npy", embed_pixels(model, q))
    return {"references": len(paths), "dim": int(model.embedding_dim), "queries": len(queries)}


def step_index(data: Path) -> dict:
    """A sharded exact index over the memory-mapped embeddings; top-100 of every test query."""
    from groundret.retrieval.index import build_index, recall_against
    from groundret.retrieval.index_shards import build_sharded

    refs = np.load(data.parent / "refs.npy", mmap_mode="r")
    queries = np.load(data.parent / "queries.npy")
    t0 = time.perf_counter()
    index = build_sharded("brute", refs, shards=4)
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, idx = index.search(queries, 100)
    per_q = (time.perf_counter() - t0) / max(1, len(queries))
    _, single = build_index("brute", np.asarray(refs)).search(queries, 100)
    # Float64 ground truth, one query at a time: near-identical embeddings of
    # an untrained model put many references within float32 rounding of the 100th.
    r64 = np.asarray(refs, np.float64)
    truth = np.stack([np.lexsort((np.arange(len(r64)), ((r64 - q) ** 2).sum(1)))[:100] for q in queries.astype(np.float64)])
    return {"build_s": build, "per_query_ms": per_q * 1000,
            "same_as_unsharded": float(recall_against(idx, single)),
            "recall_vs_float64": float(recall_against(idx, truth)), "unsharded_vs_float64": float(recall_against(single, truth))}


def step_project(data: Path) -> dict:
    """The shipped NetVLAD model + a projection fitted on this floor -> DATA/../compact.pt."""
    from groundret.retrieval.methods.dml import default_model
    from groundret.retrieval.projection import main as project

    out = project({"model": default_model().parent / "dml_netvlad_demo.pt", "dims": COMPACT_DIMS, "float16": True}, data, data.parent / "compact.pt",
                  log=lambda m: print(m, file=sys.stderr))
    from groundret.models.checkpoint import load_model

    proj = load_model(out).projection.for_texture("concrete")
    return {"dims": proj.dims, "validation": proj.info.get("validation", {})}


def step_retrieve(data: Path) -> dict:
    """groundret retrieve --method dml --k 100 with the compact model; R_0@100 of the test queries."""
    from groundret.evaluation.evaluate import main as evaluate
    from groundret.retrieval.retrieve import main as retrieve

    tsv = retrieve({"method": "dml", "k": 100, "options": {"model": data.parent / "compact.pt"}}, data, data.parent / "r.tsv")
    rep = json.loads((evaluate({"plots": False}, data, data.parent / "eval", [tsv]) / "report.json").read_text())
    return {"R0": rep["mean"]["recall"]["0"], "failures": rep["mean"]["failures"]}


STEPS = {"generate": step_generate, "embed": step_embed, "index": step_index, "project": step_project,
         "retrieve": step_retrieve}


def measured(step: str, *args: str, timeout_s: float = 4 * 3600, env: dict | None = None) -> tuple[float, float, dict]:
    """Run one step in a child process: (seconds, peak RSS of its process tree in MiB, its result)."""
    import os

    import psutil

    cmd = [sys.executable, "-m", "benchmarks.bench_scale", step, *args]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})
    root = psutil.Process(proc.pid)
    peak = 0
    while proc.poll() is None:
        if time.perf_counter() - t0 > timeout_s:
            proc.kill()
            raise RuntimeError(f"{' '.join(cmd)} ran past {timeout_s:.0f} s")
        try:
            tree = [root] + root.children(recursive=True)
            peak = max(peak, sum(p.memory_info().rss for p in tree if p.is_running()))
        except psutil.Error:
            pass
        time.sleep(0.05)
    seconds = time.perf_counter() - t0
    out = proc.stdout.read()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed with exit status {proc.returncode}")
    return seconds, peak / 2**20, json.loads(out.strip().splitlines()[-1] or "{}")


def run(quick: bool = False, full: bool = False) -> list[Row]:
    area = FULL_AREA_M2 if full else (2.0 if quick else 40.0)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="groundret-scale-") as tmp:
        data = Path(tmp) / "data"
        t_gen, m_gen, _ = measured("generate", str(data), str(area), timeout_s=4 * 3600 if full else 1200)
        t_emb, m_emb, emb = measured("embed", str(data))
        t_idx, m_idx, idx = measured("index", str(data))
        n = emb["references"]
        tag = f"warehouse {area:g} m^2, {n:,} refs"
        note = "" if full else f"(full size: python -m benchmarks.run --only scale --full; {FULL_AREA_M2:g} m^2)"
        rows += [
            Row(SECTION, f"{tag}: generate (groundret synth --preset warehouse --area-m2 {area:g})", t_gen, "s",
                f"peak RSS {m_gen:,.0f} MiB (all workers); {n / t_gen:.1f} refs/s {note}", {"peak_rss_mib": m_gen}),
            Row(SECTION, f"{tag}: embed references + {emb['queries']} queries, streamed to .npy ({CHUNK}/chunk)", t_emb, "s",
                f"peak RSS {m_emb:,.0f} MiB; {n / t_emb:.0f} refs/s; smallcnn {emb['dim']}-d", {"peak_rss_mib": m_emb}),
            Row(SECTION, f"{tag}: sharded exact index (4 shards, memory-mapped) + top-100 of the queries", t_idx, "s",
                f"peak RSS {m_idx:,.0f} MiB; {idx['per_query_ms']:.2f} ms/query; overlap with the unsharded top-100 {idx['same_as_unsharded']:.4f}"
                f"; recall@100 against float64 exact: sharded {idx['recall_vs_float64']:.4f}, unsharded {idx['unsharded_vs_float64']:.4f}",
                {"peak_rss_mib": m_idx, **idx}),
        ]
        rows += compact_rows(data, tag, n, Path(tmp) / "cache")
    return rows


def compact_rows(data: Path, tag: str, n: int, cache: Path) -> list[Row]:
    """The shipped NetVLAD model, projected and float16, end to end on the floor (a fresh cache)."""
    env = {"GROUNDRET_CACHE": str(cache)}
    t_p, m_p, p = measured("project", str(data), env=env)
    t_r, m_r, r = measured("retrieve", str(data), env=env)
    stored = 2 * p["dims"]  # sharp + blurred vector per reference
    per_ref = stored * 2 + 2 * 2  # float16 numbers, plus the penalty coordinate of each vector in the index
    full_per_ref = 2 * (32768 + 1) * 4
    val = p.get("validation", {})
    v = f"; held-out R_0 full {val['full']['R0']:.3f} -> compact {val['projected']['R0']:.3f}" if val else ""
    return [
        Row(SECTION, f"{tag}: groundret project (shipped NetVLAD, {p['dims']} dims x 2 vectors, float16)", t_p, "s",
            f"peak RSS {m_p:,.0f} MiB; fitted on the floor's training images + at most 2,000 references{v}",
            {"peak_rss_mib": m_p, **p}),
        Row(SECTION, f"{tag}: groundret retrieve --method dml --k 100, compact model, every reference", t_r, "s",
            f"peak RSS {m_r:,.0f} MiB; {n / t_r:.0f} refs/s; {stored:,} stored numbers = {per_ref:,} bytes per reference "
            f"(full: {full_per_ref:,}); test R_0@100 {r['R0']:.3f}, {r['failures']} failures",
            {"peak_rss_mib": m_r, "bytes_per_reference": per_ref, "full_bytes_per_reference": full_per_ref, **r}),
    ]


def main(argv: list[str]) -> int:
    step, data, *rest = argv
    result = STEPS[step](Path(data), *(float(v) for v in rest))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
