"""Stage: sweep the Bag-of-Words feature type and keypoint count n per texture (``sweep-bow``).

As the paper's Tables 1 and 2 (Radhakrishnan et al., after StreetMap): every feature type x
n setting is scored by R_x@k on the *training* sequences of each texture (never on the
evaluation sequences), and the best setting per texture is kept. The criterion is the mean
of R_x@k over the thresholds 0, 20, 40, 60, 80; ties go to fewer failures, then to fewer
keypoints (faster). ``retrieve --method bow --bow-tuned DIR/sweep.json`` then runs each
texture at its best setting.

Outputs: ``DIR/sweep.json`` (every setting's R_x@k and failures, and ``best``) and
``DIR/sweep.md`` (the tables).

``--soft`` and ``--geo-weights`` (lists) add the improved BoW of ``bow_geometric`` to the grid:
every feature x n is also scored with each soft-assignment width M and angle-vote weight G
(M = 1, G = 0 is plain BoW, the only setting by default). A best setting that is not plain
holds ``soft`` and ``geo_weight``, which ``--bow-tuned`` then applies.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from groundret.data.dataset import Texture, load_dataset, parse_name_list
from groundret.errors import InputError
from groundret.io import atomic_write_json, atomic_write_text
from groundret.markdown import MISSING, percent, table
from groundret.metrics import THRESHOLDS, score_texture

if TYPE_CHECKING:
    from groundret.retrieval.bow import BowConf

DEFAULT_FEATURES = ("sift", "akaze", "orb", "brisk", "latch", "brief")
DEFAULT_KEYPOINTS = (100, 250, 500, 1000)
DEFAULT_MAX_QUERIES = 200
PAPER_K, PAPER_REFS = 100, 2014  # k = 100 of the 2,014 references of the Micro-GPS carpet map


def scaled_k(n_refs: int) -> int:
    """A default k for a map of ``n_refs`` references: the paper's k/R = 100/2014, at most 100."""
    return int(max(1, min(PAPER_K, round(PAPER_K * n_refs / PAPER_REFS))))


def dataset_k(textures: list[Texture]) -> int:
    """One k for a whole dataset: scaled to its median map size."""
    if not textures:
        return 1
    return scaled_k(int(np.median([len(t.database) for t in textures])))


def training_queries(texture: Texture, max_queries: int) -> tuple[list[str], list]:
    """Evenly spread queries of the training sequences that have poses: (names, [(seq, rows)])."""
    seqs = [texture.sequences[n] for n in texture.train_sequences if texture.sequences[n].has_poses]
    total = sum(len(s) for s in seqs)
    if total == 0:
        return [], []
    keep = set(np.unique(np.linspace(0, total - 1, min(max_queries, total)).round().astype(np.int64)).tolist())
    picks, start = [], 0
    for s in seqs:
        rows = np.array([i for i in range(len(s)) if start + i in keep], np.int64)
        start += len(s)
        if len(rows):
            picks.append((s, rows))
    return [s.name for s in seqs], picks


def score_of(recall: dict) -> float:
    vals = [v for v in recall.values() if v is not None]
    return float(np.mean(vals)) if vals else 0.0


def sweep_texture(texture: Texture, features: list[str], keypoints: list[int], k: int, max_queries: int,
                  base: BowConf, progress: Any = None, variants: list[tuple[int, float]] | None = None) -> dict:
    """Every setting on one texture's training queries: {"sequences", "queries", "results": [...]}."""
    from scipy import sparse

    from groundret.retrieval import bow
    from groundret.models.local_features import texture_features
    from groundret.geometry.overlap import overlap_matrix

    names, picks = training_queries(texture, max_queries)
    if not picks:
        return {"sequences": names, "queries": 0, "results": []}
    paths = [s.paths[i] for s, rows in picks for i in rows]
    truth = sparse.vstack([overlap_matrix(s.poses[rows], texture.database.poses, texture.image_size) for s, rows in picks]).tocsr()
    k = min(k, len(texture.database))
    results = []
    for feature in features:
        conf0 = replace(base, feature=feature, keypoints=max(keypoints)).check()
        t0 = time.perf_counter()
        qfs = texture_features(texture, paths, conf0.extraction())  # the strongest first: prefixes serve every n
        for n in keypoints:
            conf = replace(conf0, keypoints=n)
            for soft, weight in variants or [(1, 0.0)]:
                row = {"feature": feature, "keypoints": n}
                if (soft, weight) == (1, 0.0):
                    index = bow.build_index(texture, conf)
                    _, idx = index.search(index.vectors(qfs), k)
                else:
                    from groundret.retrieval.bow_geometric import GeoConf, build_geo_index

                    index = build_geo_index(texture, conf, GeoConf(soft=soft, geo_weight=weight))
                    _, idx = index.search(qfs, k)
                    row.update(soft=soft, geo_weight=weight)
                s = score_texture(truth, idx, k)
                results.append({**row, "recall": s["recall"], "failures": s["failures"],
                                "score": score_of(s["recall"]), "vocabulary_words": index.vocab.size})
                if progress is not None:
                    progress.update(1)
        results[-1]["feature_time_s"] = time.perf_counter() - t0
    return {"sequences": names, "queries": len(paths), "results": results}


