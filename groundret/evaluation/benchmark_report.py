"""The benchmark's report: ``OUT/report.md`` and ``OUT/benchmark.json`` from the stages' files.

Localization rows are keyed by run name (``all``, ``opencv``, ``bow``, ``dml``, ``dml-faiss``,
...); each run is one ``localization.json`` (``groundret.localization.localize``). Tables:
success, errors and per-query times (medians and means with the first query of each texture,
the warm-up, apart); success per texture; success per query sequence (condition), summed over
textures; and success among the queries whose candidates hold a reference that overlaps them.
"""
from __future__ import annotations

import json
import os
import platform
from dataclasses import dataclass
from pathlib import Path

from groundret.data.dataset import Dataset, load_dataset
from groundret.formats import read_poses, read_retrievals
from groundret.geometry.overlap import overlap_matrix
from groundret.io import atomic_write_json, atomic_write_text
from groundret.localization.summary import whole_map_queries
from groundret.markdown import MISSING, percent, table
from groundret.stages import Runner

LOC_LABELS = {"all": "all references", "opencv": "OpenCV baseline, all references",
              "all-faiss": "all references (faiss)", "bow": "BoW top-k", "bow-faiss": "BoW top-k (faiss)",
              "dml": "DML top-k", "dml-faiss": "DML top-k (faiss)", "random": "random top-k",
              "dml-rerank": "DML top-{wide}, re-ranked by inliers"}


@dataclass(frozen=True)
class LocRun:
    """One localization stage's folder and the candidates it matched against."""

    folder: Path
    retrievals: Path | None  # None: all references
    k: int                   # candidates per query from ``retrievals``


def _num(v: float | None, digits: int = 2) -> str:
    return MISSING if v is None else f"{v:.{digits}f}"


def _label(name: str, k_wide: int) -> str:
    return LOC_LABELS.get(name, name).format(wide=k_wide)


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def _time(rep: dict, key: str, step: str) -> float | None:
    """Mean over textures of one step's per-texture ``key`` time (``time_ms``, ``time_ms_median``, ``time_ms_warmup``)."""
    return _mean([(t.get(key) or {}).get(step) for t in rep["textures"].values()])


def localization_table(runs: dict[str, dict], k: int, k_wide: int) -> str:
    """Success, median errors and per-query times of every run (a markdown table)."""
    head = ["mode", "candidates", "matcher", "success rate (%)", "median translation (mm)", "median rotation (deg)",
            "matching median (ms)", "matching mean (ms)", "total median (ms)", "total mean (ms)",
            "first query (ms)", "queries", "to the whole map"]
    rows = []
    for name, rep in runs.items():
        n = sum(t["queries"] for t in rep["textures"].values())
        cand = "all" if rep.get("mode") == "all" else (str(k_wide) if name == "dml-rerank" else str(k))
        matcher = "FLANN (OpenCV)" if rep.get("pipeline") == "opencv" else str((rep.get("conf") or {}).get("matcher", MISSING))
        backends = sorted(set((rep.get("backends") or {}).values()))
        if backends and backends != [matcher]:
            matcher += f" ({', '.join(backends)})"  # what "bf" resolved to here
        rows.append([_label(name, k_wide), cand, matcher, percent(rep["mean"].get("success_rate")),
                     _num(_mean([t["median_translation_mm"] for t in rep["textures"].values()])),
                     _num(_mean([t["median_rotation_deg"] for t in rep["textures"].values()])),
                     _num(_time(rep, "time_ms_median", "matching"), 1), _num(_time(rep, "time_ms", "matching"), 1),
                     _num(_time(rep, "time_ms_median", "total"), 1), _num(_time(rep, "time_ms", "total"), 1),
                     _num(_time(rep, "time_ms_warmup", "total"), 1), str(n), _num(whole_map_queries(rep), 0)])
    return table(head, rows)


def localization_per_texture(runs: dict[str, dict], k_wide: int) -> str:
    textures = list(dict.fromkeys(t for r in runs.values() for t in r["textures"]))
    head = ["texture"] + [_label(n, k_wide) for n in runs]
    return table(head, ([t] + [percent(r["textures"].get(t, {}).get("success_rate")) for r in runs.values()]
                        for t in textures))


def sequence_rates(rep: dict) -> dict[str, float | None]:
    """Success per query sequence name, summed over textures (successes / queries), and ``all``.

    A localization.json written before per-sequence counts has only ``all``.
    """
    tally: dict[str, list[int]] = {}
    for t in rep["textures"].values():
        for name, s in (t.get("sequences") or {}).items():
            acc = tally.setdefault(name, [0, 0])
            acc[0] += int(s["successes"])
            acc[1] += int(s["queries"])
    out: dict[str, float | None] = {name: (s / q if q else None) for name, (s, q) in tally.items()}
    n = sum(t["queries"] for t in rep["textures"].values())
    out["all"] = sum(t["successes"] for t in rep["textures"].values()) / n if n else None
    return out


