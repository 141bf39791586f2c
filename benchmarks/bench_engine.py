"""The engine path end to end against the in-memory one, as a user runs it (each command in a
process of its own; its wall time and the peak RSS of its process tree):

1. a demo floor (wood, 800 references): ``groundret index --uri --feature-store`` (the shipped
   model's 50 region vectors a reference into embedded Milvus Lite; SIFT at both scales the
   localize stage tries into the HDF5 feature store); ``retrieve --method dml --k 11`` in-process
   and ``--index-uri``; ``localize`` of those top 11 with the map in memory and from the store;
2. a floor 5.8x larger (the paper-scale wood floor of ``data/paper6``, 4,608 references at
   320x240): ``index --feature-store`` and ``localize`` of the committed paper run's DML top
   100 (its first ``PAPER_QUERIES`` queries a sequence) in memory and from the store: the store's
   peak memory follows the candidates, the in-memory map's the floor;
(the warehouse floor at 40 and 1,000 m^2 is the ``warehouse`` section, ``bench_warehouse``).

Whole-map fallback is off and rings are capped at a tenth of the map on both sides (the store
sets both: it never reads the whole map), so that the two localize the same queries against the
same candidates. Each "in memory" run follows an untimed one of the same command, so its map's
SIFT is in the user feature cache as the store's is on disk: both sides time localization, not a
first extraction (which ``index --feature-store`` does once, and a cold in-memory run each time
its cache has been evicted).

    python -m benchmarks.bench_engine   (needs data/demo and data/paper6 with benchmarks/paper/retrievals)
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from .common import Row, run_measured

SECTION = "engine"
PAPER_QUERIES = 20
NO_FALLBACK = ["--set", "whole_map_fallback=false", "--set", "bounded_rings=true"]


def measured(*args: str) -> tuple[float, float]:
    """``groundret ARGS`` in a child process: (seconds, peak RSS of its process tree in MiB)."""
    seconds, peak, _ = run_measured([sys.executable, "-m", "groundret", *map(str, args)])
    return seconds, peak


def localize_both(loc: list, store: Path, folder: Path) -> list[tuple[str, float, float, Path]]:
    """``localize`` ARGS with the map in memory (after an untimed run that fills the feature cache)
    and from ``store``: (name, seconds, peak MiB, output folder) each."""
    got = []
    for name, extra in (("in memory", []), ("from the feature store", ["--feature-store", store])):
        out = folder.with_name(f"{folder.name}_{name.replace(' ', '_')}")
        if not extra:
            measured(*loc, "--out", out.with_name(out.name + "_warmup"))
        s, m = measured(*loc, *extra, "--out", out)
        got.append((name, s, m, out))
    return got


def success(folder: Path) -> tuple[float, int]:
    """(success %, queries) of a localize output folder."""
    rows = [line.split("\t") for line in (folder / "poses.tsv").read_text().splitlines()[1:]]
    return 100.0 * sum(r[3] == "1" for r in rows) / max(1, len(rows)), len(rows)


def run(quick: bool = False) -> list[Row]:
    from groundret.models.feature_store import FeatureStore

    out: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="groundret-engine-") as tmp:
        t = Path(tmp)
        demo = Path("data/demo")
        s, m = measured("index", demo, "--textures", "wood", "--uri", t / "maps.db", "--feature-store", t / "store")
        refs = 800
        out.append(Row(SECTION, "demo wood (800 refs): index into Milvus Lite + feature store", s, "s",
                       f"peak {m:,.0f} MiB; feature store {FeatureStore(t / 'store').disk_bytes() / refs / 1024:.0f} KiB a "
                       f"reference; Milvus Lite folder {sum(f.stat().st_size for f in (t / 'maps.db').rglob('*') if f.is_file()) / refs / 1024:.0f} KiB a reference"))
        base = ["retrieve", demo, "--method", "dml", "--k", "11", "--textures", "wood"]
        s_in, m_in = measured(*base, "--out", t / "local.tsv")
        s_en, m_en = measured(*base, "--index-uri", t / "maps.db", "--out", t / "engine.tsv")
        same = (t / "local.tsv").read_text() == (t / "engine.tsv").read_text()
        out += [Row(SECTION, "demo wood, 120 queries: retrieve in-process (k 11)", s_in, "s", f"peak {m_in:,.0f} MiB"),
                Row(SECTION, "demo wood, 120 queries: retrieve --index-uri (k 11)", s_en, "s",
                    f"peak {m_en:,.0f} MiB; RETRIEVALS.tsv {'identical to' if same else 'DIFFERENT from'} in-process")]
        loc = ["localize", demo, "--retrievals", t / "engine.tsv", "--k", "11", *NO_FALLBACK]
        folders = []
        for name, s, m, folder in localize_both(loc, t / "store", t / "demo"):
            ok, n = success(folder)
            folders.append(folder)
            out.append(Row(SECTION, f"demo wood: localize {n} queries {name}", s, "s", f"success {ok:.1f} %; peak {m:,.0f} MiB"))
        same = (folders[0] / "poses.tsv").read_text() == (folders[1] / "poses.tsv").read_text()
        out.append(Row(SECTION, "demo wood: poses.tsv of the two", float(same), "identical", ""))
        if quick:
            return out
        paper = Path("data/paper6")
        ret = Path("benchmarks/paper/retrievals/dml-general.tsv")
        s, m = measured("index", paper, "--textures", "wood", "--feature-store", t / "big")
        out.append(Row(SECTION, "paper-scale wood (4,608 refs): index --feature-store", s, "s",
                       f"peak {m:,.0f} MiB; {FeatureStore(t / 'big').disk_bytes() / 4608 / 1024:.0f} KiB a reference"))
        loc = ["localize", paper, "--retrievals", ret, "--k", "100", "--textures", "wood", "--max-queries", str(PAPER_QUERIES),
               *NO_FALLBACK]
        for name, s, m, folder in localize_both(loc, t / "big", t / "big"):
            ok, n = success(folder)
            out.append(Row(SECTION, f"paper-scale wood: localize {n} queries {name} (top 100)", s, "s",
                           f"success {ok:.1f} %; peak {m:,.0f} MiB"))
    return out


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(r)
