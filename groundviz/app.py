"""``groundviz serve``: load a dataset's stage outputs and serve the web viewer (``groundviz.viewer.core``).

``groundviz serve DATA --retrievals FILE [--retrievals FILE2 | a.tsv,b.tsv] [--localization DIR]``
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from groundviz.data import load_view_data, split_paths
from groundviz.viewer.core import Viewer, ViewerConf

# what a rerun does after Ctrl-C (groundret.cli.interrupted_message)
ON_INTERRUPT = "the viewer stopped"


def benchmark_query_change(viewer: Viewer, n: int = 20) -> dict:
    """Median, mean and worst time (ms) of a change of query, measured in-process."""
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        viewer.set_position((i * 7 + 1) % max(len(viewer.state.order), 1))
        times.append(1000 * (time.perf_counter() - t0))
    return {"n": n, "median_ms": float(np.median(times)), "mean_ms": float(np.mean(times)), "max_ms": float(np.max(times))}


def serve(data: Path, retrievals: list[Path], localization: list[Path] = (), host: str = "127.0.0.1", port: int = 8080,
          conf: ViewerConf = ViewerConf()) -> Viewer:
    """Load and start the viewer (non-blocking); the caller keeps it alive and calls ``stop()``."""
    view = load_view_data(data, retrievals, list(localization))
    return Viewer(view, host, port, conf)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    parser.add_argument("--retrievals", action="append", required=True, help="RETRIEVALS.tsv (repeat, or comma list, for several methods)")
    parser.add_argument("--localization", action="append", default=[], help="localization folder of the i-th --retrievals file (repeatable)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=8080, help="port (default 8080; a taken port moves to the next free one)")


def serve_until_interrupted(data: Path, retrievals: list[Path], localization: list[Path], host: str, port: int) -> None:
    """Start the viewer, print its real URL and keep serving until Ctrl-C (then stop it)."""
    viewer = serve(data, retrievals, localization, host, port)
    print(f"groundviz: viewer at {viewer.url}  (Ctrl-C stops)", flush=True)
    try:
        while True:
            time.sleep(3600)
    finally:
        viewer.stop()


def run(args: argparse.Namespace) -> int:
    serve_until_interrupted(args.data, split_paths(args.retrievals), split_paths(args.localization), args.host, args.port)
