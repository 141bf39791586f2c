"""A warehouse floor in bounded memory: generate, embed (streamed to disk), index, query.

``groundret synth --preset warehouse`` (one concrete texture at 160x120; 1,000 m^2 and
~41,000 references with ``--full``, a smaller floor of the same kind otherwise), then the
reference embeddings streamed chunk by chunk into an .npy on disk (decode, INTER_AREA
resize, smallcnn forward; seeded untrained weights: only the time matters here), then a
sharded exact index over the memory-mapped file and the test queries' top-100. Each step
runs in its own process; its wall time and the peak RSS of its process tree (psutil,
sampled every 50 ms, worker processes included) go in the table.

    python -m benchmarks.bench_scale STEP DATA   (a step alone: generate AREA | embed | index)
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


STEPS = {"generate": step_generate, "embed": step_embed, "index": step_index}


def measured(step: str, *args: str, timeout_s: float = 4 * 3600) -> tuple[float, float, dict]:
    """Run one step in a child process: (seconds, peak RSS of its process tree in MiB, its result)."""
    import psutil

    cmd = [sys.executable, "-m", "benchmarks.bench_scale", step, *args]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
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
    return rows


def main(argv: list[str]) -> int:
    step, data, *rest = argv
    result = STEPS[step](Path(data), *(float(v) for v in rest))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
