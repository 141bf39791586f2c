"""groundviz: `groundviz log` time and .rrd size, mosaic build, and the viewer's answer to a change of query.

Issue 15 targets, on a 4,000-reference map with 500 queries: a change of query <= 100 ms, a change
of method or filter <= 200 ms, a live query at 320x240 <= 1 s (retrieval and localization, the
model and the map of keypoints loaded once); ``groundviz log`` with trajectories and matches
(``--matches failures``, the default) < 60 s and an .rrd < 300 MB. The map here is a hand-made
texture (groundviz.sample: 67 x 61 = 4,087 references at 320x240, 500 queries), oracle and BoW
retrievals (k = 100) and a localization folder in which 5 % of the queries failed (the failures
a real run has are a few per cent; ``--matches all`` explains every query, the worst case);
``--quick``: 1,000 references, 100 queries. The floor is periodic (a 2,048 px tile), so the
explanations find no pose and make every try of the stage: the cost of a real failure.
Median and mean of each viewer figure, the first (warm-up) call excluded.
"""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path


from .common import Row

SECTION = "groundviz"


def run(quick: bool = False) -> list[Row]:
    import os

    from groundviz import recording
    from groundviz.app import benchmark_query_change, serve
    from groundret.retrieval import retrieve
    from groundviz.sample import make_dataset, write_localization, write_oracle_retrievals

    side, queries, k = ((40, 25), 100, 100) if quick else ((67, 61), 500, 100)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        os.environ["GROUNDRET_CACHE"] = str(tmp / "cache")  # a cold cache: the first log builds the mosaic
        t0 = time.perf_counter()
        data = make_dataset(tmp / "data", textures=("concrete",), refs_side=side, queries=queries, size=(320, 240),
                            step=(225, 170), floor_side=2048)
        tsv = write_oracle_retrievals(data, tmp / "oracle.tsv", k=k)
        # 5 % of the queries failed (every 20th; the others within 3 mm): their matches are explained.
        loc = write_localization(data, tmp / "loc", fail_every=20, shift_period=4)
        note = f"{side[0] * side[1]} references, {queries} queries, k = {k}, 320x240 images"
        rows.append(Row(SECTION, "make sample data", time.perf_counter() - t0, "s", note))
        t0 = time.perf_counter()
        bow_tsv = retrieve.main({"method": "bow", "k": k, "options": {"vocab_size": 1000}}, data, tmp / "bow.tsv")
        rows.append(Row(SECTION, "BoW retrievals of the sample (1,000 words)", time.perf_counter() - t0, "s", note))
        failed = sum(1 for line in (loc / "poses.tsv").read_text().splitlines()[1:] if line.split("\t")[3] != "1")
        explained = f"; trajectories and --matches failures (the defaults): {failed} of {queries} queries explained; target < 60 s"
        for label in ("cold cache (mosaic built, reference features extracted as the explanations need them)",
                      "warm cache (mosaic and those features cached)"):
            t0 = time.perf_counter()
            out = recording.main({}, data, [tsv], tmp / "x.rrd", [loc])
            rows.append(Row(SECTION, f"groundviz log, {label}", time.perf_counter() - t0, "s", note + explained))
        for matches in ("failures", "none"):
            rows.append(Row(SECTION, f"groundviz log --matches {matches}: peak memory (a process of its own, warm cache)",
                            _command_peak_rss(data, tsv, loc, tmp / "z.rrd", matches), "MiB",
                            note + "; peak RSS; explaining matches loads torch (the descriptor search), --matches none does not"))
        for label, matches in (("none", "no query explained"), ("all", f"all {queries} queries explained")):
            t0 = time.perf_counter()
            recording.main({"matches": label}, data, [tsv], tmp / "y.rrd", [loc])
            rows.append(Row(SECTION, f"groundviz log --matches {label}, warm cache", time.perf_counter() - t0, "s",
                            note + f"; trajectories, {matches}"))
        rows.append(Row(SECTION, "recording size", out.stat().st_size / 2**20, "MiB", note + "; target < 300 MB"))
        t0 = time.perf_counter()
        viewer = serve(data, [tsv, bow_tsv], [loc], "127.0.0.1", 8099)
        rows.append(Row(SECTION, "viewer start (load, overlap truth, map, first query)", time.perf_counter() - t0, "s", note))
        try:
            benchmark_query_change(viewer, n=1)  # warm-up
            b = benchmark_query_change(viewer, n=30 if quick else 60)
            rows.append(Row(SECTION, "viewer change of query, median", b["median_ms"], "ms", note + "; target <= 100 ms; in-process, no browser"))
            rows.append(Row(SECTION, "viewer change of query, mean", b["mean_ms"], "ms", note))
            rows.append(Row(SECTION, "viewer change of query, worst", b["max_ms"], "ms", note))
            for label, change in (("method", lambda i: viewer.set_method(list(viewer.view.methods)[i % len(viewer.view.methods)])),
                                  ("filter", lambda i: viewer.set_order(failures_only=bool(i % 2)))):
                times = []
                for i in range(11):  # the first is warm-up
                    t0 = time.perf_counter()
                    change(i + 1)
                    times.append(1000 * (time.perf_counter() - t0))
                rows.append(Row(SECTION, f"viewer change of {label}, median", statistics.median(times[1:]), "ms",
                                note + "; target <= 200 ms; warm-up excluded"))
                rows.append(Row(SECTION, f"viewer change of {label}, mean", statistics.fmean(times[1:]), "ms", note))
            viewer.set_mode("overlap debug")
            benchmark_query_change(viewer, n=1)
            b = benchmark_query_change(viewer, n=20)
            rows.append(Row(SECTION, "viewer change of query in overlap-debug mode, median", b["median_ms"], "ms", note))
            rows += live_rows(viewer, note, 5 if quick else 10)
            t0 = time.perf_counter()
            viewer.set_mode("distance vs overlap")
            rows.append(Row(SECTION, "viewer distance vs overlap, first draw", time.perf_counter() - t0, "s",
                            note + "; 50,000 candidates and 4,000 reference pairs (BoW), computed once"))
        finally:
            viewer.stop()
    return rows


