"""Localization time per stage: matching against all references vs against the top-k retrieved.

On the demo preset's concrete texture (~220 references at 320x240, SIFT 1000): the
``localize`` stage run as users run it (``groundret.localization.localize.main``), once with ``--all``
and once with oracle retrievals (the k references of largest true overlap, so the time is
that of a retrieval that works), k = 10 and 50. Times are the stage's own per-query means
from localization.json (features, matching, voting, ransac, total).

With ``--full localize``: paper scale, the microgps preset's carpet (2,025 references at
640x480) localized against all its references, every keypoint and a sampled map,
with the time per query and peak memory.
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


# A sampled map at paper scale, after Micro-GPS (Zhang et al. 2019: 50 features a reference,
# 8-d PCA, FLANN): 200 keypoints a reference (50 keep the normal queries but lose most blurred
# ones), 16-d PCA descriptors, OpenCV's kd-trees.
SAMPLED = {"map_keypoints": 200, "descriptor_dims": 16, "matcher": "flann"}
CONDITIONS = ("test", "test_blur", "test_night", "test_occlusion", "test_otherday")


def paper_scale_rows(n_queries: int = PAPER_SCALE_QUERIES) -> list[Row]:
    """Localization against all references of a microgps texture: every keypoint searched
    exactly ("bf", normal and blurred queries), and a sampled map (``SAMPLED``) on the queries of
    every condition: time per query (median and mean, the first query apart), success, and peak
    memory (this process: reference features, indexes and the matching)."""
    import time

    from groundret.data.dataset import load_dataset
    from groundret.formats import LOCALIZE_STEPS, read_localization_summary
    from groundret.localization import localize
    from groundret.localization.conf import LocalizeConf

    data = bench_dataset("microgps", "carpet")
    tex = load_dataset(data).textures["carpet"]
    budget = LocalizeConf().query_keypoints(tex.image_size)
    rows: list[Row] = []
    sampled = f"sampled map ({SAMPLED['map_keypoints']} keypoints a reference, {SAMPLED['descriptor_dims']}-d PCA, kd-tree)"
    runs = ([("every keypoint, matcher bf", {"matcher": "bf"}, s) for s in ("test", "test_blur")]
            + [(sampled, SAMPLED, s) for s in CONDITIONS])
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, conf, sequence) in enumerate(runs):
            t0 = time.perf_counter()
            out = localize.main({"mode": "all", "textures": ["carpet"], "sequence": sequence, "max_queries": n_queries,
                                 **conf}, data, Path(tmp) / str(i))
            wall = time.perf_counter() - t0
            summary = read_localization_summary(out / "localization.json")
            rep = summary["textures"]["carpet"]
            label = (f"microgps carpet {sequence}, all {len(tex.database):,} references (640x480, SIFT {budget:,}), "
                     f"{name} ({summary.get('backends', {}).get('carpet', '?')})")
            for stage in LOCALIZE_STEPS:
                rows.append(Row(SECTION, f"{label}: {stage}, median", rep["time_ms_median"][stage], "ms/query",
                                f"{rep['queries']} queries, success {rep['success_rate']:.2f}" if stage == "total" else ""))
                rows.append(Row(SECTION, f"{label}: {stage}, mean", rep["time_ms"][stage], "ms/query"))
            rows.append(Row(SECTION, f"{label}: index build (once per texture)", rep.get("index_build_ms") or 0.0, "ms"))
            rows.append(Row(SECTION, f"{label}: whole stage (reference features from the cache or extracted once, "
                                     "index, queries)", wall, "s", f"{rep['queries']} queries"))
    rows.append(Row(SECTION, "microgps carpet: peak RSS of the benchmark process", peak_rss_mib(), "MiB",
                    "target: within 24 GB"))
    return rows


def search_rows(tex, n_queries: int = 40, repeats: int = 5) -> list[Row]:
    """The coarse try's top-11 search alone (the stage's first try, default "bf", oracle top 11):
    its bfloat16 product, and the whole exact search (``BF16Screen.knn``) repeated back to back
    (warm) and each right after the query's SIFT extraction, as the stage runs it. Medians and
    means over the queries (each the median of ``repeats`` runs), the first query apart."""
    import time

    import torch

    from groundret.geometry.overlap import overlap_matrix
    from groundret.localization.conf import make_conf
    from groundret.localization.query_tries import level_state

    conf = make_conf({}).coarse(tex.image_size)
    if conf is None:
        return []
    seq = tex.sequences["test"]
    overlap = overlap_matrix(seq.poses, tex.database.poses, tex.image_size).toarray()
    level = level_state(tex, conf, candidates=[[0]])
    screen, tmap, extractor = level["screen"], level["tmap"], level["extractors"][0]
    if screen is None:
        return [Row(SECTION, "top-11 search alone", 0.0, "ms", "skipped: no bfloat16 units on this CPU")]
    times: dict[str, list[float]] = {"product": [], "search, back to back": [], "search, after the query's SIFT": []}
    sizes = []
    for qi, query in enumerate(seq.paths[:n_queries]):
        image = tex.load_image(query)
        refs = np.lexsort((np.arange(overlap.shape[1]), -overlap[qi]))[:11]
        rows = tmap.rows(refs)
        _, qdesc = extractor(image)
        sizes.append((len(qdesc), len(rows)))
        qt, _ = screen._query_rows(qdesc)
        sub = screen.low.index_select(0, torch.from_numpy(rows))
        runs: dict[str, list[float]] = {name: [] for name in times}
        for name in times:
            for _ in range(repeats):
                if name == "search, after the query's SIFT":
                    extractor(image)
                t0 = time.perf_counter()
                if name == "product":
                    qt @ sub.T
                else:
                    screen.knn(qdesc, conf.knn, rows)
                runs[name].append(time.perf_counter() - t0)
        if qi:  # the first query: warm-up
            for name, values in runs.items():
                times[name].append(float(np.median(values)) * 1e3)
    q_mean, r_mean = np.mean(sizes, axis=0)
    out = []
    for name, values in times.items():
        note = f"{len(values)} queries, ~{q_mean:.0f} query keypoints x ~{r_mean:.0f} rows" if name == "product" else ""
        out.append(Row(SECTION, f"coarse top-11 search alone, {name}, median", float(np.median(values)), "ms", note))
        out.append(Row(SECTION, f"coarse top-11 search alone, {name}, mean", float(np.mean(values)), "ms"))
    return out


def run(quick: bool = False, full: bool = False) -> list[Row]:
    """The demo preset's concrete ``test`` queries against all references and against oracle
    top-k candidates, on each exact back end: the matching ratio is then taken on one back
    end ("bf" is the fastest here: the bfloat16 screen where the CPU has bfloat16 units)."""
    from groundret.data.dataset import load_dataset
    from groundret.formats import LOCALIZE_STEPS, read_localization_summary
    from groundret.localization import localize

    data = bench_dataset("demo", "concrete")
    tex = load_dataset(data).textures["concrete"]
    rows: list[Row] = []
    ks = [11] if quick else [11, 50]
    matchers = ["bf"] if quick else ["bf", "torch", "faiss"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = {"sequence": "test", "textures": ["concrete"]}
        if quick:
            base["keypoints"] = 300
        tsvs = {k: oracle_retrievals(tex, "test", k, tmp / f"top-{k}.tsv") for k in ks}
        # The default pipeline (a coarse try first), then one scale only (--coarse-scale 1): the
        # search itself against all references and against a top-k, on the same back end.
        variants = [(m, "") for m in matchers] + ([] if quick else [("bf", "one scale"), ("faiss", "one scale")])
        for matcher, variant in variants:
            matching: dict[str, float] = {}
            for label, k in [("all", None)] + [(f"top-{k}", k) for k in ks]:
                if variant and k not in (None, 11):
                    continue
                conf = {**base, "matcher": matcher, **({"coarse_scale": 1.0} if variant else {})}
                tag = f"{matcher}-{label}" + ("-one-scale" if variant else "")
                out = (localize.main({**conf, "mode": "all"}, data, tmp / tag) if k is None else
                       localize.main({**conf, "k": k}, data, tmp / tag, retrievals=tsvs[k]))
                summary = read_localization_summary(out / "localization.json")
                rep = summary["textures"]["concrete"]
                name = (f"{label}, matcher {matcher} ({summary.get('backends', {}).get('concrete', '?')})"
                        + (f", {variant} (--coarse-scale 1)" if variant else ""))
                cands = rep.get("candidates_mean")
                for stage in LOCALIZE_STEPS:
                    rows.append(Row(SECTION, f"{name}: {stage}, median", rep["time_ms_median"][stage], "ms/query",
                                    f"{rep['queries']} queries, {cands:.0f} candidate refs, success "
                                    f"{rep['success_rate']:.2f}" if stage == "total" else ""))
                    rows.append(Row(SECTION, f"{name}: {stage}, mean", rep["time_ms"][stage], "ms/query"))
                matching[label] = rep["time_ms_median"]["matching"]
                if k is None and rep.get("index_build_ms") is not None:
                    rows.append(Row(SECTION, f"{name}: descriptor index build (once per texture)", rep["index_build_ms"], "ms"))
            for k in ks:
                if "all" in matching and matching.get(f"top-{k}"):
                    rows.append(Row(SECTION, f"matching, all references / top-{k}, both on matcher {matcher}"
                                    + (f", {variant}" if variant else ""),
                                    matching["all"] / matching[f"top-{k}"], "x", "medians; target >= 10x at k = 11"))
    rows.extend(search_rows(tex))
    if full:
        rows.extend(paper_scale_rows())
    return rows
