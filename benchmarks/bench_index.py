"""Retrieval latency for k = 100: k-d tree, exact brute force (float32 and bfloat16-screened),
faiss flat, faiss IVF / HNSW.

Random unit embeddings (the hardest case for approximate indexes: no structure) of dimension
1,000 and a compact 128, at 10^3 .. 10^5 references (10^6 with ``--full``), and "structured"
unit embeddings (a smooth function of a 3-D pose plus noise, like real place embeddings) for
the approximate indexes and the compact-embedding recall. Every latency is measured
interleaved with the one-pass floor (a float32 matrix-vector product over the same matrix),
so ratios hold even on a busy machine.
"""
from __future__ import annotations

import time

import numpy as np

from groundret.nn.index import build_index, recall_against

from .common import Row, growth_exponent, peak_rss_mib

K = 100
BATCH = 64
SECTION = "index"


def unit_random(n: int, dim: int, seed: int) -> np.ndarray:
    """(n, dim) float32 random unit vectors, made in chunks (no float64 copy of the map)."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, dim), np.float32)
    for a in range(0, n, 65536):
        block = out[a:a + 65536]
        rng.standard_normal(block.shape, dtype=np.float32, out=block)
        block /= np.linalg.norm(block, axis=1, keepdims=True)
    return out


def unit_structured(n: int, dim: int, seed: int, noise: float = 0.3, n_queries: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Embeddings of poses (x, y, theta) on a square map: random Fourier features of the pose
    plus isotropic noise, unit-normalised. Returns (refs (n, dim), queries (n_queries, dim))."""
    rng = np.random.default_rng(seed)
    freq = rng.normal(0, 1, (3, dim)).astype(np.float32) * np.float32(np.sqrt(n) / 30.0 + 1.0)
    phase = rng.uniform(0, 2 * np.pi, dim).astype(np.float32)

    def embed(m: int) -> np.ndarray:
        out = np.empty((m, dim), np.float32)
        for a in range(0, m, 65536):
            b = min(m, a + 65536)
            pose = rng.uniform(0, 1, (b - a, 3)).astype(np.float32)
            block = np.cos(pose @ freq + phase)
            block /= np.linalg.norm(block, axis=1, keepdims=True)
            block += rng.standard_normal(block.shape, dtype=np.float32) * np.float32(noise / np.sqrt(dim))
            block /= np.linalg.norm(block, axis=1, keepdims=True)
            out[a:b] = block
        return out

    return embed(n), embed(n_queries)


def _interleaved(fns: dict, n: int) -> dict[str, np.ndarray]:
    """Per-call seconds of each fn(i), i = 0..n-1, the fns taking turns (same machine state)."""
    times = {name: np.empty(n) for name in fns}
    for fn in fns.values():
        fn(0)  # warm-up
    for i in range(n):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn(i)
            times[name][i] = time.perf_counter() - t0
    return times


def _ms(t: np.ndarray, q: float) -> float:
    return float(np.percentile(t, q) * 1000)


def tune_ivf(refs: np.ndarray, queries: np.ndarray, exact: np.ndarray, target: float, nlist: int | None = None,
             index=None, build_s: float = 0.0):
    """Build an IVF index (or take ``index``, built in ``build_s``) and find the smallest
    nprobe (doubling from its current one) reaching ``target`` recall@K."""
    if index is None:
        t0 = time.perf_counter()
        index = build_index("faiss-ivf", refs, nlist=nlist)
        build_s = time.perf_counter() - t0
        index.nprobe = 1
    nlist = index.index.nlist
    probe = index.nprobe
    while True:
        index.nprobe = probe
        recall = recall_against(index.search(queries, K)[1], exact)
        if recall >= target or probe >= nlist:
            break
        probe = min(nlist, probe * 2)
    return index, build_s, recall


