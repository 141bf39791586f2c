"""Shared helpers of the benchmark sections: timing, peak memory, power-law fits."""
from __future__ import annotations

import resource
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np


@dataclass
class Row:
    """One measured figure of a section."""

    section: str
    name: str
    value: float
    unit: str
    note: str = ""
    extra: dict = field(default_factory=dict)


def run_measured(cmd: list[str], timeout_s: float = 4 * 3600, env: dict | None = None) -> tuple[float, float, str]:
    """Run ``cmd`` as a child process: (seconds, peak RSS of its process tree in MiB, its stdout).
    A non-zero exit status (its stderr's tail in the message) or a run past ``timeout_s`` raises
    ``RuntimeError``. stdout and stderr go to files, so that a chatty child never blocks on a pipe."""
    import os
    import subprocess
    import tempfile

    import psutil

    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True, env={**os.environ, **(env or {})})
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
        out.seek(0)
        err.seek(0)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed with exit status {proc.returncode}: {err.read()[-2000:]}")
        return seconds, peak / 2**20, out.read()


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def best_time(fn: Callable[[], object], repeat: int = 5, warmup: int = 1) -> float:
    """Minimum wall time of ``fn`` over ``repeat`` runs, in seconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def latencies(fn: Callable[[int], object], n: int) -> np.ndarray:
    """Per-call wall times (s) of fn(i) for i in range(n)."""
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out[i] = time.perf_counter() - t0
    return out


def growth_exponent(sizes: list[float], times: list[float]) -> float:
    """Exponent b of the least-squares fit time = a * size**b (log-log)."""
    if len(sizes) < 2:
        return float("nan")
    b, _ = np.polyfit(np.log(sizes), np.log(times), 1)
    return float(b)


def rigid(x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rigid poses."""
    c, s = np.cos(theta), np.sin(theta)
    out = np.zeros((len(x), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = c, -s, x
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = s, c, y
    out[:, 2, 2] = 1.0
    return out


def microgps_layout(n_refs: int = 4043, area_m2: float = 41.76, n_queries: int = 500, seed: int = 0,
                    size: tuple[int, int] = (1288, 964), mm_per_px: float = 0.155) -> tuple[np.ndarray, np.ndarray]:
    """Reference poses on a lawn-mower grid of ``n_refs`` over ``area_m2``, and random queries inside it.

    Returns (reference poses (R, 3, 3), query poses (Q, 3, 3)) in map pixels.
    """
    rng = np.random.default_rng(seed)
    aspect = 4 / 3
    side_y = np.sqrt(area_m2 / aspect) * 1000 / mm_per_px
    side_x = side_y * aspect
    cols = int(np.ceil(np.sqrt(n_refs * aspect)))
    rows = int(np.ceil(n_refs / cols))
    gx, gy = np.meshgrid(np.linspace(0, side_x - size[0], cols), np.linspace(0, side_y - size[1], rows))
    gx, gy = gx.ravel()[:n_refs], gy.ravel()[:n_refs]
    refs = rigid(gx + rng.normal(0, 5, n_refs), gy + rng.normal(0, 5, n_refs), rng.normal(0, 0.01, n_refs))
    qx, qy = rng.uniform(0, side_x - size[0], n_queries), rng.uniform(0, side_y - size[1], n_queries)
    queries = rigid(qx, qy, rng.uniform(-np.pi, np.pi, n_queries))
    return refs, queries


def bench_dataset(preset: str, textures: str, seed: int = 0, **overrides) -> "Path":
    """A synthetic dataset for the benchmarks, generated once under the groundret cache
    (keyed by everything that made it, the generator's source included; ``done.json``
    written last) and reused."""
    import json
    from pathlib import Path

    from groundret.cache import cache_root, make_key
    from groundret.data.synth.generate import generate, generator_digest

    key = make_key(kind="bench-data", preset=preset, textures=textures, seed=seed, overrides=overrides,
                   generator=generator_digest())
    out = cache_root() / "bench-data" / f"{preset}-{key[:12]}"
    done = out / "done.json"
    if not done.is_file():
        generate(out, preset=preset, textures=textures, seed=seed, **overrides)
        done.write_text(json.dumps({"preset": preset, "textures": textures, "seed": seed, "overrides": overrides}))
    return out
