"""`make bench`: every benchmark section, side by side in one run -> benchmarks/results.{md,json}.

    python -m benchmarks.run [--only overlap,index] [--quick | --full [index,scale]] [--out benchmarks]
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

from groundret.io import atomic_write_json, atomic_write_text

from .common import Row

# section -> module (each has run(quick: bool) -> list[Row])
SECTIONS: dict[str, str] = {
    "overlap": "benchmarks.bench_overlap",
    "index": "benchmarks.bench_index",
    "embed": "benchmarks.bench_embed",
    "dml": "benchmarks.bench_dml",
    "bow": "benchmarks.bench_bow",
    "localize": "benchmarks.bench_localize",
    "features": "benchmarks.bench_features",
    "scale": "benchmarks.bench_scale",
    "vector_db": "benchmarks.bench_vector_db",
    "engine": "benchmarks.bench_engine",
    "warehouse": "benchmarks.bench_warehouse",
    "regions": "benchmarks.bench_regions",
    "groundviz": "benchmarks.bench_groundviz",
    "viewer_scale": "benchmarks.bench_viewer_scale",
}


def render_markdown(rows: list[Row], meta: dict) -> str:
    lines = ["# Benchmark results", "", f"Measured by `{meta['command']}` on {meta['machine']} ({meta['date']}).", ""]
    for section in dict.fromkeys(r.section for r in rows):
        lines += [f"## {section}", "", "| measurement | value | unit | note |", "|---|---:|---|---|"]
        for r in rows:
            if r.section == section:
                value = f"{r.value:,.3g}" if abs(r.value) < 1000 else f"{r.value:,.0f}"
                lines.append(f"| {r.name} | {value} | {r.unit} | {r.note} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__)
    parser.add_argument("--only", help="comma-separated sections (default: all): " + ", ".join(SECTIONS))
    parser.add_argument("--quick", action="store_true", help="fewer repetitions and smaller sizes")
    parser.add_argument("--full", nargs="?", const="all", default=None, metavar="SECTIONS",
                        help="also the largest sizes (10^6 references, the whole 1,000 m^2 warehouse): long; "
                             "optionally only for some sections, e.g. --full index")
    parser.add_argument("--out", type=Path, default=Path("benchmarks"))
    args = parser.parse_args(argv)
    names = args.only.split(",") if args.only else list(SECTIONS)
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        print(f"benchmarks: error: unknown section {unknown[0]!r} (known: {', '.join(SECTIONS)})", file=sys.stderr)
        return 2
    rows: list[Row] = []
    for name in names:
        t0 = time.perf_counter()
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        fn = importlib.import_module(SECTIONS[name]).run
        wants_full = args.full is not None and (args.full == "all" or name in args.full.split(","))
        full = {"full": True} if wants_full and "full" in inspect.signature(fn).parameters else {}
        rows.extend(fn(quick=args.quick, **full))
        print(f"[bench] {name} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    given = sys.argv[1:] if argv is None else argv
    meta = {"command": "python -m benchmarks.run " + " ".join(given) if given else "make bench",
            "machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores",
            "date": time.strftime("%Y-%m-%d")}
    suffix = "" if not args.only else "." + "_".join(names)
    atomic_write_json(args.out / f"results{suffix}.json", {"meta": meta, "rows": [asdict(r) for r in rows]})
    atomic_write_text(args.out / f"results{suffix}.md", render_markdown(rows, meta))
    print(render_markdown(rows, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