def _approx_rows(rows: list[Row], label: str, kind: str, index, build_s: float, recall: float, queries: np.ndarray,
                 setting: str, n_single: int) -> float:
    t = _interleaved({"single": lambda i: index.search(queries[i % len(queries)][None], K)}, n_single)["single"]
    t0 = time.perf_counter()
    index.search(queries[:BATCH], K)
    batch = (time.perf_counter() - t0) / BATCH
    mem = index.index.ntotal * index.dim * 4 / 2**20 if kind == "faiss-ivf" else float("nan")
    rows.append(Row(SECTION, f"{label}: {kind} single query p50 ({setting})", _ms(t, 50), "ms",
                    f"p99 {_ms(t, 99):.2f} ms; recall@100 {recall:.3f} against exact", {"p99_ms": _ms(t, 99), "recall": recall}))
    rows.append(Row(SECTION, f"{label}: {kind} batch of {BATCH}, per query", batch * 1000, "ms", f"recall@100 {recall:.3f}"))
    rows.append(Row(SECTION, f"{label}: {kind} build", build_s, "s",
                    f"index data ~{mem:,.0f} MiB besides the float32 vectors kept for the exact re-rank" if mem == mem else ""))
    return batch


def run(quick: bool = False, full: bool = False) -> list[Row]:
    if quick:
        return measure([1_000, 10_000], (1000, 128), n_single=8, kd_max=10_000, hnsw=False, structured=[10_000])
    return measure([1_000, 10_000, 100_000] + ([1_000_000] if full else []), (1000, 128), n_single=30,
                   kd_max=100_000, hnsw=True, structured=[100_000] + ([1_000_000] if full else []))


