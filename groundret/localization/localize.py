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

Each query is first tried at a coarse scale (``coarse_scale``, half the width: a quarter of
the pixels, and the references' features at that scale), where most queries find their pose
in a third of the time; the full-resolution tries (with a flattened illumination, then
against wider candidate sets) run only for the others.

This module runs the stage; a query's tries are in ``query_tries``, the map and its
descriptor search in ``texture_map``, steps 2-4 of one try in ``pose_estimation``, the parameters in ``conf``, and the files it writes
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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from groundret import parallel
from groundret.geometry import rigid as g2
from groundret.data.dataset import ImageSequence, Texture, load_dataset, parse_name_list, resolve_sequences
from groundret.errors import InputError
from groundret.formats import (DetailRow, PoseRow, Retrievals, check_against_dataset, read_retrievals,
                               write_details, write_localization_summary, write_poses, write_retrievals)
from groundret.localization.conf import LocalizeConf, for_rerank, make_conf, stage_conf
from groundret.localization.pose_estimation import WRONG_POSE
from groundret.localization.summary import TextureTally, mean_report
from groundret.localization.query_tries import level_state, localize_query
from groundret.localization.texture_map import backend_name

DEFAULT_K = 100
PIPELINES = ("groundret", "opencv")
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
    # per query, the retrieval's whole ranking where it runs past k (best first); None: none past k
    ranked: list[list[int]] | None = None


def deeper_ranking(ranked: Sequence[int] | None, k: int | None, depth: int) -> np.ndarray | None:
    """The deeper try's reference indices (``LocalizeConf.retrieval_depth``): the top ``depth`` x k
    of a retrieval's ranking ``ranked`` (best first), where it holds more than k; else None."""
    if ranked is None or k is None or depth <= 1 or len(ranked) <= k:
        return None
    return np.asarray(ranked[:depth * k], np.int64)


@dataclass(frozen=True)
class LocalizeJob:
    """One localize run, built once (by the command line, or from a stage's conf dict by
    ``from_dict``) and used as it is: the pipeline's settings and which queries go against what.

    mode: "all" or "retrievals" (None: "retrievals" where a RETRIEVALS.tsv is given); k: candidates
    per query from it (None: the file's k); pipeline: "groundret" or "opencv"; rerank: also write
    reranked.tsv; textures / sequence: None for all / the evaluation sequences; max_queries: the
    first N of each sequence (None: all).
    """

    settings: LocalizeConf = field(default_factory=LocalizeConf)
    mode: str | None = None
    k: int | None = DEFAULT_K
    pipeline: str = "groundret"
    rerank: bool = False
    textures: list[str] | None = None
    sequence: str | None = None
    max_queries: int | None = None
    feature_store: Path | None = None  # reference features read from this store (groundret index --feature-store)
    ray: parallel.RayConf = field(default_factory=parallel.RayConf)  # query batches fanned out on Ray (opt-in)

    @classmethod
    def from_dict(cls, conf: dict) -> "LocalizeJob":
        """The job of a conf dict (``main``'s keys, see there)."""
        return cls(stage_conf(conf), conf.get("mode"), conf.get("k", DEFAULT_K), conf.get("pipeline") or "groundret",
                   bool(conf.get("rerank", False)), conf.get("textures"), conf.get("sequence"), conf.get("max_queries"),
                   conf.get("feature_store"))


def _plan(job: LocalizeJob, data: Path, retrievals: list[Path] | None) -> tuple[list[Job], Retrievals | None, int | None]:
    mode = job.mode or ("retrievals" if retrievals is not None else "all")
    if mode not in ("all", "retrievals"):
        raise InputError(None, f"mode must be 'all' or 'retrievals', got {mode!r}")
    k = None if job.k is None else int(job.k)
    if k is not None and k <= 0:
        raise InputError(None, f"--k must be a positive integer, got {k}")
    textures = job.textures
    sequence = job.sequence
    limit = job.max_queries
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
    if not retrievals:
        raise InputError(None, "mode 'retrievals' needs a RETRIEVALS.tsv (--retrievals FILE)")
    dataset = load_dataset(data, None)
    rets = [read_retrievals(p) for p in retrievals]
    for r in rets:
        check_against_dataset(r, dataset)
    if textures is not None:
        missing = [t for t in textures if t not in rets[0].textures()]
        if missing:
            raise InputError(retrievals[0], f"has no rows for texture {missing[0]!r}")
    if k is None:
        k = rets[0].k
    ret = rets[0]
    if len(rets) > 1:  # the top k of each, interleaved: up to len x k candidates
        from groundret.retrieval.fusion import interleave

        ret = interleave(rets, k)
        k = ret.k
    short: set[str] = set()
    for (tname, sname), block in ret.blocks.items():
        if textures is not None and tname not in textures:
            continue
        if sequence is not None and sname != sequence:
            continue
        tex = dataset.textures[tname]
        index = {p: i for i, p in enumerate(tex.database.paths)}
        cands, ranked = [], []
        queries = list(block)[:limit]
        for query in queries:
            res = block[query]
            if len(res.references) < k and len(rets) == 1:  # fused lists are short where the methods agree
                short.add(tname)
            ranked.append([index[r] for r in res.references])
            cands.append(ranked[-1][:k])
        # a fused list past k is the union, not a ranking: no deeper try there
        jobs.append(Job(tex, tex.sequences[sname], queries, cands, ranked if len(rets) == 1 else None))
    if sequence is not None and not jobs:
        raise InputError(retrievals, f"has no rows for sequence {sequence!r}")
    for tname in sorted(short):
        print(f"groundret: warning: {retrievals}: some queries of {tname} have fewer than k = {k} references; using those", file=sys.stderr)
    return jobs, ret, k


def condition_of(sequence: str) -> str:
    """A query sequence's capture condition, by the Micro-GPS / synth naming: test_night -> night, test -> normal."""
    if sequence == "test":
        return "normal"
    return sequence.split("_", 1)[1] if sequence.startswith("test_") else sequence


def texture_state(tex: Texture, lconf: LocalizeConf, candidates: list | None, pipeline: str,
                  store: Any = None) -> tuple[dict[str, Any], float, str | None]:
    """What every query of one texture shares: (state, the index build time in ms, the
    nearest-neighbour back end's name or None): the OpenCV baseline, or the map and search of
    each scale the tries use (the coarse first try's beside the full resolution's)."""
    tconf = lconf.for_image(tex.image_size)  # pixel parameters and budgets for this image size
    # index_build_ms: the nearest-neighbour index alone, in both pipelines (not the references' features)
    if pipeline == "opencv":
        from groundret.localization.opencv_baseline import OpenCVBaseline

        baseline = OpenCVBaseline(tex)
        return {"texture": tex.name, "baseline": baseline}, baseline.build_ms["index_ms"], None
    passes = [[level_state(tex, c, candidates, store) for c in confs] for confs in lconf.tries(tex.image_size)]
    build_ms = sum(level["build_ms"] for levels in passes for level in levels)
    full = passes[0][-1]
    if store is not None:
        backend = "feature store, each query's candidates read alone"
    else:
        searched = (len(full["tmap"].descriptors) if candidates is None else  # rows of a top-k's references
                    len(full["tmap"].descriptors) * max(map(len, candidates), default=0) // max(1, len(tex.database)))
        backend = backend_name(tconf, full["tmap"].descriptors, searched)
    return {"texture": tex.name, "tconf": tconf, "passes": passes}, build_ms, backend


def localize_one(state: dict[str, Any], job: Job, qi: int, lconf: LocalizeConf, k: int | None, pipeline: str) -> Any:
    """The ``QueryOutcome`` of the ``qi``-th query of ``job`` (its step times and their total filled in)."""
    from groundret.models.local_features import image_contrast

    tex, query = job.texture, job.queries[qi]
    image = tex.load_image(query)
    refs = (np.arange(len(tex.database), dtype=np.int64) if job.candidates is None
            else np.asarray(job.candidates[qi], np.int64))
    if pipeline == "opencv":
        res = state["baseline"].localize(image, None if job.candidates is None else refs)
    else:
        deeper = deeper_ranking(None if job.ranked is None else job.ranked[qi], k, lconf.retrieval_depth)
        res = localize_query(state, tex, query, image, refs, job.candidates is None, lconf.seed, deeper)
    for s in ("features", "matching", "voting", "ransac"):
        res.times.setdefault(s, 0.0)
    res.times["total"] = sum(res.times[s] for s in ("features", "matching", "voting", "ransac"))
    if res.reason == "too few keypoints":
        res.reason = f"too few keypoints ({res.keypoints}, contrast {image_contrast(image):.0f} gray levels)"
    return res


@dataclass(frozen=True)
class Chunk:
    """Some queries of one job, localized as one Ray task (``localize_chunk``)."""

    job: Job
    settings: LocalizeConf
    k: int | None
    pipeline: str
    feature_store: Path | None


def replace_job(job: Job, rows: Sequence[int]) -> Job:
    """``job`` with only its queries ``rows`` (consecutive)."""
    rows = list(rows)
    pick = (lambda v: None if v is None else [v[i] for i in rows])
    return Job(job.texture, job.sequence, [job.queries[i] for i in rows], pick(job.candidates), pick(job.ranked))


def localize_chunk(chunk: Chunk) -> tuple[list[Any], float, str | None]:
    """A Ray task: (the outcomes of ``chunk``'s queries in order, the index build ms, the back end)."""
    store = None
    if chunk.feature_store is not None:
        from groundret.models.feature_store import FeatureStore

        store = FeatureStore(chunk.feature_store)
    state, build_ms, backend = texture_state(chunk.job.texture, chunk.settings, chunk.job.candidates, chunk.pipeline, store)
    out = [localize_one(state, chunk.job, qi, chunk.settings, chunk.k, chunk.pipeline) for qi in range(len(chunk.job.queries))]
    return out, build_ms, backend


def main(conf: "dict | LocalizeJob", data: Path, out: Path, retrievals: Path | Sequence[Path] | None = None) -> Path:
    """Localize every selected query; write ``out``/localization.json, poses.tsv, details.tsv.

    Args:
        conf: a ``LocalizeJob`` (the command line's), or a dict of its parts: ``mode`` ('all' or 'retrievals'; default: 'retrievals' when ``retrievals`` is
            given), ``k`` (candidates per query from the retrievals file, default 100; in
            'all' mode only the length of reranked.tsv lists), ``pipeline`` ('groundret',
            the default, or 'opencv': the plain OpenCV baseline of ``opencv_baseline``),
            ``feature`` (a feature name, a dict of FeatureConf fields or a FeatureConf;
            default: contrast-stretched SIFT, budget by image size), ``keypoints`` (max
            keypoints, overrides the budget), ``rerank`` (bool: also write reranked.tsv),
            ``textures`` (list of names or None = all in the input), ``sequence`` (name or
            None = the evaluation sequences / every sequence in the retrievals file), and any
            LocalizeConf field (ratio, matcher, cell_px, ...).
        data: dataset folder (SPEC section 1).
        out: output folder.
        retrievals: RETRIEVALS.tsv for mode 'retrievals', or several: their top k each,
            interleaved rank by rank (``groundret.retrieval.fusion``), up to k x files candidates.
    Returns:
        ``out`` (the folder).
    """
    from tqdm import tqdm

    job = conf if isinstance(conf, LocalizeJob) else LocalizeJob.from_dict(conf)
    lconf = job.settings.check()
    pipeline = job.pipeline
    if pipeline not in PIPELINES:
        raise InputError(None, f"unknown pipeline {pipeline!r} (known: {', '.join(PIPELINES)})")
    sources = None if retrievals is None else [Path(p) for p in ([retrievals] if isinstance(retrievals, (str, Path)) else retrievals)]
    jobs, ret, k = _plan(job, Path(data), sources)
    store = None
    if job.feature_store is not None:
        from groundret.models.feature_store import FeatureStore

        if ret is None or pipeline != "groundret":
            raise InputError(job.feature_store, "a feature store serves the groundret pipeline's top-k candidates "
                                                "(--retrievals); every reference would read the whole map")
        if lconf.descriptor_dims is not None:
            raise InputError(job.feature_store, "descriptor_dims fits its projection on the whole map; not with a feature store")
        if not Path(job.feature_store).is_dir():
            raise InputError(job.feature_store, "no such feature store (make one with groundret index --feature-store)")
        store = FeatureStore(job.feature_store)
        # the whole map is never read: no whole-map fallback, rings of at most max_ring_fraction of it
        lconf = replace(lconf, whole_map_fallback=False, bounded_rings=True)
    source_names = None if sources is None else ",".join(str(p) for p in sources)
    mode = "all" if ret is None else "retrievals"
    rerank = job.rerank
    poses: list[tuple[tuple[str, str, str], PoseRow]] = []
    details: list[tuple[tuple[str, str, str], DetailRow]] = []
    reranked = Retrievals(method=(f"{ret.method}+rerank" if ret is not None else "all+rerank"),
                          meta={"k": k, "data": str(data), "reranked_from": source_names if ret is not None else "all",
                                "feature": lconf.feature.key(), "pipeline": pipeline})
    tallies: dict[str, TextureTally] = {}
    total = sum(len(j.queries) for j in jobs)
    bar = tqdm(total=total, desc="localize", unit="query", disable=not sys.stderr.isatty(), leave=False)
    # One texture's map (and index) in memory at a time: a microgps texture's is gigabytes.
    order = {name: i for i, name in enumerate(dict.fromkeys(j.texture.name for j in jobs))}
    jobs.sort(key=lambda j: order[j.texture.name])
    state: dict[str, Any] = {}
    backends: dict[str, str] = {}  # texture -> the nearest-neighbour back end its matching ran on
    with parallel.cluster(job.ray) as pool:
        for part in jobs:
            tex = part.texture
            if pool is not None:  # the queries in one task per worker, each with its own state of the texture
                chunks = [Chunk(replace_job(part, piece), lconf, k, pipeline, job.feature_store)
                          for piece in parallel.split(range(len(part.queries)), pool.workers)]
                done = pool.map(localize_chunk, chunks)
                outcomes = [res for got, _, _ in done for res in got]
                if tex.name not in tallies:
                    tallies[tex.name] = TextureTally(index_build_ms=max(ms for _, ms, _ in done))
                    if done[0][2] is not None:  # as one process: the OpenCV baseline names none
                        backends[tex.name] = done[0][2]
            else:
                if state.get("texture") != tex.name:
                    state.clear()
                    built, build_ms, backend = texture_state(tex, lconf, part.candidates, pipeline, store)
                    state.update(built)
                    tallies[tex.name] = TextureTally(index_build_ms=build_ms)
                    if backend is not None:
                        backends[tex.name] = backend
                outcomes = (localize_one(state, part, qi, lconf, k, pipeline) for qi in range(len(part.queries)))
            tally = tallies[tex.name]
            gt_index = {p: i for i, p in enumerate(part.sequence.paths)}
            for qi, (query, res) in enumerate(zip(part.queries, outcomes)):
                refs = (np.arange(len(tex.database), dtype=np.int64) if part.candidates is None
                        else np.asarray(part.candidates[qi], np.int64))
                seq = part.sequence
                errors = None
                success = res.pose is not None
                if seq.has_poses and res.pose is not None:
                    errors = g2.pose_errors(res.pose, seq.poses[gt_index[query]], tex.image_size, tex.mm_per_px)
                    success = errors[0] < SUCCESS_MM and errors[1] < SUCCESS_DEG
                    if not success:
                        res.reason = f"{WRONG_POSE} ({errors[0]:.1f} mm, {errors[1]:.1f} deg)"
                tally.add(seq.name, condition_of(seq.name), bool(success), res.pose is not None, seq.has_poses, errors,
                          res.reason, res.candidates, res.times, res.whole_map, res.deeper)
                if res.whole_map and pool is None:  # the query that built the whole map's index is one of these
                    tally.whole_map_index_build_ms = sum(lv.get("fallback_build_ms", 0.0) for levels in state["passes"] for lv in levels)
                x = y = th = math.nan  # empty cells: no pose found
                if res.pose is not None:
                    cx, cy = g2.apply(res.pose, np.array([[tex.image_size[0] / 2.0, tex.image_size[1] / 2.0]]))[0]
                    x, y, th = float(cx), float(cy), g2.angle_deg(res.pose)
                key = (tex.name, seq.name, query)
                poses.append((key, PoseRow(bool(success), x, y, th, math.nan if errors is None else errors[0],
                                           math.nan if errors is None else errors[1])))
                details.append((key, DetailRow(res.reason, res.candidates, res.keypoints, res.matches, res.votes, res.inliers,
                                               res.times, res.pose)))
                if rerank:
                    ranked = sorted(range(len(refs)), key=lambda i: (-res.ref_inliers.get(int(refs[i]), 0),
                                                                      -res.ref_matches.get(int(refs[i]), 0), i))
                    if k is not None:
                        ranked = ranked[:k]
                    reranked.add(tex.name, seq.name, query, [tex.database.paths[int(refs[i])] for i in ranked],
                                 [1.0 / (1.0 + res.ref_inliers.get(int(refs[i]), 0)) for i in ranked])
                bar.update(1)
    bar.close()

    report = {"mode": mode, "k": k if mode == "retrievals" else None, "pipeline": pipeline,
              "retrievals": None if ret is None else {"file": source_names, "method": ret.method},
              "conf": lconf.describe(), "backends": backends, "success_mm": SUCCESS_MM, "success_deg": SUCCESS_DEG,
              "textures": {name: tally.report(mode) for name, tally in tallies.items()}}
    report["mean"] = mean_report(report["textures"])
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
# Named presets of ``localize --preset``: LocalizeConf settings over its defaults.
PRESETS: dict[str, dict] = {
    "default": {},
    # a top k's first ten candidates alone first, all k only where they find no pose
    "fast": {"first_candidates": 10},
    # maps of millions of descriptors: approximate inverted-file search, each reference's 100 strongest keypoints
    "big-map": {"matcher": "ivf", "map_keypoints": 100},
}
# the settings of --set besides LocalizeConf's own fields: the keypoint budget (0: by image size)
EXTRA_SETTINGS = {"keypoints": 0}


def settings(preset: str = "default", given: list[str] | None = None) -> tuple[dict, set[str]]:
    """The localization settings of the command line: LocalizeConf's defaults, then ``preset``,
    then ``given`` (NAME=VALUE entries). Returns (the settings, the names ``preset`` and ``given`` set)."""
    from dataclasses import fields

    from groundret.settings import merge_settings

    d = LocalizeConf()
    base = {f.name: getattr(d, f.name) for f in fields(LocalizeConf) if f.name != "feature"}
    kinds = {f.name: ("float" if "float" in str(f.type) else "int") for f in fields(LocalizeConf) if getattr(d, f.name) is None}
    out, named = merge_settings({**base, **EXTRA_SETTINGS}, PRESETS[preset], given or [], "localize", kinds=kinds)
    return out, named | set(PRESETS[preset])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = LocalizeConf()
    parser.add_argument("data", type=Path, nargs="?", help="dataset folder (SPEC layout)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--retrievals", type=Path, action="append",
                     help="RETRIEVALS.tsv: match against each query's top-k references; given twice or more, the top k of "
                          "each, interleaved rank by rank without repeats")
    src.add_argument("--all", action="store_true", help="match against all references of the texture")
    parser.add_argument("--k", type=int, default=DEFAULT_K, help="candidates per query from --retrievals (default 100)")
    parser.add_argument("--pipeline", choices=PIPELINES, default="groundret",
                        help="groundret (default) or opencv: the plain OpenCV baseline (SIFT, FLANN, estimateAffinePartial2D)")
    parser.add_argument("--feature", default=d.feature.name,
                        help=f"local feature type: sift, learned (the cnn model's dense descriptors on a grid of keypoints), "
                             f"sift+learned (SIFT's tries first; where none finds a pose, or one with fewer than "
                             f"{d.confirm_inliers} inliers, the learned feature's; of two poses the one with more inliers), "
                             f"orb, akaze, brisk, latch, brief (default {d.feature.name})")
    parser.add_argument("--feature-model", type=Path, default=None, metavar="CKPT",
                        help="the cnn-family model of the learned descriptor (groundret train, e.g. --from-map) "
                             "(default: the shipped assets/models/dml_general.pt)")
    parser.add_argument("--preset", choices=list(PRESETS), default="default",
                        help="named settings: default; fast: a top k's first ten candidates alone first; big-map: "
                             "approximate search and 100 keypoints a reference (default: default)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="one setting over the preset, e.g. ratio=0.8 or matcher=faiss (repeatable; see --show-settings)")
    parser.add_argument("--show-settings", action="store_true", help="print the settings at this preset and exit")
    parser.add_argument("--rerank", action="store_true", help="also write DIR/reranked.tsv (candidates by inlier count)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")
    parser.add_argument("--sequence", help="sequence name (default: the evaluation sequences)")
    parser.add_argument("--max-queries", type=int, help="only the first N queries of each sequence (default: all)")
    parser.add_argument("--feature-store", type=Path, default=None, metavar="DIR",
                        help="read the candidates' reference features from this store (groundret index --feature-store) "
                             "instead of holding the map's in memory; needs --retrievals (default: in memory)")
    parser.add_argument("--out", type=Path, help="output folder (required)")
    parallel.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from groundret.settings import print_settings

    values, named = settings(args.preset, args.set)
    if args.show_settings:
        print_settings(values)
        return 0
    if args.data is None:
        raise InputError(None, "a dataset folder is required")
    if not args.all and not args.retrievals:
        raise InputError(None, "give --retrievals RETRIEVALS.tsv (a top k) or --all (every reference)")
    if args.out is None:
        raise InputError(None, "--out is required")
    lconf = make_conf({**values, "keypoints": values["keypoints"] or None, "feature": args.feature,
                       "feature_model": args.feature_model})
    if args.rerank:
        lconf = for_rerank(lconf, "coarse_scale" in named)
    job = LocalizeJob(lconf, "all" if args.all else "retrievals", args.k, args.pipeline, args.rerank,
                      parse_name_list(args.textures), args.sequence, args.max_queries, args.feature_store,
                      parallel.from_args(args))
    out = main(job, args.data, args.out, args.retrievals)
    print(out / "localization.json")
    return 0