def _command_peak_rss(data: Path, tsv: Path, loc: Path, out: Path, matches: str) -> float:
    """Peak resident memory (MiB) of ``groundviz log`` run as its own process (the environment's
    cache); the process reports its own peak (Linux's VmHWM) when the command has finished."""
    import subprocess
    import sys

    # VmHWM, not ru_maxrss: after fork and exec, ru_maxrss keeps the parent's (this benchmark's) peak.
    code = ("import atexit, sys\n"
            "def peak():\n"
            "    line = next(l for l in open('/proc/self/status') if l.startswith('VmHWM:'))\n"
            "    print('PEAK_KIB', line.split()[1], file=sys.stderr)\n"
            "atexit.register(peak)\n"
            "from groundviz.cli import main\n"
            "main(sys.argv[1:])\n")
    proc = subprocess.run([sys.executable, "-c", code, "log", str(data), "--retrievals", str(tsv), "--localization", str(loc),
                           "--out", str(out), "--matches", matches], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak = [line.split()[1] for line in proc.stderr.splitlines() if line.startswith("PEAK_KIB ")]
    return int(peak[-1]) / 1024.0


def live_rows(viewer, note: str, n: int) -> list[Row]:
    """Live queries of test images with BoW, once the viewer's background warm-up has brought the
    reference keypoints into memory (the retriever is built by the first query)."""

    viewer.set_method(next(m for m in viewer.view.methods if m.startswith("bow")))
    viewer.set_mode("retrieval")
    t0 = time.perf_counter()
    for thread in list(viewer.matches.warming):
        thread.join()
    warmed = time.perf_counter() - t0
    t0 = time.perf_counter()
    viewer.live.run_dataset_image("test", 0)
    first = time.perf_counter() - t0
    times, inner = [], []
    for i in range(1, n + 1):
        t0 = time.perf_counter()
        viewer.live.run_dataset_image("test", i)
        times.append(1000 * (time.perf_counter() - t0))
        inner.append(viewer.shown["live"]["times_ms"])
    ok = bool(viewer.shown.get("live", {}).get("success"))
    return [Row(SECTION, "viewer: reference keypoints brought into memory in the background, still to wait for after the "
                         "benchmark's other viewer rows", warmed, "s", note + "; one thread at the lowest priority, from the viewer's start"),
            Row(SECTION, "viewer live query, first (BoW index built)", first, "s", note),
            Row(SECTION, "viewer live query at 320x240, median", statistics.median(times), "ms",
                note + "; BoW retrieval + localization + display; target <= 1 s; warm-up excluded"),
            Row(SECTION, "viewer live query at 320x240, mean", statistics.fmean(times), "ms", note),
            Row(SECTION, "viewer live query: retrieval part, median", statistics.median(t["retrieval"] for t in inner), "ms", note),
            Row(SECTION, "viewer live query: localization part, median", statistics.median(t["localization"] for t in inner), "ms",
                note + f"; last query localized: {ok}")]


if __name__ == "__main__":
    for r in run(quick=True):
        print(f"{r.name}: {r.value:.3g} {r.unit} ({r.note})")