def measure(sizes: list[int], dims: tuple[int, ...], n_single: int, kd_max: int, hnsw: bool,
            structured: list[int]) -> list[Row]:
    """All index rows for the given map sizes and dimensions (see the module docstring)."""
    rows: list[Row] = []
    growth: dict[tuple[int, str], list[tuple[int, float]]] = {}
    for dim in dims:
        label0 = f"d={dim}"
        for n in sizes:
            refs = unit_random(n, dim, seed=n + dim)
            queries = unit_random(max(BATCH, n_single), dim, seed=1)
            label = f"{label0}, R={n:,}"
            brute = build_index("brute", refs)
            t0 = time.perf_counter()
            bf16 = build_index("brute-bf16", refs)
            bf16_build = time.perf_counter() - t0
            fns = {"floor": lambda i: refs @ queries[i % len(queries)],
                   "brute": lambda i: brute.search(queries[i % len(queries)][None], K),
                   "brute-bf16": lambda i: bf16.search(queries[i % len(queries)][None], K)}
            flat = build_index("faiss", refs)  # faiss keeps its own copy of the map (4 GB at 10^6 x 1,000)
            fns["faiss"] = lambda i: flat.search(queries[i % len(queries)][None], K)
            kd = None
            if n <= kd_max:
                t0 = time.perf_counter()
                kd = build_index("kdtree", refs)
                kd_build = time.perf_counter() - t0
                fns["kdtree"] = lambda i: kd.search(queries[i % len(queries)][None], K)
            times = _interleaved(fns, n_single if n < 1_000_000 else 10)
            floor = _ms(times["floor"], 50)
            rows.append(Row(SECTION, f"{label}: one-pass floor (float32 matrix-vector)", floor, "ms", "p50; the bare work"))
            for name in fns:
                if name == "floor":
                    continue
                p50, p99 = _ms(times[name], 50), _ms(times[name], 99)
                growth.setdefault((dim, name), []).append((n, p50))
                note = f"p99 {p99:.2f} ms; {p50 / floor:.2f}x the floor"
                if name == "kdtree":
                    note += f"; build {kd_build:.2f} s"
                if name == "brute-bf16":
                    note += (f"; build {bf16_build:.2f} s; index {bf16.screen.low.numel() * 2 / 2**20:,.0f} MiB bfloat16"
                             f" + {bf16.vectors.nbytes / 2**20:,.0f} MiB float32")
                rows.append(Row(SECTION, f"{label}: {name} single query p50", p50, "ms", note,
                                {"p99_ms": p99, "floor_ms": floor, "ratio_to_floor": p50 / floor}))
            # Batched: one GEMM per 64 queries (brute), faiss's own BLAS path.
            exact = None
            for name, index in [("brute", brute), ("brute-bf16", bf16), ("faiss", flat)]:
                t0 = time.perf_counter()
                _, idx = index.search(queries[:BATCH], K)
                first = time.perf_counter() - t0
                t0 = time.perf_counter()
                index.search(queries[:BATCH], K)
                per_q = min(first, time.perf_counter() - t0) / BATCH * 1000
                exact = idx if exact is None else exact
                assert np.array_equal(idx, exact), name  # every exact index, the same answer
                growth.setdefault((dim, name + " batch"), []).append((n, per_q))
                rows.append(Row(SECTION, f"{label}: {name} batch of {BATCH}, per query", per_q, "ms",
                                "exact: the same top-100 as brute" if name != "brute" else ""))
            if kd is not None:
                assert np.array_equal(kd.search(queries[:4], K)[1], exact[:4])  # same exact answer
            if (dim == dims[0] and n >= 10_000) or n == max(sizes):
                # The approximate index on random vectors (the hardest case): smallest nprobe for 0.95.
                ivf, build_s, recall = tune_ivf(refs, queries[:BATCH], exact, 0.95)
                _approx_rows(rows, label + " random", "faiss-ivf", ivf, build_s, recall, queries,
                             f"nlist {ivf.index.nlist}, nprobe {ivf.nprobe}", n_single)
                del ivf
            if hnsw and dim == 1000 and n == 10_000:
                t0 = time.perf_counter()
                graph = build_index("faiss-hnsw", refs)
                build_s = time.perf_counter() - t0
                for ef in (256, 1024):
                    graph.index.hnsw.efSearch = ef
                    rec = recall_against(graph.search(queries[:BATCH], K)[1], exact)
                    _approx_rows(rows, label + " random", "faiss-hnsw", graph, build_s, rec, queries, f"M 32, efSearch {ef}", n_single)
                del graph
            del refs, brute, bf16, flat, fns, times
            kd = None
        # growth over sizes (log-log fit), and the k-d tree extrapolated to the sizes it skipped
        for (d, name), pts in growth.items():
            if d != dim or len(pts) < 2:
                continue
            ns, ts = zip(*pts)
            b = growth_exponent(list(ns), list(ts))
            rows.append(Row(SECTION, f"d={dim}: growth exponent of {name} latency", b, "",
                            f"fit t ~ R^b over R = {', '.join(f'{v:,}' for v in ns)}"))
            if name == "kdtree" and max(ns) < max(sizes):
                a = np.log(ts[-1]) - b * np.log(ns[-1])
                for n in sizes:
                    if n > max(ns):
                        rows.append(Row(SECTION, f"d={dim}, R={n:,}: kdtree single query p50 (EXTRAPOLATED)",
                                        float(np.exp(a + b * np.log(n))), "ms",
                                        f"not measured: extrapolated by the fit over R <= {max(ns):,}"))
    rows.extend(structured_rows(structured, n_single))
    rows.append(Row(SECTION, "peak RSS of the index section", peak_rss_mib(), "MiB"))
    rows.extend(target_rows(rows))
    return rows