def condition_table(runs: dict[str, dict], k_wide: int) -> str:
    """One row per run, one column per query sequence found in the runs, then ``all``."""
    rates = {name: sequence_rates(rep) for name, rep in runs.items()}
    seqs = list(dict.fromkeys(s for r in rates.values() for s in r if s != "all"))
    head = ["mode"] + seqs + ["all"]
    return table(head, ([_label(n, k_wide)] + [percent(r.get(s)) for s in seqs + ["all"]] for n, r in rates.items()))


def overlap_conditioned(runs: dict[str, dict], sources: dict[str, LocRun], dataset: Dataset) -> dict[str, dict]:
    """Per run: how many scored queries had a candidate overlapping them (o > 0), and success
    among those (``hit``) and the others (``miss``): {"hit": {"queries", "successes"}, "miss": ...}."""
    truth: dict[tuple[str, str], tuple[dict[str, int], object]] = {}

    def overlapping(tname: str, sname: str, query: str) -> set[int] | None:
        tex = dataset.textures.get(tname)
        seq = None if tex is None else tex.sequences.get(sname)
        if seq is None or not seq.has_poses:
            return None
        if (tname, sname) not in truth:
            truth[(tname, sname)] = ({p: i for i, p in enumerate(seq.paths)},
                                     overlap_matrix(seq.poses, tex.database.poses, tex.image_size))
        index, ov = truth[(tname, sname)]
        qi = index.get(query)
        if qi is None:
            return None
        return set(ov.indices[ov.indptr[qi]:ov.indptr[qi + 1]].tolist())  # CSR holds only o > 0

    ref_index = {t.name: {p: i for i, p in enumerate(t.database.paths)} for t in dataset.textures.values()}
    out: dict[str, dict] = {}
    for name in runs:
        src = sources.get(name)
        poses_path = None if src is None else src.folder / "poses.tsv"
        if poses_path is None or not poses_path.is_file():
            continue
        ret = read_retrievals(src.retrievals) if src.retrievals is not None else None
        counts = {"hit": {"queries": 0, "successes": 0}, "miss": {"queries": 0, "successes": 0}}
        for (tname, sname, query), row in read_poses(poses_path).items():
            truly = overlapping(tname, sname, query)
            if truly is None:
                continue
            if ret is None:
                hit = bool(truly)
            else:
                res = ret.blocks.get((tname, sname), {}).get(query)
                if res is None:
                    continue
                refs = ref_index[tname]
                hit = any(refs[r] in truly for r in res.references[:src.k] if r in refs)
            c = counts["hit" if hit else "miss"]
            c["queries"] += 1
            c["successes"] += row.success
        out[name] = counts
    return out


def _rate(c: dict) -> float | None:
    return c["successes"] / c["queries"] if c["queries"] else None


def overlap_table(given: dict[str, dict], k_wide: int) -> str:
    head = ["mode", "queries with an overlapping candidate (%)", "success among them (%)", "success among the others (%)"]
    rows = []
    for name, c in given.items():
        n = c["hit"]["queries"] + c["miss"]["queries"]
        rows.append([_label(name, k_wide), percent(c["hit"]["queries"] / n if n else None),
                     percent(_rate(c["hit"])), percent(_rate(c["miss"]))])
    return table(head, rows)


