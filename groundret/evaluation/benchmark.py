"""Stage: every method, retrieval and localization on one dataset, one report (``benchmark``).

Stages, in order (each writes files under ``OUT``):

1. ``sweep-bow``: tune BoW feature type and n per texture on the training sequences
   (skipped with ``--bow-tuned FILE``) -> ``sweep/sweep.json``;
2. ``retrieve-*``: dml (the default model or ``--model``), bow (tuned), imagenet, random on the
   evaluation sequences, and dml with ``rerank_factor x k`` candidates for re-ranking
   -> ``retrievals/<method>.tsv``; ``rerank-*``: dml and bow re-ranked on the map
   (``groundret map-rerank``) -> ``retrievals/<method>+map.tsv``;
3. ``bow-timing``: BoW extraction and query time per image, uncached -> ``bow_timing.json``;
4. ``localize-*``: localization against all references, the plain OpenCV baseline against all
   references (``opencv``), BoW / DML / random top-k, DML top-(factor x k) with ``rerank``,
   and all references and DML top-k (BoW top-k without a DML model) on the faiss matcher
   (``all-faiss``, ``dml-faiss``), the others on the default ``bf`` (the fastest exact back
   end for the size) -> ``localization/<mode>/localization.json``;
5. ``evaluate``: R_x@k of every retrieval file, the re-ranked ones included -> ``evaluation/``;
6. ``OUT/report.md`` and ``OUT/benchmark.json`` (``benchmark_report``): the comparison tables,
   plots and timings.

A NetVLAD DML model embeds only the textures it has heads for: on a dataset with other
texture names the dml stages are skipped with a warning (``--model`` gives one that has them).

Resumable (``groundret.stages``): each stage records in ``OUT/stages/<stage>.json`` a key over
everything that made its output (dataset fingerprint, parameters, digests of the files it read).
A stage whose outputs exist and whose record holds the same key is skipped, so a killed
benchmark resumes where it stopped, and a changed input re-runs exactly the stages it affects.

k defaults to the paper's k/R = 100/2,014 applied to the median map size (at most 100).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from groundret.retrieval.bow_sweep import int_list
from groundret.cache import file_digest, make_key
from groundret.data.dataset import load_dataset, parse_name_list
from groundret.errors import InputError
from groundret.evaluation.benchmark_report import LocRun, write_report
from groundret.io import atomic_write_json
from groundret.settings import named_paths
from groundret.stages import Runner, Stage

# what a rerun does after Ctrl-C (groundret.cli.interrupted_message)
ON_INTERRUPT = "rerun the same command to resume: finished stages are reused"

METHODS = ("dml", "bow", "imagenet", "random")
DEFAULT_RERANK_FACTOR = 3
DEFAULT_SWEEP_FEATURES = ("sift", "orb")  # the full six-feature sweep is `groundret sweep-bow` (minutes per texture)
DEFAULT_SWEEP_KEYPOINTS = (250, 500, 1000)
DEFAULT_SWEEP_QUERIES = 60
DEFAULT_TIMING_QUERIES = 10


def _say(message: str) -> None:
    print(f"benchmark: {message}", file=sys.stderr, flush=True)


def _digest(path: Path) -> str | None:
    return file_digest(path) if Path(path).is_file() else None


def dml_missing_heads(model_path: Path, textures: list[str]) -> list[str]:
    """The textures a DML checkpoint cannot embed: a NetVLAD model holds one head per
    texture it was trained on, the cnn family one network per texture (both listed in the
    config's ``heads``); the image CNNs embed any texture."""
    from groundret.models.checkpoint import read_checkpoint
    from groundret.models.dense_cnn import DENSE_MODELS, SHARED
    from groundret.models.netvlad import LOCAL_MODELS

    config = read_checkpoint(model_path)["config"]
    if config.get("backbone") not in (*LOCAL_MODELS, *DENSE_MODELS):
        return []
    heads = set(config.get("heads") or [])
    if SHARED in heads and config.get("backbone") in DENSE_MODELS:  # a cnn model for every floor
        return []
    return [t for t in textures if t not in heads]


def main(conf: dict, data: Path, out_dir: Path) -> Path:
    """Run the benchmark; returns ``out_dir``/report.md.

    conf keys: ``k`` (None: scaled), ``textures``, ``model`` (DML checkpoint or None: the
    shipped default; a missing default, or a model without a head for every texture, skips
    dml), ``bow_tuned`` (sweep.json or None: run the sweep), ``sweep_features``,
    ``sweep_keypoints``, ``sweep_queries``, ``imagenet_weights``, ``imagenet_backbone``, ``seed``,
    ``localization`` (bool), ``loc_sequence`` (None: the evaluation sequences),
    ``rerank_factor``, ``timing_queries``.
    """
    from groundret.retrieval import bow_sweep
    from groundret.evaluation import evaluate
    from groundret.localization import localize
    from groundret.retrieval import retrieve
    from groundret.retrieval.methods import dml as dml_method

    data = Path(data)
    out = Path(out_dir)
    textures = conf.get("textures")
    dataset = load_dataset(data, textures)
    tex_list = list(dataset.textures.values())
    k = int(conf.get("k") or bow_sweep.dataset_k(tex_list))
    if k <= 0:
        raise InputError(None, f"--k must be a positive integer, got {k}")
    factor = int(conf.get("rerank_factor") or DEFAULT_RERANK_FACTOR)
    if factor < 1:
        raise InputError(None, f"--rerank-factor must be at least 1, got {factor}")
    k_wide = min(max(len(t.database) for t in tex_list), factor * k)
    seed = int(conf.get("seed") or 0)
    fingerprint = make_key(**{t.name: t.fingerprint() for t in tex_list})
    common = {"data": fingerprint, "textures": list(dataset.textures)}

    model = conf.get("model")
    model_path = Path(model) if model else dml_method.default_model()
    if model and not model_path.is_file():
        raise InputError(model_path, "DML checkpoint not found")
    bow_tuned = conf.get("bow_tuned")
    if bow_tuned is not None:
        from groundret.retrieval.methods.bow import read_tuned

        read_tuned(Path(bow_tuned))  # a missing or malformed file fails before any work
    imagenet_weights = conf.get("imagenet_weights")
    if imagenet_weights is not None and not Path(imagenet_weights).is_file():
        raise InputError(imagenet_weights, "weights file not found")
    methods = list(conf.get("methods") or METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise InputError(None, f"--methods: unknown method {unknown[0]!r} (known: {', '.join(METHODS)})")
    have_dml = "dml" in methods and model_path.is_file()
    if "dml" in methods and not have_dml:
        _say(f"warning: no DML model ({model_path} missing; pass --model CKPT): dml stages skipped")
    missing_heads = dml_missing_heads(model_path, list(dataset.textures)) if have_dml else []
    if missing_heads:
        have_dml = False
        _say(f"warning: DML model {model_path} has no head for texture {', '.join(missing_heads)} "
             "(pass --model CKPT trained on them): dml stages skipped")

    rdir, ldir, edir = out / "retrievals", out / "localization", out / "evaluation"
    sweep_json = Path(bow_tuned) if bow_tuned is not None else out / "sweep" / "sweep.json"
    stages: list[Stage] = []

    sweep_conf = {"features": list(conf.get("sweep_features") or DEFAULT_SWEEP_FEATURES),
                  "keypoints": list(conf.get("sweep_keypoints") or DEFAULT_SWEEP_KEYPOINTS),
                  "max_queries": int(conf.get("sweep_queries") or DEFAULT_SWEEP_QUERIES),
                  "k": k, "textures": textures, "seed": seed}
    if bow_tuned is None:
        stages.append(Stage("sweep-bow", [sweep_json], {**common, **sweep_conf},
                            lambda: bow_sweep.main(sweep_conf, data, sweep_json.parent)))

    def retrieval_stage(name: str, method: str, kk: int, options: dict, flags: list[str], key: dict) -> Path:
        """``flags``: the options as ``groundret retrieve`` flags, the form earlier stage
        records hashed them in (so benchmark folders made before still resume)."""
        path = rdir / f"{name}.tsv"
        rconf = {"method": method, "k": kk, "textures": textures, "sequence": None, "options": options}
        stages.append(Stage(f"retrieve-{name}", [path], {**common, "method": method, "k": kk, "extra": flags,
                                                          "seed": seed, **key},
                            lambda: retrieve.main(rconf, data, path)))
        return path

    files: dict[str, Path] = {}
    if have_dml:
        dml_options = {"model": model_path}
        dml_key = {"model": _digest(model_path), **dml_method.ranking_inputs(dml_options)}
        files["dml"] = retrieval_stage("dml", "dml", k, dml_options, ["--model", str(model_path)], dml_key)
        files["dml-wide"] = retrieval_stage("dml-wide", "dml", k_wide, dml_options, ["--model", str(model_path)], dml_key)
    files["bow"] = retrieval_stage("bow", "bow", k, {"tuned": sweep_json, "seed": seed}, ["--bow-tuned", str(sweep_json)],
                                   {"tuned": (lambda: _digest(sweep_json))})
    if "imagenet" in methods:
        backbone = conf.get("imagenet_backbone") or "resnet18"
        cnn_options = {"backbone": backbone, "weights": Path(imagenet_weights) if imagenet_weights else None, "seed": seed}
        cnn_flags = ["--imagenet-backbone", backbone] + (["--imagenet-weights", str(imagenet_weights)] if imagenet_weights else [])
        files["imagenet"] = retrieval_stage("imagenet", "imagenet", k, cnn_options, cnn_flags,
                                       {"weights": _digest(imagenet_weights) if imagenet_weights else None})
    files["random"] = retrieval_stage("random", "random", k, {"seed": seed}, [], {})
    # dml and bow re-ranked on the map (groundret map-rerank, its defaults) -> retrievals/<method>+map.tsv
    from groundret.retrieval import map_rerank

    for name in [n for n in ("dml", "bow") if n in files]:
        path = rdir / f"{name}{map_rerank.SUFFIX}.tsv"
        stages.append(map_rerank.stage(name, data, files[name], path, common))
        files[f"{name}{map_rerank.SUFFIX}"] = path

    timing_path = out / "bow_timing.json"
    timing_queries = int(conf.get("timing_queries") or DEFAULT_TIMING_QUERIES)

    def bow_timing() -> None:
        from groundret.retrieval import bow
        from groundret.retrieval.methods.bow import read_tuned

        tuned = read_tuned(sweep_json)
        base = bow.BowConf(seed=seed)
        result = {}
        for t in tex_list:
            setting = tuned.get(t.name, {"feature": base.feature, "keypoints": base.keypoints})
            c = bow.BowConf(feature=setting["feature"], keypoints=setting["keypoints"], seed=seed).check()
            queries = [p for n in t.test_sequences for p in t.sequences[n].paths]
            step = max(1, len(queries) // max(timing_queries, 1))
            result[t.name] = {**setting, **bow.time_queries(t, queries[::step][:timing_queries], k, c)}
        atomic_write_json(timing_path, {"k": k, "textures": result, "cpu_count": os.cpu_count(),
                                        "torch_threads_env": os.environ.get("OMP_NUM_THREADS")})

    stages.append(Stage("bow-timing", [timing_path], {**common, "k": k, "n": timing_queries, "seed": seed,
                                                        "tuned": (lambda: _digest(sweep_json))}, bow_timing))

    loc_runs: dict[str, LocRun] = {}
    if conf.get("localization", True):
        from groundret.localization.conf import stage_conf
        from groundret.localization.opencv_baseline import BaselineConf

        loc_seq = conf.get("loc_sequence")

        def loc_stage(name: str, retrievals: Path | None, kk: int, rerank: bool = False, pipeline: str = "groundret",
                      matcher: str | None = None) -> None:
            target = ldir / name
            lconf = {"mode": "all" if retrievals is None else "retrievals", "k": kk, "rerank": rerank,
                     "textures": textures, "sequence": loc_seq, "pipeline": pipeline}
            if matcher is not None:
                lconf["matcher"] = matcher
            # The parameters in full: a changed default re-runs the stage.
            described = BaselineConf().describe() if pipeline == "opencv" else stage_conf(lconf).describe()
            outputs = [target / "localization.json"] + ([target / "reranked.tsv"] if rerank else [])
            stages.append(Stage(f"localize-{name}", outputs, {**common, "k": kk, "rerank": rerank, "sequence": loc_seq,
                                                               "retrievals": (lambda: _digest(retrievals)) if retrievals else None,
                                                               "pipeline": pipeline, "conf": described},
                                lambda: localize.main(lconf, data, target, retrievals)))
            loc_runs[name] = LocRun(target, retrievals, kk)

        top = "dml" if have_dml else "bow"  # the top-k row run on the same back end as all references
        loc_stage("all", None, k)
        loc_stage("opencv", None, k, pipeline="opencv")
        loc_stage("all-faiss", None, k, matcher="faiss")
        loc_stage("bow", files["bow"], k)
        if have_dml:
            loc_stage("dml", files["dml"], k)
        loc_stage(f"{top}-faiss", files[top], k, matcher="faiss")
        loc_stage("random", files["random"], k)
        if have_dml:
            loc_stage("dml-rerank", files["dml-wide"], k_wide, rerank=True)

    eval_files = [files[n] for n in ("dml", "dml+map", "bow", "bow+map", "imagenet", "random") if n in files]
    if "dml-rerank" in loc_runs:
        eval_files.append(loc_runs["dml-rerank"].folder / "reranked.tsv")
    stages.append(Stage("evaluate", [edir / "comparison.json"],
                        {**common, "k": k, "files": (lambda: [(str(p), _digest(p)) for p in eval_files])},
                        lambda: evaluate.main({"k": k, "plots": True}, data, edir, eval_files)))

    runner = Runner(out, _say)
    from tqdm import tqdm

    bar = tqdm(total=len(stages), desc="benchmark", unit="stage", disable=not sys.stderr.isatty())
    try:
        for i, stage in enumerate(stages, start=1):
            bar.set_postfix_str(stage.name)
            runner.run(stage, f"[{i}/{len(stages)}]")
            bar.update(1)
    finally:
        bar.close()
    return write_report(out, data, k, k_wide, factor, sweep_json, bow_tuned is not None, timing_path, loc_runs, edir, runner, conf)


# ----------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout) with training and evaluation sequences")
    parser.add_argument("--out", type=Path, required=True, help="output folder (report.md; rerun to resume)")
    parser.add_argument("--k", type=int, default=None, help="references per query (default: scaled to the map size, 100 per 2,014)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="retrieval methods to run (default: all four; bow and random always run, the others may be left out)")
    parser.add_argument("--model", type=Path, default=None, help="DML checkpoint (default: the shipped assets/models/dml_general_compact.pt)")
    parser.add_argument("--bow-tuned", type=Path, default=None, help="sweep.json with BoW settings (default: run a sweep)")
    parser.add_argument("--sweep-features", default=",".join(DEFAULT_SWEEP_FEATURES), help="feature types the sweep tries")
    parser.add_argument("--sweep-keypoints", type=int_list, default=list(DEFAULT_SWEEP_KEYPOINTS), help="keypoint counts the sweep tries")
    parser.add_argument("--sweep-queries", type=int, default=DEFAULT_SWEEP_QUERIES, help="training queries per texture in the sweep")
    parser.add_argument("--imagenet-backbone", default="resnet18", help="plain-CNN baseline backbone (default resnet18)")
    parser.add_argument("--imagenet-weights", type=Path, default=None, help="local ImageNet weights for the CNN baseline (default: untrained)")
    parser.add_argument("--no-localization", action="store_true", help="skip the localization stages")
    parser.add_argument("--loc-sequence", default=None, help="localize only this sequence (default: the evaluation sequences)")
    parser.add_argument("--rerank-factor", type=int, default=DEFAULT_RERANK_FACTOR, help="re-rank DML top (factor x k) by inliers (default 3)")
    parser.add_argument("--timing-queries", type=int, default=DEFAULT_TIMING_QUERIES, help="images per texture for the BoW timing")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random baseline, the CNN init and k-means")
    unseen = parser.add_argument_group("--unseen: the model for every floor on floors it never saw "
                                       "(groundret.evaluation.unseen; DATA: the procedural floors, left out one at a time)")
    unseen.add_argument("--unseen", action="store_true", help="run the unseen-floor benchmark instead (writes OUT/unseen.md)")
    unseen.add_argument("--extra", type=_paths, default=(), help="comma-separated procedural folders trained on besides "
                                                                 "DATA (other seeds, resolutions), the held-out family left out of them too")
    unseen.add_argument("--check", type=Path, help="the check photo set (groundret photos): trained on, and one row unseen")
    unseen.add_argument("--ground", type=Path, help="the ground photo set (groundret photos --set ground): never trained on")
    unseen.add_argument("--general", type=Path, help="the model for every floor for the ground rows (default: trained "
                                                     "here on DATA, --extra and --check)")
    unseen.add_argument("--train-minutes", type=float, default=6.0, help="minutes of each model trained here (default 6)")
    unseen.add_argument("--from-map-minutes", type=_minutes, default=(1.0, 3.0, 5.0),
                        help="marks of the --from-map adaptation, minutes (default 1,3,5)")
    unseen.add_argument("--per-floor", type=_sets, default={}, metavar="SET=CKPT,...",
                        help="per-floor models to compare with (sets: data, check, ground; default: trained here on each "
                             "floor's own sequences)")
    unseen.add_argument("--per-floor-minutes", type=float, default=3.3, help="minutes a floor of a per-floor model trained here (default 3.3)")
    unseen.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")


def _paths(text: str) -> tuple[Path, ...]:
    return tuple(Path(p) for p in text.split(",") if p.strip())


def _minutes(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated minutes, got {text!r}") from None


def _sets(text: str) -> dict:
    return named_paths(text, "SET=CKPT with SET data, check or ground", ("data", "check", "ground"))


def run_unseen(args: argparse.Namespace) -> int:
    from groundret.evaluation import unseen

    conf = unseen.UnseenConf(data=args.data, extra=tuple(args.extra), check=args.check, ground=args.ground,
                             general=args.general, train_minutes=args.train_minutes,
                             from_map_minutes=tuple(args.from_map_minutes), per_floor=dict(args.per_floor),
                             per_floor_minutes=args.per_floor_minutes,
                             bow_tuned={"data": args.bow_tuned} if args.bow_tuned else {},
                             k={"data": args.k} if args.k else {}, threads=args.threads, seed=args.seed)
    import shlex

    from groundret.io import atomic_write_text

    conf.check_inputs()
    command = getattr(args, "argv", None) or ["groundret", "benchmark", str(args.data), "--unseen", "--out", str(args.out)]
    atomic_write_text(Path(args.out) / "command.txt", shlex.join(command) + "\n")
    print(unseen.main(conf, args.out))
    return 0


def run(args: argparse.Namespace) -> int:
    if args.unseen:
        return run_unseen(args)
    for name in ("extra", "check", "ground", "general", "threads"):
        if getattr(args, name):
            raise InputError(None, f"--{name} goes with --unseen")
    conf = {"k": args.k, "textures": parse_name_list(args.textures), "methods": parse_name_list(args.methods), "model": args.model, "bow_tuned": args.bow_tuned,
            "sweep_features": parse_name_list(args.sweep_features), "sweep_keypoints": args.sweep_keypoints,
            "sweep_queries": args.sweep_queries, "imagenet_backbone": args.imagenet_backbone, "imagenet_weights": args.imagenet_weights,
            "localization": not args.no_localization, "loc_sequence": args.loc_sequence,
            "rerank_factor": args.rerank_factor, "timing_queries": args.timing_queries, "seed": args.seed}
    print(main(conf, args.data, args.out))
    return 0
