"""The map in embedded Milvus Lite against exact in-process search: build time, disk size,
recall of the true top 100, query latency and the querying process's peak memory.

Vectors: rows of the shipped compact embedding (``dml_general_compact.pt``: 320-d product-
quantiser reconstructions). The real ones are the region vectors of the demo floors' references
(``groundret index``'s rows; 50 a reference); larger maps are made from them by recombining
their codes (each new row: a real row's 160 codes with a random half taken from another real
row), which keeps the product quantiser's space and its clusters. Queries: the real query
vectors of the demo floors' test sequences (unquantised, as ``retrieve`` asks them), 1 a
query image (the whole image's vector), ``QUERIES`` of them.

Per size, the engine (``FLAT``: exact; ``IVF_FLAT`` with ``vector_db.ivf_settings``) is built
and then queried one vector at a time in a process of its own (its peak RSS from getrusage),
with ``WARMUP`` queries first, excluded. In-process search is ``groundret.nn.index``'s exact
``brute``, one query at a time on the same rows; recall is against an exact float64 top 100.

    python -m benchmarks.bench_vector_db step ROWS QUERIES_NPY URI INDEX   (one query step alone)
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import Row

SECTION = "vector_db"
K = 100
QUERIES = 200
WARMUP = 10
INSERT_BATCH = 20_000


def real_rows(floors: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(codes (N, 160) uint8 of the demo floors' reference region vectors, the quantiser's
    (M, 256, 2) codebook, real query vectors (Q, 320) float32)."""
    from groundret.data.dataset import load_dataset
    from groundret.retrieval.methods.dml import DML, Options

    dml = DML(Options(map_whitening=0))  # the model's own rows, as their codes
    dataset = load_dataset(Path("data/demo"))
    codes, queries = [], []
    for texture in list(dataset.textures.values())[:floors]:
        vectors, rows = dml.reference_rows(texture)
        codes.append(np.asarray(rows.codes).reshape(-1, rows.codes.shape[-1]))
        seq = texture.sequences[texture.test_sequences[0]]
        queries.append(np.asarray(dml.encode_queries(texture, list(seq.paths)))[:, 0])
        codebook = vectors.proj.codebook
    return np.concatenate(codes), np.asarray(codebook), np.concatenate(queries).astype(np.float32)