def write_report(out: Path, data: Path, k: int, k_wide: int, factor: int, sweep_json: Path, given_tuned: bool,
                 timing_path: Path, loc_runs: dict[str, LocRun], edir: Path, runner: Runner, conf: dict) -> Path:
    """Write ``out``/report.md and ``out``/benchmark.json from the stages' files; returns report.md."""
    from groundret.evaluation import evaluate
    from groundret.evaluation.evaluate import MethodReport

    comp = json.loads((edir / "comparison.json").read_text(encoding="utf-8"))
    reports = [MethodReport(label, comp["reports"][label], source=Path(comp["files"][label])) for label in comp["methods"]]
    sweep = json.loads(sweep_json.read_text(encoding="utf-8"))
    timing = json.loads(timing_path.read_text(encoding="utf-8"))
    locs = {n: json.loads((r.folder / "localization.json").read_text(encoding="utf-8")) for n, r in loc_runs.items()}
    dataset = load_dataset(data, conf.get("textures"), check_images=False)
    n_refs = [len(t.database) for t in dataset.textures.values()]
    queries = sum(t["queries"] for t in reports[0].report["textures"].values()) if reports else 0
    parts = ["# groundret benchmark", "",
             f"Dataset `{data}`: {len(n_refs)} textures, {min(n_refs)}–{max(n_refs)} references each, "
             f"{queries} evaluation queries. k = {k} (the paper's k/R = 100/2,014 at the median map size, "
             f"{int(sorted(n_refs)[len(n_refs) // 2])} references)" if not conf.get("k") else
             f"Dataset `{data}`: {len(n_refs)} textures, {min(n_refs)}–{max(n_refs)} references each, {queries} evaluation queries. k = {k} (given).",
             "", f"Machine: {os.cpu_count()} CPU cores, {platform.machine()}, Python {platform.python_version()}. "
             f"Stage time, summed as each stage was computed: {sum(runner.times.values()) / 60:.1f} min"
             + (f" (reused stages: {', '.join(runner.reused)})" if runner.reused else "") + ".", "",
             "## Retrieval (evaluation sequences)", "", evaluate.comparison_table(reports), "",
             "`dml+rerank`: DML top-" + str(k_wide) + f" ({factor} x k) verified by feature matching and re-ranked by inlier count, "
             "then cut to k." if any(r.label.endswith("rerank") for r in reports) else "", "",
             evaluate.DEFINITIONS, "",
             "![R_0@k over k](evaluation/recall_at_k.png)", "", "![correct vs available below / at least 40 % overlap](evaluation/below_above_40.png)", "",
             "Other thresholds: " + ", ".join(f"[R_{x}@k](evaluation/recall_at_k_{x}.png)" for x in (20, 40, 60, 80)), "",
             "### Per texture", "", evaluate.per_texture_comparison(reports), ""]
    parts += ["## Bag-of-Words: tuned setting per texture and timing", "",
              ("Settings from `" + str(sweep_json) + "`." if given_tuned else
               f"Tuned by this benchmark on the training sequences (features {', '.join(sweep['features'])}; n in "
               f"{', '.join(map(str, sweep['keypoints']))}; up to {sweep['max_queries']} training queries per texture): "
               "[sweep/sweep.md](sweep/sweep.md)."), "",
              "| texture | feature | n | vocabulary words | extraction (ms/image) | BoW query (ms, features given) |",
              "|---|---|---|---|---|---|"]
    for t, v in timing["textures"].items():
        parts.append(f"| {t} | {v['feature']} | {v['keypoints']} | {v['vocabulary_words']} | {v['extraction_ms']:.1f} | {v['query_ms']:.2f} |")
    parts += ["", f"Timed on {next(iter(timing['textures'].values()))['images'] if timing['textures'] else 0} evaluation images per texture, "
              "uncached; the query time covers quantization, TF-IDF, inverted-index scoring and the top-k.", ""]
    given = overlap_conditioned(locs, loc_runs, dataset) if locs else {}
    if locs:
        parts += ["## Localization", "", localization_table(locs, k, k_wide), "",
                  "Success: translation error < 4.8 mm and orientation error < 1.5 degrees (SPEC section 2). "
                  "Success rate: the mean over textures. Errors and times: the mean over textures of the per-texture "
                  "medians / means; times leave out each texture's first query (the warm-up: one-time kernel and cache "
                  "work), whose total is the column \"first query\". \"To the whole map\": a top k's queries with no pose "
                  "among their candidates, then tried against every reference (the whole-map fallback); their time is "
                  "in the means. Matcher `bf` is the fastest exact back end for the "
                  "number of descriptors; the `(faiss)` rows run the top-k and the all-references search on the same "
                  "back end. The OpenCV baseline is the plain pipeline (`groundret.localization.opencv_baseline`): SIFT "
                  "(contrast threshold 0.01) on the min-max normalised image, FLANN with a plain ratio test (0.85) "
                  "against every reference's keypoints in map pixels, `cv2.estimateAffinePartial2D` with RANSAC (5 px).",
                  "", "### Success rate per condition (%)", "",
                  condition_table(locs, k_wide), "",
                  "One column per query sequence, its successes summed over textures over its queries; `all`: every "
                  "query of the run (so it weighs textures by their query count, unlike the mean above).", "",
                  "### Success rate per texture (%)", "", localization_per_texture(locs, k_wide), ""]
        if given:
            parts += ["### Success given an overlapping candidate", "", overlap_table(given, k_wide), "",
                      "A candidate overlaps a query when their footprints intersect (o > 0, SPEC section 2); for the "
                      "all-references rows that is whether the query lies on the map at all. Localization after "
                      "retrieval can only succeed where retrieval did not fail.", ""]
    parts += ["## Stages", "", "| stage | seconds |", "|---|---|"]
    parts += [f"| {n} | {s:.1f} |" for n, s in runner.times.items()]
    atomic_write_text(out / "report.md", "\n".join(parts) + "\n")
    loc_json = {}
    for n, r in locs.items():
        loc_json[n] = {"success_rate": r["mean"].get("success_rate"), "sequences": sequence_rates(r),
                       "time_ms_median": _time(r, "time_ms_median", "total"), "time_ms": _time(r, "time_ms", "total"),
                       "time_ms_warmup": _time(r, "time_ms_warmup", "total")}
        if n in given:
            loc_json[n]["success_given_overlap"] = _rate(given[n]["hit"])
            loc_json[n]["overlap_counts"] = given[n]
    atomic_write_json(out / "benchmark.json", {
        "data": str(data), "k": k, "k_rerank": k_wide,
        "retrieval": {r.label: r.report["mean"] for r in reports},
        "localization": loc_json,
        "bow": timing["textures"], "stage_seconds": runner.times, "reused": runner.reused})
    return out / "report.md"
