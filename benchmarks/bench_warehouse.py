"""The engine path on the warehouse floor (``groundret synth --preset warehouse``: concrete at
160x120, 100 test queries), as a user runs it, each command in a process of its own (its wall
time and the peak RSS of its process tree), at two map sizes:

- 40 m^2 (about 1,600 references; with ``--full`` also 1,000 m^2, about 41,000):
  ``index --feature-store`` (SIFT at both localize scales into the HDF5 store),
  ``retrieve --method dml --k 11`` in-process, and ``localize`` of that top 11 with the map in
  memory and from the store (whole-map fallback off, rings bounded: the same candidates both ways);
- at 40 m^2 also the map in embedded Milvus Lite (``index --uri``: 50 region vectors a reference)
  and ``retrieve --index-uri``, against the in-process RETRIEVALS.tsv.

    python -m benchmarks.run --only warehouse [--full warehouse]
"""
from __future__ import annotations

import tempfile
from pathlib import Path

from .bench_engine import NO_FALLBACK, localize_both, measured, success
from .common import Row, bench_dataset

SECTION = "warehouse"
AREAS_M2 = (40.0, 1000.0)
ENGINE_MAX_M2 = 100.0  # Milvus Lite passes over every row in Python on each search: the larger floor is left to a server


def run(quick: bool = False, full: bool = False) -> list[Row]:
    from groundret.data.dataset import load_dataset
    from groundret.models.feature_store import FeatureStore

    out: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="groundret-warehouse-") as tmp:
        t = Path(tmp)
        for area in AREAS_M2 if full else AREAS_M2[:1]:
            data = bench_dataset("warehouse", "concrete", area_m2=area)
            refs = len(load_dataset(data)["concrete"].database)
            tag = f"warehouse {area:g} m^2 ({refs:,} refs)"
            store, ret = t / f"store_{area:g}", t / f"dml_{area:g}.tsv"
            s, m = measured("index", data, "--feature-store", store)
            out.append(Row(SECTION, f"{tag}: index --feature-store", s, "s",
                           f"peak {m:,.0f} MiB; {FeatureStore(store).disk_bytes() / refs / 1024:.0f} KiB a reference"))
            s, m = measured("retrieve", data, "--method", "dml", "--k", "11", "--out", ret)
            out.append(Row(SECTION, f"{tag}: retrieve in-process (k 11)", s, "s", f"peak {m:,.0f} MiB"))
            if area <= ENGINE_MAX_M2:
                uri, eng = t / f"maps_{area:g}.db", t / f"engine_{area:g}.tsv"
                s, m = measured("index", data, "--uri", uri)
                out.append(Row(SECTION, f"{tag}: index --uri (Milvus Lite)", s, "s", f"peak {m:,.0f} MiB; {refs * 50:,} rows"))
                s, m = measured("retrieve", data, "--method", "dml", "--k", "11", "--index-uri", uri, "--out", eng)
                same = eng.read_text() == ret.read_text()
                out.append(Row(SECTION, f"{tag}: retrieve --index-uri (k 11)", s, "s",
                               f"peak {m:,.0f} MiB; RETRIEVALS.tsv {'identical to' if same else 'DIFFERENT from'} in-process"))
            loc = ["localize", data, "--retrievals", ret, "--k", "11", *NO_FALLBACK]
            for name, s, m, folder in localize_both(loc, store, t / f"wh_{area:g}"):
                ok, n = success(folder)
                out.append(Row(SECTION, f"{tag}: localize {n} queries {name} (top 11)", s, "s",
                               f"success {ok:.1f} %; peak {m:,.0f} MiB"))
    return out
