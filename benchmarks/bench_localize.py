"""Localization time per stage: matching against all references vs against the top-k retrieved.

On the demo preset's concrete texture (~220 references at 320x240, SIFT 1000): the
``localize`` stage run as users run it (``groundret.localization.localize.main``), once with ``--all``
and once with oracle retrievals (the k references of largest true overlap, so the time is
that of a retrieval that works), k = 10 and 50. Times are the stage's own per-query means
from localization.json (features, matching, voting, ransac, total).

With ``--full localize``: paper scale, the microgps preset's carpet (2,025 references at
640x480) localized against all its references, with the time per query and peak memory.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from .common import Row, bench_dataset, peak_rss_mib

SECTION = "localize"
# Paper scale (--full): the microgps preset's smallest texture, carpet (2,025 references at
# 640x480, 12.75 m^2), localized against all its references.
PAPER_SCALE_QUERIES = 20


def oracle_retrievals(tex, sequence: str, k: int, path: Path) -> Path:
    """RETRIEVALS.tsv with each query's k references of largest overlap (ties by index)."""
    from groundret.geometry.overlap import overlap_matrix
    from groundret.formats import Retrievals, write_retrievals

    seq = tex.sequences[sequence]
    m = overlap_matrix(seq.poses, tex.database.poses, tex.image_size).toarray()
    ret = Retrievals(method="oracle", meta={"k": k})
    for qi, query in enumerate(seq.paths):
        order = np.lexsort((np.arange(m.shape[1]), -m[qi]))[:k]
        ret.add(tex.name, sequence, query, [tex.database.paths[j] for j in order], 1.0 - m[qi, order])
    return write_retrievals(path, ret)


def paper_scale_rows(n_queries: int = PAPER_SCALE_QUERIES) -> list[Row]:
    """Localization against all references of a microgps texture: time per query and peak
    memory (this process: reference features, faiss's flat index and the matching)."""
    import time

    from groundret.data.dataset import load_dataset
    from groundret.formats import LOCALIZE_STEPS, read_localization_summary
    from groundret.localization import localize

    data = bench_dataset("microgps", "carpet")
    tex = load_dataset(data).textures["carpet"]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        out = localize.main({"mode": "all", "textures": ["carpet"], "sequence": "test", "max_queries": n_queries},
                            data, Path(tmp) / "all")
        wall = time.perf_counter() - t0
        rep = read_localization_summary(out / "localization.json")["textures"]["carpet"]
    peak = peak_rss_mib()
    times = rep["time_ms"]
    label = f"microgps carpet, all {len(tex.database):,} references (640x480, SIFT 1,000)"
    rows = [Row(SECTION, f"{label}: {stage}", times[stage], "ms/query",
                f"{rep['queries']} queries, success {rep['success_rate']:.2f}" if stage == "total" else "")
            for stage in LOCALIZE_STEPS]
    rows.append(Row(SECTION, f"{label}: whole stage (reference features from the cache or extracted once, index, queries)",
                    wall, "s", f"{rep['queries']} queries"))
    rows.append(Row(SECTION, f"{label}: peak RSS of the benchmark process", peak, "MiB", "target: within 24 GB"))
    return rows


def run(quick: bool = False, full: bool = False) -> list[Row]:
    from groundret.data.dataset import load_dataset
    from groundret.formats import LOCALIZE_STEPS, read_localization_summary
    from groundret.localization import localize

    data = bench_dataset("demo", "concrete")
    tex = load_dataset(data).textures["concrete"]
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        runs = [("all", None)] + [(f"top-{k}", k) for k in ([10] if quick else [10, 50])]
        base = {"sequence": "test", "textures": ["concrete"]}
        if quick:
            base["keypoints"] = 300
        for label, k in runs:
            if k is None:
                conf = {**base, "mode": "all"}
                out = localize.main(conf, data, tmp / label)
            else:
                tsv = oracle_retrievals(tex, "test", k, tmp / f"{label}.tsv")
                out = localize.main({**base, "k": k}, data, tmp / label, retrievals=tsv)
            rep = read_localization_summary(out / "localization.json")["textures"]["concrete"]
            times = rep["time_ms"]
            cands = rep.get("candidates_mean")
            for stage in LOCALIZE_STEPS:
                rows.append(Row(SECTION, f"{label}: {stage}", times[stage], "ms/query",
                                f"{rep['queries']} queries, {cands:.0f} candidate refs, success {rep['success_rate']:.2f}"
                                if stage == "total" else ""))
            if k is None and rep.get("index_build_ms") is not None:
                rows.append(Row(SECTION, "all: descriptor index build (once per texture)", rep["index_build_ms"], "ms"))
    if full:
        rows.extend(paper_scale_rows())
    return rows