def best_setting(results: list[dict]) -> dict | None:
    if not results:
        return None
    # Ties: fewer failures, fewer keypoints, then the cheaper variant (plain BoW first).
    best = min(results, key=lambda r: (-r["score"], r["failures"], r["keypoints"], r.get("soft", 1), r.get("geo_weight", 0.0)))
    extra = {key: best[key] for key in ("soft", "geo_weight") if key in best}
    return {"feature": best["feature"], "keypoints": best["keypoints"], **extra, "score": best["score"],
            "recall": best["recall"], "failures": best["failures"]}


def variant_label(r: dict) -> str:
    return "plain" if "soft" not in r else f"soft {r['soft']}, G {r['geo_weight']:g}"


def markdown(report: dict) -> str:
    k = report["k"]
    feats, ns = report["features"], report["keypoints"]
    lines = ["# Bag-of-Words parameter sweep", "",
             f"Scored on the training sequences (up to {report['max_queries']} queries per texture), k = {k}. "
             f"Score = mean of R_x@{k} over x = {', '.join(map(str, THRESHOLDS))} (%); ties: fewer failures, then fewer keypoints.", ""]
    if report.get("unavailable"):
        lines += ["Unavailable here: " + "; ".join(f"{f} ({m})" for f, m in report["unavailable"].items()), ""]
    best_rows = []
    for tex, b in report["best"].items():
        if b is None:
            best_rows.append([tex, MISSING, MISSING] + [MISSING for _ in THRESHOLDS] + [MISSING, "0"])
            continue
        best_rows.append([tex, b["feature"], str(b["keypoints"])] + ([variant_label(b)] if report.get("variants") else [])
                         + [percent(b["recall"][str(x)]) for x in THRESHOLDS]
                         + [str(b["failures"]), str(report["textures"][tex]["queries"])])
    lines += ["## Best setting per texture", "",
              table(["texture", "feature", "n"] + (["variant"] if report.get("variants") else [])
                    + [f"R_{x}@{k}" for x in THRESHOLDS] + ["failures", "queries"], best_rows)]
    if report.get("variants"):
        var_rows = []
        for tex, t in report["textures"].items():
            b = report["best"].get(tex)
            if b is None:
                continue
            for r in t["results"]:
                if r["feature"] == b["feature"] and r["keypoints"] == b["keypoints"]:
                    var_rows.append([tex, variant_label(r)] + [percent(r["recall"][str(x)]) for x in THRESHOLDS]
                                    + [str(r["failures"]), f"{100 * r['score']:.1f}"])
        lines += ["", "## Improved BoW variants at each texture's best feature type and n", "",
                  table(["texture", "variant"] + [f"R_{x}@{k}" for x in THRESHOLDS] + ["failures", "score"], var_rows)]
    feature_rows = []
    for tex, t in report["textures"].items():
        cells = []
        for f in feats:
            b = best_setting([r for r in t["results"] if r["feature"] == f])
            cells.append(MISSING if b is None else f"{100 * b['score']:.1f} (n={b['keypoints']})")
        feature_rows.append([tex] + cells)
    lines += ["", "## Feature types (as the paper's Table 1): best score over n, per texture", "",
              table(["texture"] + list(feats), feature_rows)]
    count_rows = []
    for tex, t in report["textures"].items():
        b = report["best"].get(tex)
        if b is None:
            continue
        by_n: dict = {}
        for r in t["results"]:
            if r["feature"] == b["feature"] and (r["keypoints"] not in by_n or r["score"] > by_n[r["keypoints"]]["score"]):
                by_n[r["keypoints"]] = r
        count_rows.append([tex, b["feature"]] + [f"{100 * by_n[n]['score']:.1f}" if n in by_n else MISSING for n in ns])
    lines += ["", "## Keypoint counts (as the paper's Table 2): score of each n at the texture's best feature type", "",
              table(["texture", "feature"] + [f"n={n}" for n in ns], count_rows)]
    return "\n".join(lines) + "\n"


