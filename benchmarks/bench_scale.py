"""A warehouse floor in bounded memory: generate, embed (streamed to disk), index, query.

``groundret synth --preset warehouse`` (one concrete texture at 160x120; 1,000 m^2 and
~41,000 references with ``--full``, a smaller floor of the same kind otherwise), then the
reference embeddings streamed chunk by chunk into an .npy on disk (decode, INTER_AREA
resize, smallcnn forward; seeded untrained weights: only the time matters here), then a
Milvus Lite collection (exact FLAT) written from the memory-mapped file and the test queries' top-100. Each step
runs in its own process; its wall time and the peak RSS of its process tree (psutil,
sampled every 50 ms, worker processes included) go in the table.

Then the same floor end to end with the default DML model's recipe: the shipped cnn-family model
``dml_cnn_demo.pt`` and ``groundret project`` as made the default ``dml_cnn_compact_demo.pt``
(``CNN_PROJECTION``: 320 PCA dimensions in 160 one-byte product-quantiser codes, fitted on this
floor), then ``groundret retrieve --method dml --k 100`` over every reference: 50 region vectors
a reference embedded a batch at a time and cached as their codes (8,000 bytes a reference), the
best-pair search reading them a block at a time. Without ``--full`` also the shipped NetVLAD
model in its compact form (PCA-whitening, ``COMPACT_DIMS`` per vector, float16; SIFT of each
image and of its blurred copy; not run at full size, which measures the default). Every
cache in the temporary folder.

    python -m benchmarks.bench_scale STEP DATA [ARG]   (a step alone: generate AREA | embed | index |
        project | retrieve [MODEL] | project-cnn)
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .common import Row, run_measured

SECTION = "scale"
CHUNK = 1024  # images decoded and embedded at a time: bounds the memory of the embed step
FULL_AREA_M2 = 1000.0
COMPACT_DIMS = 2048  # per vector; 2 vectors (sharp + blurred) per reference: 4,096 stored numbers
# the command of assets/models/dml_cnn_compact_demo.json (the default), fitted on the floor instead
CNN_PROJECTION = {"dims": 320, "power": 0.0, "pq": 160}


def step_generate(data: Path, area: str) -> dict:
    from groundret.data.synth.generate import generate

    generate(data, preset="warehouse", area_m2=float(area), progress=False)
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
    """The memory-mapped embeddings into an embedded Milvus Lite collection (FLAT: exact), then
    the top-100 of every test query from it, against float64 exact search."""
    from groundret.nn.index import recall_against
    from groundret.nn.vector_db import CollectionInfo, MapCollection, row_ids

    refs = np.load(data.parent / "refs.npy", mmap_mode="r")
    queries = np.load(data.parent / "queries.npy")
    uri = str(data.parent / "maps.db")
    t0 = time.perf_counter()
    col = MapCollection.open(uri, "scale", CollectionInfo("untrained", "smallcnn", "flat", 1, refs.shape[1]), create=True)
    for a in range(0, len(refs), 20_000):
        b = min(len(refs), a + 20_000)
        col.write("warehouse", [str(i) for i in range(a, b)], np.broadcast_to(np.eye(3), (b - a, 3, 3)),
                  np.asarray(refs[a:b], np.float32)[:, None])
    col.flush()
    col.search_rows("warehouse", queries[:1], 1)  # the engine builds its index on the first search
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    number = {int(r): i for i, r in enumerate(row_ids("warehouse", [str(i) for i in range(len(refs))], 1))}
    idx = np.array([[number[row] for row, _ in hits] for hits in col.search_rows("warehouse", queries, 100)])
    per_q = (time.perf_counter() - t0) / max(1, len(queries))
    col.close()
    # Float64 ground truth, one query at a time: near-identical embeddings of
    # an untrained model put many references within float32 rounding of the 100th.
    r64 = np.asarray(refs, np.float64)
    truth = np.stack([np.lexsort((np.arange(len(r64)), ((r64 - q) ** 2).sum(1)))[:100] for q in queries.astype(np.float64)])
    return {"build_s": build, "per_query_ms": per_q * 1000, "recall_vs_float64": float(recall_against(idx, truth))}


def step_project(data: Path) -> dict:
    """The shipped NetVLAD model + a projection fitted on this floor -> DATA/../compact.pt."""
    from groundret.retrieval.methods.dml import default_model
    from groundret.training.projection import main as project

    out = project({"model": default_model().parent / "dml_netvlad_demo.pt", "dims": COMPACT_DIMS, "float16": True}, data, data.parent / "compact.pt",
                  log=lambda m: print(m, file=sys.stderr))
    from groundret.models.checkpoint import load_model

    proj = load_model(out).projection.for_texture("concrete")
    return {"dims": proj.dims, "validation": proj.info.get("validation", {})}


def step_project_cnn(data: Path) -> dict:
    """The shipped cnn-family model + the default's projection recipe fitted on this floor -> DATA/../compact_cnn.pt."""
    from groundret.retrieval.methods.dml import default_model
    from groundret.training.projection import main as project

    out = project({"model": default_model().parent / "dml_cnn_demo.pt", **CNN_PROJECTION}, data,
                  data.parent / "compact_cnn.pt", log=lambda m: print(m, file=sys.stderr))
    from groundret.models.checkpoint import load_model
    from groundret.models.dense_cnn import region_count

    loaded = load_model(out)
    proj = loaded.projection.for_texture("concrete")
    return {"dims": proj.dims, "codes": int(proj.codebook.shape[0]), "vectors": region_count(loaded.model.conf.regions),
            "input_dim": proj.input_dim,
            "validation": proj.info.get("validation", {})}