def structured_rows(sizes: list[int], n_single: int) -> list[Row]:
    """Approximate index and compact embeddings on structured ("real-like") embeddings."""
    rows: list[Row] = []
    for n in sizes:
        refs, queries = unit_structured(n, 1000, seed=5, n_queries=max(BATCH, n_single))
        _, exact = build_index("brute", refs).search(queries[:BATCH], K)
        label = f"d=1000, R={n:,} structured"
        ivf, build_s, recall = None, 0.0, 0.0
        for target in (0.95, 0.99):  # the 10^6 target, and "keep recall@100 >= 0.99"
            ivf, build_s, recall = tune_ivf(refs, queries[:BATCH], exact, target, index=ivf, build_s=build_s)
            _approx_rows(rows, label, "faiss-ivf", ivf, build_s, recall, queries,
                         f"nlist {ivf.index.nlist}, nprobe {ivf.nprobe}, tuned for {target}", n_single)
        del ivf
        if n <= 100_000:
            # Compact embeddings: PCA to 128-d (fit on a sample), exact search there, recall@100
            # against the exact 1000-d top-100; and fp16 storage of the 1000-d vectors.
            sample = refs[:: max(1, n // 20_000)]
            mean = sample.mean(0)
            _, _, vt = np.linalg.svd(sample - mean, full_matrices=False)
            proj = vt[:min(128, vt.shape[0])].T.astype(np.float32)
            small = build_index("brute", (refs - mean) @ proj)
            qs = (queries - mean) @ proj
            rec = recall_against(small.search(qs[:BATCH], K)[1], exact)
            t = _interleaved({"s": lambda i: small.search(qs[i % len(qs)][None], K)}, n_single)["s"]
            rows.append(Row(SECTION, f"{label}: compact 128-d (PCA) brute single query p50", _ms(t, 50), "ms",
                            f"recall@100 {rec:.3f} against exact 1000-d; 7.8x less memory", {"recall": rec}))
            half = build_index("brute", refs.astype(np.float16).astype(np.float32))
            rec16 = recall_against(half.search(queries[:BATCH], K)[1], exact)
            rows.append(Row(SECTION, f"{label}: compact fp16-stored 1000-d, recall@100", rec16, "",
                            "against exact float32; storage halves (search upcasts blocks)"))
        del refs
    return rows


def target_rows(rows: list[Row]) -> list[Row]:
    """The issue's targets, read off the measured rows (each exact variant on its own row)."""
    by = {r.name: r for r in rows}
    out = []
    label = "d=1000, R=100,000"
    kd = by.get(f"{label}: kdtree single query p50") or by.get(f"{label}: kdtree single query p50 (EXTRAPOLATED)")
    for name in ("brute", "brute-bf16"):
        b = by.get(f"{label}: {name} single query p50")
        if b:
            ratio = b.extra["ratio_to_floor"]
            out.append(Row(SECTION, f"TARGET {name}: exact single query / one-pass float32 floor (R=10^5, d=1000)", ratio, "x",
                           ("MET" if ratio <= 1.5 else "NOT MET") + " (target <= 1.5x)"))
            if kd:
                sp = kd.value / b.value
                out.append(Row(SECTION, f"TARGET {name}: k-d tree / exact single query (R=10^5, d=1000)", sp, "x",
                               ("MET" if sp >= 10 else "NOT MET") + " (target >= 10x)"
                               + ("; k-d tree extrapolated" if "EXTRAP" in kd.name else "; both measured")))
        bb = by.get(f"{label}: {name} batch of {BATCH}, per query")
        if bb:
            out.append(Row(SECTION, f"TARGET {name}: exact batched per query (R=10^5, d=1000)", bb.value, "ms",
                           ("MET" if bb.value < 2 else "NOT MET") + " (target < 2 ms)"))
    for dim in (1000, 128):
        # At 10^6 random unit vectors: the fastest index (exact ones have recall 1) under 2 ms
        # per query in batches with recall@100 >= 0.95.
        label = f"d={dim}, R=1,000,000"
        options = []
        for name in ("brute", "brute-bf16", "faiss"):  # exact: recall 1
            r = by.get(f"{label}: {name} batch of {BATCH}, per query")
            if r:
                options.append((r.value, 1.0, name))
        r = by.get(f"{label} random: faiss-ivf batch of {BATCH}, per query")
        s = [x for x in rows if x.name.startswith(f"{label} random: faiss-ivf single")]
        if r and s:
            options.append((r.value, s[0].extra["recall"], "faiss-ivf"))
        good = [o for o in options if o[1] >= 0.95]
        if good:
            best = min(good)
            out.append(Row(SECTION, f"TARGET 10^6 random unit vectors, d={dim}: best index with recall@100 >= 0.95, per query in batch",
                           best[0], "ms", ("MET" if best[0] < 2 else "NOT MET")
                           + f" (target < 2 ms with recall@100 >= 0.95; {best[2]}, recall {best[1]:.3f})"))
    return out
