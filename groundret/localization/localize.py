"""Stage: initial localization by local-feature matching against candidate references.

For each query image (Micro-GPS style, Zhang et al. 2019):

1. features: local features of the query (SIFT by default; any ``groundret.models.local_features`` type);
2. matching: every query descriptor's nearest neighbours among the candidate references'
   descriptors (the top-k retrieved references, or all references of the texture), whose
   keypoints are placed in map pixels through the reference poses. Ratio test against the
   nearest neighbour that lies at a *different map location* (more than ``distinct_px``
   away): overlapping references see the same ground point several times, and a plain
   ratio test would reject exactly those matches;
3. voting: each match proposes a full query pose (rotation = the reference keypoint's angle
   in the map frame minus the query keypoint's angle; translation puts the query keypoint on
   the matched map point) and votes for the cell of the image centre on a grid of
   ``cell_px`` map pixels x ``angle_bin_deg`` degrees; the cell with most votes in its
   3x3x3 neighbourhood wins and only matches in that neighbourhood go on;
4. RANSAC: 2-point rigid (rotation + translation, no scale) hypotheses, MSAC scoring with an
   inlier threshold of ``inlier_px`` map pixels, then least squares on the inliers (iterated).

This module runs the stage; the map and its descriptor search are in ``texture_map``, steps
2-4 for one query in ``pose_estimation``, the parameters in ``conf``, and the files it writes
in ``groundret.formats``.

Outputs (SPEC section 4): ``DIR/localization.json`` and ``DIR/poses.tsv``; besides them
``DIR/details.tsv`` (per-query counts, failure reason, stage timings and the 3x3 pose) and,
with ``rerank``, ``DIR/reranked.tsv``: the candidates of each query re-ordered by their
inlier count (a RETRIEVALS.tsv that ``groundret evaluate`` scores as its own row).

poses.tsv: ``x_px, y_px`` is the image centre ``(W/2, H/2)`` mapped by the estimated pose,
``theta_deg = atan2(T[1,0], T[0,0])``. Without ground truth, ``success`` means "a pose was
found" and the error columns are empty.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from groundret.geometry import rigid as g2
from groundret.data.dataset import ImageSequence, Texture, load_dataset, parse_name_list, resolve_sequences
from groundret.errors import InputError
from groundret.formats import (LOCALIZE_STEPS, DetailRow, PoseRow, Retrievals, check_against_dataset, read_retrievals,
                               write_details, write_localization_summary, write_poses, write_retrievals)
from groundret.localization.conf import MATCHERS, LocalizeConf, make_conf
from groundret.localization.pose_estimation import localize_features
from groundret.localization.texture_map import Matcher, TextureMap, to_spec_pixels

DEFAULT_K = 100
SUCCESS_MM = 4.8
SUCCESS_DEG = 1.5


# ----------------------------------------------------------------------------- the stage
@dataclass
class Job:
    """The queries of one (texture, sequence) and, in retrievals mode, their candidates."""

    texture: Texture
    sequence: ImageSequence
    queries: list[str]
    candidates: list[list[int]] | None  # per query reference indices (best first); None = all


def _plan(conf: dict, data: Path, retrievals: Path | None) -> tuple[list[Job], Retrievals | None, int | None]:
    mode = conf.get("mode", "retrievals" if retrievals is not None else "all")
    if mode not in ("all", "retrievals"):
        raise InputError(None, f"mode must be 'all' or 'retrievals', got {mode!r}")
    k = conf.get("k", DEFAULT_K)
    k = None if k is None else int(k)
    if k is not None and k <= 0:
        raise InputError(None, f"--k must be a positive integer, got {k}")
    textures = conf.get("textures")
    sequence = conf.get("sequence")
    limit = conf.get("max_queries")
    if limit is not None and int(limit) <= 0:
        raise InputError(None, f"--max-queries must be a positive integer, got {limit}")
    limit = None if limit is None else int(limit)
    jobs: list[Job] = []
    if mode == "all":
        dataset = load_dataset(data, textures)
        for tex in dataset.textures.values():
            seqs = resolve_sequences(tex, sequence)
            if not seqs:
                print(f"groundret: warning: texture {tex.name} has no evaluation sequence; skipped", file=sys.stderr)
            for seq in seqs:
                jobs.append(Job(tex, seq, list(seq.paths)[:limit], None))
        return jobs, None, k
    if retrievals is None:
        raise InputError(None, "mode 'retrievals' needs a RETRIEVALS.tsv (--retrievals FILE)")
    ret = read_retrievals(retrievals)
    dataset = load_dataset(data, None)
    check_against_dataset(ret, dataset)
    if textures is not None:
        missing = [t for t in textures if t not in ret.textures()]
        if missing:
            raise InputError(retrievals, f"has no rows for texture {missing[0]!r}")
    if k is None:
        k = ret.k
    short: set[str] = set()
    for (tname, sname), block in ret.blocks.items():
        if textures is not None and tname not in textures:
            continue
        if sequence is not None and sname != sequence:
            continue
        tex = dataset.textures[tname]
        index = {p: i for i, p in enumerate(tex.database.paths)}
        cands = []
        queries = list(block)[:limit]
        for query in queries:
            res = block[query]
            if len(res.references) < k:
                short.add(tname)
            cands.append([index[r] for r in res.references[:k]])
        jobs.append(Job(tex, tex.sequences[sname], queries, cands))
    if sequence is not None and not jobs:
        raise InputError(retrievals, f"has no rows for sequence {sequence!r}")
    for tname in sorted(short):
        print(f"groundret: warning: {retrievals}: some queries of {tname} have fewer than k = {k} references; using those", file=sys.stderr)
    return jobs, ret, k


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def main(conf: dict, data: Path, out: Path, retrievals: Path | None = None) -> Path:
    """Localize every selected query; write ``out``/localization.json, poses.tsv, details.tsv.

    Args:
        conf: ``mode`` ('all' or 'retrievals'; default: 'retrievals' when ``retrievals`` is
            given), ``k`` (candidates per query from the retrievals file, default 100; in
            'all' mode only the length of reranked.tsv lists), ``feature`` (a feature name,
            a dict of FeatureConf fields or a FeatureConf; default SIFT 1000 keypoints),
            ``keypoints`` (max keypoints, overrides the feature's), ``rerank`` (bool: also
            write reranked.tsv), ``textures`` (list of names or None = all in the input),
            ``sequence`` (name or None = the evaluation sequences / every sequence in the
            retrievals file), and any LocalizeConf field (ratio, matcher, cell_px, ...).
        data: dataset folder (SPEC section 1).
        out: output folder.
        retrievals: RETRIEVALS.tsv for mode 'retrievals'.
    Returns:
        ``out`` (the folder).
    """
    from tqdm import tqdm

    from groundret.models.local_features import Extractor

    lconf = make_conf(conf)
    jobs, ret, k = _plan(conf, Path(data), None if retrievals is None else Path(retrievals))
    mode = "all" if ret is None else "retrievals"
    rerank = bool(conf.get("rerank", False))
    extractor = Extractor(lconf.feature)
    poses: list[tuple[tuple[str, str, str], PoseRow]] = []
    details: list[tuple[tuple[str, str, str], DetailRow]] = []
    reranked = Retrievals(method=(f"{ret.method}+rerank" if ret is not None else "all+rerank"),
                          meta={"k": k, "data": str(data), "reranked_from": str(retrievals) if ret is not None else "all",
                                "feature": lconf.feature.key()})
    per_texture: dict[str, dict[str, Any]] = {}
    maps: dict[str, tuple[TextureMap, Matcher | None, float]] = {}
    total = sum(len(j.queries) for j in jobs)
    bar = tqdm(total=total, desc="localize", unit="query", disable=not sys.stderr.isatty(), leave=False)
    # One texture's map (and index) in memory at a time: a microgps texture's is gigabytes.
    order = {name: i for i, name in enumerate(dict.fromkeys(j.texture.name for j in jobs))}
    jobs.sort(key=lambda j: order[j.texture.name])
    for job in jobs:
        tex = job.texture
        if tex.name not in maps:
            maps.clear()
            tmap = TextureMap.build(tex, lconf)
            t0 = time.perf_counter()
            matcher = Matcher(tmap.descriptors, lconf) if job.candidates is None else None
            maps[tex.name] = (tmap, matcher, (time.perf_counter() - t0) * 1e3)
        tmap, full_matcher, build_ms = maps[tex.name]
        agg = per_texture.setdefault(tex.name, {"queries": 0, "scored": 0, "localized": 0, "successes": 0,
                                                 "trans": [], "rot": [], "times": {s: [] for s in LOCALIZE_STEPS},
                                                 "failures": {}, "candidates": [], "index_build_ms": build_ms})
        gt_index = {p: i for i, p in enumerate(job.sequence.paths)}
        for qi, query in enumerate(job.queries):
            # RANSAC seeded per query: a query's result does not depend on what else runs.
            rng = np.random.default_rng([lconf.seed, zlib.crc32(f"{tex.name}/{query}".encode())])
            image = tex.load_image(query)
            t0 = time.perf_counter()
            qkps, qdesc = extractor(image)
            qkps = to_spec_pixels(qkps, lconf.feature)
            t_feat = (time.perf_counter() - t0) * 1e3
            if job.candidates is None:
                refs = np.arange(len(tex.database), dtype=np.int64)
                res = localize_features(qkps, qdesc, tex.image_size, tmap, full_matcher, None, lconf, rng, len(refs))
            else:
                refs = np.asarray(job.candidates[qi], np.int64)
                t1 = time.perf_counter()
                rows = tmap.rows(refs)
                matcher = Matcher(tmap.descriptors[rows], lconf)
                t_build = (time.perf_counter() - t1) * 1e3
                res = localize_features(qkps, qdesc, tex.image_size, tmap, matcher, rows, lconf, rng, len(refs))
                res.times["matching"] = res.times.get("matching", 0.0) + t_build  # gathering + index per query
            res.times["features"] = t_feat
            for s in ("matching", "voting", "ransac"):
                res.times.setdefault(s, 0.0)
            res.times["total"] = sum(res.times[s] for s in ("features", "matching", "voting", "ransac"))
            # scoring
            trans = rot = None
            seq = job.sequence
            success = res.pose is not None
            if seq.has_poses:
                agg["scored"] += 1
                if res.pose is not None:
                    trans, rot = g2.pose_errors(res.pose, seq.poses[gt_index[query]], tex.image_size, tex.mm_per_px)
                    success = trans < SUCCESS_MM and rot < SUCCESS_DEG
                    agg["trans"].append(trans)
                    agg["rot"].append(rot)
            agg["queries"] += 1
            agg["localized"] += res.pose is not None
            agg["successes"] += success
            agg["candidates"].append(res.candidates)
            if res.reason:
                agg["failures"][res.reason] = agg["failures"].get(res.reason, 0) + 1
            for s in LOCALIZE_STEPS:
                agg["times"][s].append(res.times[s])
            x = y = th = math.nan  # empty cells: no pose found
            if res.pose is not None:
                cx, cy = g2.apply(res.pose, np.array([[tex.image_size[0] / 2.0, tex.image_size[1] / 2.0]]))[0]
                x, y, th = float(cx), float(cy), g2.angle_deg(res.pose)
            key = (tex.name, seq.name, query)
            poses.append((key, PoseRow(bool(success), x, y, th, math.nan if trans is None else trans,
                                       math.nan if rot is None else rot)))
            details.append((key, DetailRow(res.reason, res.candidates, len(qkps), res.matches, res.votes, res.inliers,
                                           res.times, res.pose)))
            if rerank:
                order = sorted(range(len(refs)), key=lambda i: (-res.ref_inliers.get(int(refs[i]), 0),
                                                                 -res.ref_matches.get(int(refs[i]), 0), i))
                if k is not None:
                    order = order[:k]
                reranked.add(tex.name, seq.name, query, [tex.database.paths[int(refs[i])] for i in order],
                             [1.0 / (1.0 + res.ref_inliers.get(int(refs[i]), 0)) for i in order])
            bar.update(1)
    bar.close()

    report = {"mode": mode, "k": k if mode == "retrievals" else None,
              "retrievals": None if ret is None else {"file": str(retrievals), "method": ret.method},
              "conf": lconf.describe(), "success_mm": SUCCESS_MM, "success_deg": SUCCESS_DEG, "textures": {}}
    for name, agg in per_texture.items():
        n = agg["queries"]
        report["textures"][name] = {
            "queries": n,
            "success_rate": agg["successes"] / n if n else None,
            "median_translation_mm": _median(agg["trans"]),
            "median_rotation_deg": _median(agg["rot"]),
            "time_ms": {s: float(np.mean(v)) if v else None for s, v in agg["times"].items()},
            "time_ms_median": {s: _median(v) for s, v in agg["times"].items()},
            "scored": agg["scored"],
            "localized": agg["localized"],
            "successes": agg["successes"],
            "failures": agg["failures"],
            "candidates_mean": float(np.mean(agg["candidates"])) if agg["candidates"] else 0.0,
            "index_build_ms": agg["index_build_ms"] if mode == "all" else None,
        }
    tex_reports = list(report["textures"].values())
    rates = [t["success_rate"] for t in tex_reports if t["success_rate"] is not None]
    report["mean"] = {
        "success_rate": float(np.mean(rates)) if rates else None,
        "time_ms": {s: (float(np.mean([t["time_ms"][s] for t in tex_reports])) if tex_reports else None) for s in LOCALIZE_STEPS},
    }
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder")
    write_poses(out / "poses.tsv", poses)
    write_details(out / "details.tsv", details)
    if rerank:
        write_retrievals(out / "reranked.tsv", reranked)
    write_localization_summary(out / "localization.json", report)
    return out


# ----------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = LocalizeConf()
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--retrievals", type=Path, help="RETRIEVALS.tsv: match against each query's top-k references")
    src.add_argument("--all", action="store_true", help="match against all references of the texture")
    parser.add_argument("--k", type=int, default=DEFAULT_K, help="candidates per query from --retrievals (default 100)")
    parser.add_argument("--feature", default=d.feature.name, help=f"local feature type (default {d.feature.name})")
    parser.add_argument("--keypoints", type=int, default=d.feature.max_keypoints, help="strongest keypoints kept per image")
    parser.add_argument("--ratio", type=float, default=d.ratio, help="ratio-test threshold (default 0.8)")
    parser.add_argument("--matcher", choices=MATCHERS, default=d.matcher,
                        help="bf: exact nearest neighbours (faiss); flann: approximate kd-tree / LSH (default bf)")
    parser.add_argument("--cell-px", type=float, default=d.cell_px, help="voting cell size in map pixels")
    parser.add_argument("--inlier-px", type=float, default=d.inlier_px, help="RANSAC inlier threshold in map pixels")
    parser.add_argument("--min-inliers", type=int, default=d.min_inliers, help="fewer inliers is a failure")
    parser.add_argument("--rerank", action="store_true", help="also write DIR/reranked.tsv (candidates by inlier count)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")
    parser.add_argument("--sequence", help="sequence name (default: the evaluation sequences)")
    parser.add_argument("--max-queries", type=int, help="only the first N queries of each sequence (big maps)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")


def run(args: argparse.Namespace) -> int:
    conf = {"mode": "all" if args.all else "retrievals", "k": args.k, "feature": args.feature,
            "keypoints": args.keypoints, "ratio": args.ratio, "matcher": args.matcher, "cell_px": args.cell_px,
            "inlier_px": args.inlier_px, "min_inliers": args.min_inliers, "rerank": args.rerank,
            "textures": parse_name_list(args.textures), "sequence": args.sequence, "max_queries": args.max_queries}
    out = main(conf, args.data, args.out, args.retrievals)
    print(out / "localization.json")
    return 0