def main(conf: dict, data: Path, out_dir: Path) -> Path:
    """Sweep and write ``out_dir``/sweep.json and sweep.md.

    conf keys: ``features`` (names), ``keypoints`` (ints), ``k`` (int or None: scaled to the
    map size), ``max_queries``, ``textures`` (names or None), ``vocab_size``, ``branching``, ``seed``,
    ``soft`` (ints, default [1]) and ``geo_weights`` (floats, default [0]): the improved-BoW grid.
    """
    from tqdm import tqdm

    from groundret.retrieval.bow import BowConf
    from groundret.models.local_features import check_feature

    features = list(conf.get("features") or DEFAULT_FEATURES)
    keypoints = sorted({int(n) for n in (conf.get("keypoints") or DEFAULT_KEYPOINTS)})
    if any(n <= 0 for n in keypoints):
        raise InputError(None, "--keypoints values must be positive")
    max_queries = int(conf.get("max_queries") or DEFAULT_MAX_QUERIES)
    if max_queries <= 0:
        raise InputError(None, f"--max-queries must be positive, got {max_queries}")
    unavailable, usable = {}, []
    for f in features:
        try:
            check_feature(f)
            usable.append(f)
        except InputError as exc:
            if "unknown feature" in str(exc):
                raise
            unavailable[f] = str(exc)
            print(f"groundret: warning: skipping {f}: {exc}", file=sys.stderr)
    if not usable:
        raise InputError(None, "no usable feature type to sweep")
    base = BowConf(vocab_size=int(conf.get("vocab_size") or BowConf.vocab_size),
                   branching=int(conf.get("branching") or BowConf.branching), seed=int(conf.get("seed") or 0)).check()
    dataset = load_dataset(data, conf.get("textures"))
    textures = list(dataset.textures.values())
    k = int(conf.get("k") or dataset_k(textures))
    if k <= 0:
        raise InputError(None, f"--k must be a positive integer, got {k}")
    softs = sorted({int(m) for m in (conf.get("soft") or [1])})
    weights = sorted({float(g) for g in (conf.get("geo_weights") or [0.0])})
    if any(m < 1 for m in softs) or any(g < 0 for g in weights):
        raise InputError(None, "--soft values must be at least 1 and --geo-weights at least 0")
    variants = [(m, g) for m in softs for g in weights]
    report = {"k": k, "features": usable, "keypoints": keypoints, "max_queries": max_queries,
              "criterion": "mean of R_x@k over thresholds; ties: fewer failures, fewer keypoints",
              "split": "training sequences", "bow": {key: v for key, v in asdict(base).items() if key not in ("feature", "keypoints")},
              "unavailable": unavailable, "textures": {}, "best": {}}
    if variants != [(1, 0.0)]:
        report["variants"] = [{"soft": m, "geo_weight": g} for m, g in variants]
    bar = tqdm(total=len(textures) * len(usable) * len(keypoints) * len(variants), desc="sweep-bow", unit="setting",
               disable=not sys.stderr.isatty())
    try:
        for tex in textures:
            bar.set_postfix_str(tex.name)
            result = sweep_texture(tex, usable, keypoints, k, max_queries, base, bar, variants)
            if not result["results"]:
                print(f"groundret: warning: texture {tex.name} has no training sequence with poses; not tuned", file=sys.stderr)
            report["textures"][tex.name] = result
            report["best"][tex.name] = best_setting(result["results"])
    finally:
        bar.close()
    report["best"] = {t: b for t, b in report["best"].items() if b is not None}
    out_dir = Path(out_dir)
    atomic_write_json(out_dir / "sweep.json", report)
    atomic_write_text(out_dir / "sweep.md", markdown(report))
    return out_dir / "sweep.json"


def int_list(text: str) -> list[int]:
    """argparse type: ``\"100,200\"`` -> ``[100, 200]``."""
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integers") from None


def float_list(text: str) -> list[float]:
    """argparse type: ``"0,1.5"`` -> ``[0.0, 1.5]``."""
    try:
        return [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout) with training sequences and poses")
    parser.add_argument("--out", type=Path, required=True, help="output folder: sweep.json, sweep.md")
    parser.add_argument("--features", default=",".join(DEFAULT_FEATURES), help="comma-separated feature types (default: all six)")
    parser.add_argument("--keypoints", type=int_list, default=list(DEFAULT_KEYPOINTS),
                        help="comma-separated keypoint counts n (default 100,250,500,1000)")
    parser.add_argument("--k", type=int, default=None, help="k of R_x@k (default: scaled to the map size, 100 per 2,014 references)")
    parser.add_argument("--max-queries", type=int, default=DEFAULT_MAX_QUERIES, help="training queries per texture (default 200)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")
    parser.add_argument("--bow-vocab-size", type=int, default=None, help="vocabulary words (default 10000)")
    parser.add_argument("--bow-branching", type=int, default=None, help="vocabulary tree branching (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="k-means seed")
    parser.add_argument("--soft", type=int_list, default=[1],
                        help="improved BoW: soft-assignment widths M to try (default 1: plain)")
    parser.add_argument("--geo-weights", type=float_list, default=[0.0],
                        help="improved BoW: angle-vote weights G to try (default 0: plain)")


def run(args: argparse.Namespace) -> int:
    conf = {"features": parse_name_list(args.features), "keypoints": args.keypoints, "k": args.k,
            "max_queries": args.max_queries, "textures": parse_name_list(args.textures),
            "vocab_size": args.bow_vocab_size, "branching": args.bow_branching, "seed": args.seed,
            "soft": args.soft, "geo_weights": args.geo_weights}
    print(main(conf, args.data, args.out))
    return 0
