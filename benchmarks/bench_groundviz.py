"""groundviz: `groundviz log` time and .rrd size, mosaic build, and the viewer's answer to a change of query.

Issue 6 targets: a 4,043-reference texture with 500 queries and k = 100: log under 60 s, an
.rrd under 300 MB, a change of query in the viewer under 200 ms. The map here is a
hand-made texture (groundviz.sample: 67 x 61 = 4,087 references at 320x240, 500 queries),
oracle retrievals (k = 100) and a localization folder; ``--quick``: 1,000 references, 100 queries.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path


from .common import Row

SECTION = "groundviz"


def run(quick: bool = False) -> list[Row]:
    import os

    from groundviz import recording
    from groundviz.app import benchmark_query_change, serve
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
        loc = write_localization(data, tmp / "loc")
        note = f"{side[0] * side[1]} references, {queries} queries, k = {k}, 320x240 images"
        rows.append(Row(SECTION, "make sample data", time.perf_counter() - t0, "s", note))
        for label in ("cold cache (mosaic built)", "warm cache"):
            t0 = time.perf_counter()
            out = recording.main({}, data, [tsv], tmp / "x.rrd", [loc])
            rows.append(Row(SECTION, f"groundviz log, {label}", time.perf_counter() - t0, "s", note + "; target < 60 s"))
        rows.append(Row(SECTION, "recording size", out.stat().st_size / 2**20, "MiB", note + "; target < 300 MB"))
        t0 = time.perf_counter()
        viewer = serve(data, [tsv], [loc], "127.0.0.1", 8099)
        rows.append(Row(SECTION, "viewer start (load, overlap truth, map, first query)", time.perf_counter() - t0, "s", note))
        try:
            b = benchmark_query_change(viewer, n=30 if quick else 60)
            rows.append(Row(SECTION, "viewer change of query, median", b["median_ms"], "ms", note + "; target < 200 ms; in-process, no browser"))
            rows.append(Row(SECTION, "viewer change of query, worst", b["max_ms"], "ms", note))
            viewer.set_mode("overlap debug")
            b = benchmark_query_change(viewer, n=20)
            rows.append(Row(SECTION, "viewer change of query in overlap-debug mode, median", b["median_ms"], "ms", note))
        finally:
            viewer.stop()
    return rows


if __name__ == "__main__":
    for r in run(quick=True):
        print(f"{r.name}: {r.value:.3g} {r.unit} ({r.note})")