def decode(codes: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """(n, M) codes -> (n, M * s) float32 reconstructions."""
    m = codebook.shape[0]
    return np.concatenate([codebook[j][codes[:, j]] for j in range(m)], axis=1).astype(np.float32)


def synthetic_rows(codes: np.ndarray, codebook: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 320) float32: the real rows first, then recombinations of their codes."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, codebook.shape[0] * codebook.shape[2]), np.float32)
    real = min(n, len(codes))
    out[:real] = decode(codes[:real], codebook)
    for a in range(real, n, 65536):
        b = min(n, a + 65536)
        base = codes[rng.integers(0, len(codes), b - a)].copy()
        other = codes[rng.integers(0, len(codes), b - a)]
        swap = rng.random(base.shape) < 0.5
        base[swap] = other[swap]
        out[a:b] = decode(base, codebook)
    return out


def exact_top(rows: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """(Q, k) exact nearest rows (float64 distances of faiss's float32 candidates, ties by index)."""
    from groundret.nn.index import build_index

    return build_index("brute", rows).search(queries, k)[1]


def step_query(rows: str, queries_npy: str, uri: str, index: str) -> dict:
    """In a process of its own: the engine's top K of every query, one at a time."""
    import resource

    from groundret.nn.vector_db import MapCollection, row_ids

    queries = np.load(queries_npy)
    col = MapCollection.open(uri, "bench")
    number = {int(r): i for i, r in enumerate(row_ids("bench", [str(i) for i in range(int(rows))], 1))}
    found, times = [], []
    for i, q in enumerate(queries):
        t0 = time.perf_counter()
        hits = col.search_rows("bench", q[None], K)[0]
        dt = time.perf_counter() - t0
        if i >= WARMUP:
            times.append(dt)
        found.append([number[row] for row, _ in hits])
    return {"found": found, "times": times, "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def build(uri: str, rows: np.ndarray, index: str) -> float:
    """Write ``rows`` as one floor's references (one row each) into a new collection; seconds."""
    from groundret.nn.vector_db import CollectionInfo, MapCollection, ivf_settings

    nlist, nprobe = ivf_settings(len(rows)) if index == "ivf" else (0, 0)
    info = CollectionInfo("bench", "bench", "flat", 1, rows.shape[1], index, nlist, nprobe)
    t0 = time.perf_counter()
    col = MapCollection.open(uri, "bench", info, create=True)
    eye = np.broadcast_to(np.eye(3), (INSERT_BATCH, 3, 3))
    for a in range(0, len(rows), INSERT_BATCH):
        b = min(len(rows), a + INSERT_BATCH)
        col.write("bench", [str(i) for i in range(a, b)], eye[:b - a], rows[a:b, None])
    col.flush()
    col.search_rows("bench", rows[:1], 1)  # the engine builds its index on first search
    seconds = time.perf_counter() - t0
    col.close()  # Milvus Lite: one process at a time
    return seconds


def disk_mib(path: Path) -> float:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file()) / 2 ** 20


def run(quick: bool = False, full: bool = False) -> list[Row]:
    from groundret.nn.index import build_index, recall_against

    codes, codebook, real_q = real_rows(2 if quick else 6)
    rng = np.random.default_rng(1)
    queries = real_q[rng.choice(len(real_q), min(QUERIES + WARMUP, len(real_q)), replace=False)]
    sizes = [10_000, 100_000] if quick else [10_000, 100_000, 300_000] + ([1_000_000] if full else [])
    out: list[Row] = []
    for n in sizes:
        rows = synthetic_rows(codes, codebook, n)
        truth = exact_top(rows, queries[WARMUP:], K)
        brute = build_index("brute", rows)
        brute.search(queries[:WARMUP], K)
        t_in = []
        for q in queries[WARMUP:]:
            t0 = time.perf_counter()
            brute.search(q[None], K)
            t_in.append(time.perf_counter() - t0)
        out.append(Row(SECTION, f"in-process brute, {n:,} rows: query median", 1e3 * float(np.median(t_in)), "ms",
                       f"mean {1e3 * float(np.mean(t_in)):.2f} ms; exact"))
        with tempfile.TemporaryDirectory() as tmp:
            np.save(Path(tmp) / "q.npy", queries)
            for index in ("flat", "ivf"):
                uri = str(Path(tmp) / f"{index}.db")
                seconds = build(uri, rows, index)
                proc = subprocess.run([sys.executable, "-m", "benchmarks.bench_vector_db", "step", str(n), str(Path(tmp) / "q.npy"),
                                       uri, index], capture_output=True, text=True, check=True)
                got = json.loads(proc.stdout.strip().splitlines()[-1])
                found = np.array(got["found"][WARMUP:])
                recall = recall_against(found, truth)
                t = np.array(got["times"])
                name = f"Milvus Lite {index.upper()}, {n:,} rows"
                out += [Row(SECTION, f"{name}: build", seconds, "s", f"disk {disk_mib(Path(uri)):,.0f} MiB"),
                        Row(SECTION, f"{name}: query median", 1e3 * float(np.median(t)), "ms",
                            f"mean {1e3 * float(t.mean()):.2f} ms; recall of the true top {K}: {recall:.4f}; "
                            f"querying process peak {got['peak_mib']:,.0f} MiB")]
                shutil.rmtree(uri, ignore_errors=True)
                print(f"[bench] vector_db {n:,} {index}: build {seconds:.1f} s, median {1e3 * np.median(t):.2f} ms, "
                      f"recall {recall:.4f}, peak {got['peak_mib']:.0f} MiB", file=sys.stderr, flush=True)
    return out


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "step":
        print(json.dumps(step_query(*sys.argv[2:6])))
    else:
        for r in run(quick="--quick" in sys.argv):
            print(r)