def step_retrieve(data: Path, model: str = "compact.pt") -> dict:
    """groundret retrieve --method dml --k 100 with a compact model (DATA/../MODEL); R_0@100 of the test queries."""
    from groundret.evaluation.evaluate import main as evaluate
    from groundret.retrieval.retrieve import main as retrieve

    tsv = retrieve({"method": "dml", "k": 100, "options": {"model": data.parent / model}}, data, data.parent / f"r_{model}.tsv")
    rep = json.loads((evaluate({"plots": False}, data, data.parent / f"eval_{model}", [tsv]) / "report.json").read_text())
    return {"R0": rep["mean"]["recall"]["0"], "failures": rep["mean"]["failures"]}


STEPS = {"generate": step_generate, "embed": step_embed, "index": step_index, "project": step_project,
         "retrieve": step_retrieve, "project-cnn": step_project_cnn}


def measured(step: str, *args: str, timeout_s: float = 4 * 3600, env: dict | None = None) -> tuple[float, float, dict]:
    """Run one step in a child process: (seconds, peak RSS of its process tree in MiB, its result)."""
    seconds, peak, out = run_measured([sys.executable, "-m", "benchmarks.bench_scale", step, *args], timeout_s, env)
    return seconds, peak, json.loads(out.strip().splitlines()[-1] or "{}")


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
            Row(SECTION, f"{tag}: embedded Milvus Lite collection (FLAT) + top-100 of the queries", t_idx, "s",
                f"peak RSS {m_idx:,.0f} MiB; {idx['per_query_ms']:.2f} ms/query; recall@100 against float64 exact "
                f"{idx['recall_vs_float64']:.4f}",
                {"peak_rss_mib": m_idx, **idx}),
        ]
        rows += cnn_compact_rows(data, tag, n, Path(tmp) / "cache")
        if not full:
            rows += compact_rows(data, tag, n, Path(tmp) / "cache")
    return rows


def _end_to_end(data: Path, cache: Path, project_step: str, model: str, tag: str, n: int, what: str, fit: str,
                stored: str, per_ref: Callable[[dict], int], full_per_ref: Callable[[dict], int]) -> list[Row]:
    """``project_step`` then ``retrieve`` of DATA/../``model`` in a fresh cache: the two rows.
    ``per_ref`` and ``full_per_ref``: bytes a reference, compact and full, functions of the
    project step's result."""
    env = {"GROUNDRET_CACHE": str(cache)}
    t_p, m_p, p = measured(project_step, str(data), env=env)
    t_r, m_r, r = measured("retrieve", str(data), model, env=env)
    per_ref, full_per_ref = per_ref(p), full_per_ref(p)
    val = p.get("validation", {})
    v = (f"; held-out R_0 full {val['full']['R0']:.3f} -> compact {val['projected']['R0']:.3f} "
         f"({val['full']['queries']} held-out queries overlap a sampled reference)") if val and val["full"]["queries"] else ""
    return [
        Row(SECTION, f"{tag}: groundret project ({what.format(**p)})", t_p, "s", f"peak RSS {m_p:,.0f} MiB; {fit}{v}",
            {"peak_rss_mib": m_p, **p}),
        Row(SECTION, f"{tag}: groundret retrieve --method dml --k 100, {model}, every reference", t_r, "s",
            f"peak RSS {m_r:,.0f} MiB; {n / t_r:.0f} refs/s; {stored.format(**p)} = {per_ref:,} bytes per reference "
            f"(full: {full_per_ref:,}); test R_0@100 {r['R0']:.3f}, {r['failures']} failures",
            {"peak_rss_mib": m_r, "bytes_per_reference": per_ref, "full_bytes_per_reference": full_per_ref, **r}),
    ]


def cnn_compact_rows(data: Path, tag: str, n: int, cache: Path) -> list[Row]:
    """The default model's recipe (cnn family, region vectors, product-quantised) end to end on the floor."""
    return _end_to_end(data, cache, "project-cnn", "compact_cnn.pt", tag, n,
                       "shipped cnn family, {dims} dims in {codes} codes a vector",
                       "fitted on the floor's training images, at most 2,000 references and 4,000 of their window vectors",
                       "{vectors} vectors x {codes} codes", lambda p: p["vectors"] * p["codes"],
                       lambda p: p["vectors"] * p["input_dim"] * 4)


def compact_rows(data: Path, tag: str, n: int, cache: Path) -> list[Row]:
    """The shipped NetVLAD model, projected and float16, end to end on the floor (a fresh cache)."""
    # sharp + blurred vector per reference, float16, plus the penalty coordinate of each in the index
    return _end_to_end(data, cache, "project", "compact.pt", tag, n, "shipped NetVLAD, {dims} dims x 2 vectors, float16",
                       "fitted on the floor's training images + at most 2,000 references",
                       "2 x {dims} float16 numbers", lambda p: 2 * p["dims"] * 2 + 2 * 2,
                       lambda p: 2 * (32768 + 1) * 4)


def main(argv: list[str]) -> int:
    step, data, *rest = argv
    result = STEPS[step](Path(data), *rest)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
