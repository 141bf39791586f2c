"""Localization time per stage: matching against all references vs against the top-k retrieved.

On the demo preset's concrete texture (~220 references at 320x240, SIFT 1000): the
``localize`` stage run as users run it (``groundret.localize.main``), once with ``--all``
and once with oracle retrievals (the k references of largest true overlap, so the time is
that of a retrieval that works), k = 10 and 50. Times are the stage's own per-query means
from localization.json (features, matching, voting, ransac, total).
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from .common import Row, bench_dataset

SECTION = "localize"


def oracle_retrievals(tex, sequence: str, k: int, path: Path) -> Path:
    """RETRIEVALS.tsv with each query's k references of largest overlap (ties by index)."""
    from groundret.overlap import overlap_matrix
    from groundret.retrievals import Retrievals, write_retrievals

    seq = tex.sequences[sequence]
    m = overlap_matrix(seq.poses, tex.database.poses, tex.image_size).toarray()
    ret = Retrievals(method="oracle", meta={"k": k})
    for qi, query in enumerate(seq.paths):
        order = np.lexsort((np.arange(m.shape[1]), -m[qi]))[:k]
        ret.add(tex.name, sequence, query, [tex.database.paths[j] for j in order], 1.0 - m[qi, order])
    return write_retrievals(path, ret)


def run(quick: bool = False) -> list[Row]:
    from groundret import localize
    from groundret.dataset import load_dataset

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
            rep = json.loads((out / "localization.json").read_text())["textures"]["concrete"]
            times = rep["time_ms"]
            cands = rep.get("candidates_mean")
            for stage in localize.STAGES:
                rows.append(Row(SECTION, f"{label}: {stage}", times[stage], "ms/query",
                                f"{rep['queries']} queries, {cands:.0f} candidate refs, success {rep['success_rate']:.2f}"
                                if stage == "total" else ""))
            if k is None and rep.get("index_build_ms") is not None:
                rows.append(Row(SECTION, "all: descriptor index build (once per texture)", rep["index_build_ms"], "ms"))
    return rows
