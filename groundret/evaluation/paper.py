"""Stage: the paper's Table 3, Figs. 5 and 6 and localization timings in one resumable run (``paper``).

Stages, in order (each writes files under ``OUT``; ``groundret.stages`` records them, so a
killed run resumes where it stopped and a changed input re-runs exactly what it affects):

1. ``data`` (with ``--synth PRESET``): ``groundret synth`` into DATA (resumable by itself: the
   images already drawn are kept) -> ``DATA/<texture>/database.txt``;
2. ``train-<family>``: every learned family of ``groundret train`` on the training sequences,
   each with its own time budget (``--family-minutes``) or step count -> ``models/<family>.pt``.
   A killed training stage continues from its own partial state (``--resume`` of ``train``);
   ``project-<family>`` (the families of ``--compact``, by default the cnn family): ``groundret
   project`` of that model, with the shipped default's settings, -> ``models/<family>_compact.pt``,
   which that family's retrieval then searches (the full 4,096-d region vectors of the cnn family
   cost 2 x 900 queries x 50 x N references x 50 x 4,096 = 37 to 75 TFLOP of best-pair search a
   texture at the paper's N = 2,014-4,043);
3. ``sweep-bow``: plain BoW tuned per texture on the training sequences -> ``sweep/sweep.json``;
   ``sweep-bow-geo``: the improved BoW (soft assignment x angle-vote weight) tuned the same way
   -> ``sweep_geo/sweep.json``;
4. ``retrieve-<method>`` at k = 100: ``dml`` (sift_netvlad), ``dml-<family>`` (the other
   families), ``bow``, ``bow-geo`` and ``random`` -> ``retrievals/<method>.tsv``; ``rerank-<method>``
   (``--map-rerank``, by default all but random): re-ranked on the map -> ``retrievals/<method>+map.tsv``;
5. ``evaluate-<method>`` -> ``retrieval/<method>/report.json`` (SPEC section 4), and
   ``evaluate`` of all of them together -> ``evaluation/`` (R_0@k over k, correct against
   available below / at least 40 % overlap);
6. ``localize-<mode>``: all references, DML top-k, BoW top-k -> ``localization/<mode>/localization.json``;
7. ``results.paper.md`` and ``paper.json`` beside the paper's numbers, with the wall time
   (the recorded stage times) and the peak memory (``memory.json``: the process's peak
   resident size after each stage, over every invocation).
"""
from __future__ import annotations

import argparse
import resource
import sys
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

from groundret.cache import file_digest, make_key
from groundret.data.dataset import parse_name_list
from groundret.errors import InputError
from groundret.evaluation.paper_stages import (DEFAULT_COMPACT, DEFAULT_COMPACT_DIMS, DEFAULT_COMPACT_POWER,
                                               DEFAULT_COMPACT_PQ, compact_conf, compact_families, localize_settings,
                                               method_settings, project_model, run_localize)
from groundret.io import atomic_write_json
from groundret.retrieval.bow_sweep import float_list, int_list
from groundret.retrieval.map_rerank import SUFFIX as MAP_SUFFIX
from groundret.settings import named_paths
from groundret.stages import Runner, Stage

# what a rerun does after Ctrl-C (groundret.cli.interrupted_message)
ON_INTERRUPT = "rerun the same command to resume: finished stages are reused"

DEFAULT_K = 100
# NetVLAD over SIFT and the pixels-in CPU CNN family (one network for every texture, as the paper)
DEFAULT_FAMILIES = ("sift_netvlad", "cnn")
DEFAULT_FAMILY_MINUTES = 20.0
DEFAULT_SWEEP_FEATURES = ("sift", "orb")
DEFAULT_SWEEP_KEYPOINTS = (500, 1000)
DEFAULT_SWEEP_QUERIES = 60
DEFAULT_GEO_SOFT = (1, 3)
DEFAULT_GEO_WEIGHTS = (0.0, 1.0, 4.0)
# "all" references, or the top k of one of this run's retrievals: NetVLAD's ("dml"), the cnn
# family's (the default DML model of `groundret retrieve`), BoW's
DEFAULT_LOCALIZE = ("all", "dml", "dml-cnn", "dml-cnn+map", "bow")
FIXED_RETRIEVALS = ("bow", "bow-geo", "random")


def map_reranked(conf: dict, files: dict) -> list[str]:
    """The retrievals of this run that are re-ranked on the map: --map-rerank's, or by default
    every one but random's."""
    given = conf.get("map_rerank")
    return [n for n in files if (n in given if given is not None else n != "random")]


def family_minutes(text: str) -> dict[str, float]:
    """argparse type of --family-minutes: ``"5"`` (every family) or ``"5,cnn=20"`` (cnn 20, the
    rest 5) -> {"*": 5.0, "cnn": 20.0}."""
    out: dict[str, float] = {}
    try:
        for part in (t.strip() for t in text.split(",")):
            if part:
                name, _, value = part.rpartition("=")
                out[name.strip() or "*"] = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not MINUTES or a list of FAMILY=MINUTES") from None
    return out


def _minute_entries(conf: dict) -> dict:
    """conf's --family-minutes as {family or "*": minutes} (a plain number: {"*": it}; none: {})."""
    given = conf.get("family_minutes")
    return given if isinstance(given, dict) else {} if given is None else {"*": given}


def minutes_of(conf: dict, family: str) -> float:
    """A family's training budget in minutes: its own entry of --family-minutes, else the entry
    for every family, else DEFAULT_FAMILY_MINUTES (a plain number: every family)."""
    given = _minute_entries(conf)
    return float(given.get(family, given.get("*", DEFAULT_FAMILY_MINUTES)))


def given_models(text: str) -> dict[str, Path]:
    """argparse type of --models: ``"general=assets/models/dml_general_compact.pt"`` (comma-separated
    NAME=FILE entries) -> {"general": Path(...)}."""
    return named_paths(text, "NAME=MODEL_FILE")


def retrieval_name(family: str) -> str:
    """The name of a learned family's retrieval in this run (its file, report and localize mode)."""
    return "dml" if family == "sift_netvlad" else f"dml-{family}"


def _say(message: str) -> None:
    print(f"paper: {message}", file=sys.stderr, flush=True)


def peak_rss_mb() -> float:
    """The peak resident set size so far of this process or its largest finished child
    (``synth``'s workers), in MB (Linux reports kB)."""
    return max(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) / 1024.0


def _family_settings(family: str, conf: dict) -> Any:
    """What ``groundret train`` of ``family`` runs with under this ``conf``, defaults resolved:
    a ``NetVladConf`` (sift_netvlad), a ``DenseConf`` (cnn), or the image CNN's options dict.
    The training stage's key holds it, so a changed default retrains that family."""
    from groundret.models.dense_cnn import DENSE_MODELS, dense_conf
    from groundret.models.netvlad import LOCAL_MODELS, conf_with

    if family in LOCAL_MODELS:
        return conf_with(steps=conf.get("steps"), seed=conf.get("seed"))
    if family in DENSE_MODELS:
        return dense_conf(steps=conf.get("steps"), seed=conf.get("seed"))
    from groundret.training.cnn import DEFAULTS

    return {**DEFAULTS, "backbone": family, "textures": conf.get("textures"), "seed": conf.get("seed"),
            "steps": conf.get("steps")}


def _settings_key(settings: Any) -> dict:
    return asdict(settings) if is_dataclass(settings) else dict(settings)


def _train(family: str, settings: Any, data: Path, out: Path, conf: dict, resume: bool) -> None:
    """Train ``family`` with its resolved ``settings`` (``_family_settings``) into ``out``."""
    from groundret.models.dense_cnn import DENSE_MODELS
    from groundret.models.netvlad import LOCAL_MODELS

    minutes = conf.get("minutes")
    if family in LOCAL_MODELS:
        from groundret.training import netvlad

        netvlad.main(settings, data, out, conf.get("textures"), minutes, conf.get("threads"), out.with_suffix(".json"),
                     f"groundret paper (family {family})", resume=resume)
        return
    if family in DENSE_MODELS:
        from groundret.training import dense

        dense.main(settings, data, out, conf.get("textures"), None if conf.get("steps") else minutes, conf.get("threads"),
                   out.with_suffix(".json"), command=f"groundret paper (family {family})", resume=resume)
        return
    from groundret.training import cnn

    cnn.main({**settings, "minutes": None if conf.get("steps") else minutes, "threads": conf.get("threads"),
              "card": out.with_suffix(".json"), "command": f"groundret paper (family {family})"}, data, out, resume=resume)


def check_conf(conf: dict) -> None:
    """Every option checked before any work: one line and exit status 2 on bad input."""
    from groundret.models.backbones import BACKBONES
    from groundret.models.dense_cnn import DENSE_MODELS
    from groundret.models.netvlad import LOCAL_MODELS

    if conf.get("k") is not None and int(conf["k"]) <= 0:
        raise InputError(None, f"--k must be a positive integer, got {conf.get('k')}")
    families = list(conf.get("families") or [])
    for f in families:
        if f not in LOCAL_MODELS and f not in DENSE_MODELS and f not in BACKBONES:
            raise InputError(None, f"--families: unknown family {f!r} "
                                   f"(known: {', '.join([*LOCAL_MODELS, *DENSE_MODELS, *BACKBONES])})")
    def must_be_trained(option: str, name: str) -> None:
        if name not in families:
            raise InputError(None, f"{option}: {name!r} is not one of the --families ({', '.join(families) or 'none'})")

    for name, value in _minute_entries(conf).items():
        if name != "*":
            must_be_trained("--family-minutes", name)
        if not value > 0:
            raise InputError(None, f"--family-minutes must be positive, got {value:g}" if name == "*"
                                   else f"--family-minutes must be positive, got {name}={value:g}")
    for name in conf.get("compact") or []:
        must_be_trained("--compact", name)
    settings = compact_conf(conf, Path())
    dims, pq = settings["dims"], settings["pq"]
    if dims <= 0 or pq < 0 or (pq and dims % pq):
        raise InputError(None, f"--compact-dims must be positive and a multiple of --compact-pq (0: no codes), got {dims} and {pq}")
    for name in ("family_steps", "loc_queries", "sweep_queries", "threads", "first_candidates"):
        value = conf.get(name)
        if value is not None and not (value >= 0 if name == "first_candidates" else value > 0):
            raise InputError(None, f"--{name.replace('_', '-')} must be {'0 (off) or more' if name == 'first_candidates' else 'positive'}, got {value}")
    for name, path in (conf.get("models") or {}).items():
        if retrieval_name(name) in [retrieval_name(f) for f in families] or name in FIXED_RETRIEVALS:
            raise InputError(None, f"--models: {name!r} is the name of a retrieval this run makes; choose another")
        if not Path(path).is_file():
            raise InputError(path, "--models: no such model file")
    known = ["all", *(retrieval_name(f) for f in [*LOCAL_MODELS, *DENSE_MODELS, *BACKBONES, *(conf.get("models") or {})]),
             *FIXED_RETRIEVALS]
    for name in conf.get("map_rerank") or []:
        if name not in known[1:]:
            raise InputError(None, f"--map-rerank: unknown retrieval {name!r} (known: {', '.join(dict.fromkeys(known[1:]))})")
    known += [f"{n}{MAP_SUFFIX}" for n in known[1:]]
    for mode in conf.get("localize") or []:
        if mode not in known:
            raise InputError(None, f"--localize: unknown mode {mode!r} (known: {', '.join(dict.fromkeys(known))})")


def main(conf: dict, data: Path, out_dir: Path) -> Path:
    """Run (or resume) the paper run; returns ``out_dir``/results.paper.md. ``conf``: the
    command-line options (see ``add_arguments``) under their argparse names."""
    from groundret.data.dataset import load_dataset
    from groundret.evaluation import evaluate
    from groundret.evaluation.paper_report import write_results
    from groundret.models.dense_cnn import DENSE_MODELS
    from groundret.retrieval import bow_sweep, retrieve
    from groundret.retrieval.methods import dml

    check_conf(conf)
    data, out = Path(data), Path(out_dir)
    runner = Runner(out, _say)
    seed = int(conf.get("seed") or 0)
    textures = conf.get("textures")
    memory_path = out / "memory.json"
    memory: dict = {}
    if memory_path.exists():
        import json

        try:
            memory = dict(json.loads(memory_path.read_text(encoding="utf-8")))
        except (ValueError, TypeError, OSError):
            memory = {}

    def run(stage: Stage) -> None:
        runner.run(stage, f"[{stage.name}]")
        if stage.name not in runner.reused:
            memory[stage.name] = peak_rss_mb()
            atomic_write_json(memory_path, memory)

    if conf.get("synth"):
        from groundret.data.synth.generate import generate

        synth = {"preset": conf["synth"], "textures": textures, "seed": seed, "resolution": conf.get("resolution"),
                 "area_m2": conf.get("area_m2")}
        overrides = {k: synth[k] for k in ("resolution", "area_m2") if synth[k] is not None}
        run(Stage("data", [data], synth,
                  lambda: generate(data, conf["synth"], textures, seed, **overrides)))
    dataset = load_dataset(data, textures)
    tex_list = list(dataset.textures.values())
    if not tex_list:
        raise InputError(data, "no texture folder")
    k = int(conf.get("k") or DEFAULT_K)
    common = {"data": make_key(**{t.name: t.fingerprint() for t in tex_list}), "textures": list(dataset.textures)}

    def digest(path: Path):
        return lambda: file_digest(path) if Path(path).is_file() else None

    # 2. training, one stage per family (then the compact form of those in --compact)
    models: dict[str, Path] = {}
    for family in conf.get("families") or []:
        path = out / "models" / f"{family}.pt"
        tconf = {"minutes": minutes_of(conf, family), "steps": conf.get("family_steps"),
                 "seed": seed, "textures": textures, "threads": conf.get("threads")}
        settings = _family_settings(family, tconf)
        stage = Stage(f"train-{family}", [path], {**common, "family": family,
                                                   **{k2: v for k2, v in tconf.items() if k2 != "threads"},
                                                   "settings": _settings_key(settings),
                                                   "one_network": family in DENSE_MODELS}, lambda: None)
        resume = runner.recorded_key(stage.name) == runner.key(stage)  # a killed run of these inputs: continue it
        stage.action = (lambda f=family, s=settings, p=path, c=tconf, r=resume: _train(f, s, data, p, c, r))
        run(stage)
        models[family] = path
    given = {name: Path(path) for name, path in (conf.get("models") or {}).items()}  # trained elsewhere
    forms: dict[str, dict] = {}  # retrieval name -> the projection its model is (for the report)
    for family in compact_families(conf):
        source, path = models[family], out / "models" / f"{family}_compact.pt"
        pconf = forms[retrieval_name(family)] = compact_conf(conf, source)
        run(Stage(f"project-{family}", [path], {**common, **{n: str(v) for n, v in pconf.items()},
                                                  "source": digest(source)},
                  lambda c=pconf, p=path: project_model(c, data, p, _say)))
        models[family] = path

    # 3. BoW sweeps on the training sequences
    sweep_base = {"features": list(conf.get("sweep_features") or DEFAULT_SWEEP_FEATURES),
                  "keypoints": list(conf.get("sweep_keypoints") or DEFAULT_SWEEP_KEYPOINTS),
                  "max_queries": int(conf.get("sweep_queries") or DEFAULT_SWEEP_QUERIES), "k": k,
                  "textures": textures, "seed": seed}
    sweeps = {"bow": (out / "sweep", sweep_base),
              "bow-geo": (out / "sweep_geo", {**sweep_base, "soft": list(conf.get("geo_soft") or DEFAULT_GEO_SOFT),
                                              "geo_weights": list(conf.get("geo_weights") or DEFAULT_GEO_WEIGHTS)})}
    for name, (folder, sconf) in sweeps.items():
        run(Stage(f"sweep-{name}", [folder / "sweep.json"], {**common, **sconf},
                  lambda f=folder, c=sconf: bow_sweep.main(c, data, f)))

    # 4. retrievals at k
    files: dict[str, Path] = {}
    plans: list[tuple[str, str, dict, dict]] = []
    for family, path in [*models.items(), *given.items()]:
        name = retrieval_name(family)
        plans.append((name, "dml", {"model": path}, {"model": digest(path), **dml.ranking_inputs({"model": path})}))
    for name, (folder, _) in sweeps.items():
        plans.append((name, "bow", {"tuned": folder / "sweep.json", "seed": seed}, {"tuned": digest(folder / "sweep.json")}))
    plans.append(("random", "random", {"seed": seed}, {}))
    for name, method, options, key in plans:
        path = out / "retrievals" / f"{name}.tsv"
        rconf = {"method": method, "k": k, "textures": textures, "sequence": None, "options": options}
        run(Stage(f"retrieve-{name}", [path], {**common, "method": method, "k": k, "seed": seed,
                                               "options": {o: str(v) for o, v in options.items()}, **key,
                                               "settings": method_settings(method, options)},
                  lambda c=rconf, p=path: retrieve.main(c, data, p)))
        files[name] = path

    # 4b. map-consistent re-ranking (groundret map-rerank) of the retrievals of --map-rerank
    from groundret.retrieval import map_rerank

    for name in map_reranked(conf, files):
        path = out / "retrievals" / f"{name}{MAP_SUFFIX}.tsv"
        run(map_rerank.stage(name, data, files[name], path, common, k))
        files[f"{name}{MAP_SUFFIX}"] = path

    # 5. evaluation: one report per method (SPEC section 4), then the comparison plots
    for name, path in files.items():
        target = out / "retrieval" / name
        run(Stage(f"evaluate-{name}", [target / "report.json"], {**common, "k": k, "file": digest(path)},
                  lambda p=path, t=target: evaluate.main({"k": k, "plots": False}, data, t, [p])))
    edir = out / "evaluation"
    run(Stage("evaluate", [edir / "comparison.json"] if len(files) > 1 else [edir / "report.json"],
              {**common, "k": k, "files": lambda: [(n, file_digest(p)) for n, p in files.items()]},
              lambda: evaluate.main({"k": k, "plots": True}, data, edir, list(files.values()))))

    # 6. localization
    loc: dict[str, Path] = {}
    for mode in DEFAULT_LOCALIZE if conf.get("localize") is None else conf["localize"]:
        retrievals = None if mode == "all" else files.get(mode)
        if mode != "all" and retrievals is None:
            _say(f"warning: no {mode} retrievals (family not trained): localize-{mode} skipped")
            continue
        target = out / "localization" / mode
        lconf = {"mode": "all" if retrievals is None else "retrievals", "k": k, "textures": textures,
                 "sequence": conf.get("loc_sequence"), "max_queries": conf.get("loc_queries")}
        # given only (a run without them keeps its stage keys); all references have no first candidates
        lconf.update({n: conf[n] for n in ("matcher", "first_candidates")
                      if conf.get(n) is not None and not (n == "first_candidates" and retrievals is None)})
        run(Stage(f"localize-{mode}", [target / "localization.json"],
                  {**common, **{n: v for n, v in lconf.items() if n != "textures"},
                   "retrievals": digest(retrievals) if retrievals else None, "settings": localize_settings(lconf)},
                  lambda c=lconf, t=target, r=retrievals: run_localize(c, data, t, r)))
        loc[mode] = target
    budgets = {f: minutes_of(conf, f) for f in conf.get("families") or []}  # each family's, for the report's cuts
    return write_results(out, data, {**conf, "family_budgets": budgets, "compact_forms": forms,
                                     "given_models": {retrieval_name(n): p for n, p in given.items()}}, k, tex_list, files,
                         loc, runner, memory)


# ----------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from groundret.localization.conf import MATCHERS
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout); made by --synth if given")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/paper"), help="output folder (default benchmarks/paper; rerun to resume)")
    parser.add_argument("--synth", choices=["tiny", "demo", "microgps", "warehouse"], default=None,
                        help="generate DATA first with this preset (the paper's scale: microgps)")
    parser.add_argument("--resolution", default=None, help="with --synth: image size WxH (cut: e.g. 320x240)")
    parser.add_argument("--area-m2", type=float, default=None, help="with --synth: mapped area per texture (cut: fewer references)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")
    parser.add_argument("--k", type=int, default=DEFAULT_K, help="references per query (default 100, as the paper)")
    parser.add_argument("--families", default=",".join(DEFAULT_FAMILIES),
                        help=f"learned families to train (groundret train --backbone; default {','.join(DEFAULT_FAMILIES)}; '' for none)")
    parser.add_argument("--family-minutes", type=family_minutes, default={"*": DEFAULT_FAMILY_MINUTES},
                        help=f"time budget of each family's training, all its textures together (default "
                             f"{DEFAULT_FAMILY_MINUTES:g}); FAMILY=MINUTES entries set one family's, e.g. 5,cnn=20")
    parser.add_argument("--models", type=given_models, default={},
                        help="models trained elsewhere (groundret train) whose retrieval this run adds as dml-NAME, "
                             "e.g. general=assets/models/dml_general_compact.pt (default: none)")
    parser.add_argument("--family-steps", type=int, default=None, help="train each family for N steps instead (sift_netvlad: per texture)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads for training")
    parser.add_argument("--sweep-features", default=",".join(DEFAULT_SWEEP_FEATURES), help="feature types the BoW sweeps try")
    parser.add_argument("--sweep-keypoints", type=int_list, default=list(DEFAULT_SWEEP_KEYPOINTS), help="keypoint counts the BoW sweeps try")
    parser.add_argument("--sweep-queries", type=int, default=DEFAULT_SWEEP_QUERIES, help="training queries per texture in the sweeps")
    parser.add_argument("--geo-soft", type=int_list, default=list(DEFAULT_GEO_SOFT), help="improved BoW: soft-assignment widths to try")
    parser.add_argument("--geo-weights", type=float_list, default=list(DEFAULT_GEO_WEIGHTS), help="improved BoW: angle-vote weights to try")
    parser.add_argument("--localize", default=",".join(DEFAULT_LOCALIZE), help="localization modes: all, or a retrieval of this run: dml (sift_netvlad), dml-<family>, bow, bow-geo, random, "
                             "any of them re-ranked on the map (<name>+map) "
                             f"(default {','.join(DEFAULT_LOCALIZE)}; '' for none)")
    parser.add_argument("--map-rerank", default=None,
                        help="retrievals of this run also re-ranked on the map (groundret map-rerank) as <name>+map "
                             "(default: every one but random; '' for none)")
    parser.add_argument("--compact", default=None,
                        help="families whose retrieval searches their compact form (groundret project) instead of the full "
                             f"embedding (default: {','.join(DEFAULT_COMPACT)} where trained, the shipped default's kind; '' for none)")
    parser.add_argument("--compact-dims", type=int, default=DEFAULT_COMPACT_DIMS,
                        help=f"groundret project --dims of the compact forms (default {DEFAULT_COMPACT_DIMS})")
    parser.add_argument("--compact-pq", type=int, default=DEFAULT_COMPACT_PQ,
                        help=f"groundret project --pq of the compact forms (default {DEFAULT_COMPACT_PQ}; 0: float32 vectors)")
    parser.add_argument("--compact-power", type=float, default=DEFAULT_COMPACT_POWER,
                        help=f"groundret project --power of the compact forms (default {DEFAULT_COMPACT_POWER:g}: plain PCA)")
    parser.add_argument("--loc-queries", type=int, default=None, help="localize only the first N queries of each sequence (cut)")
    parser.add_argument("--loc-sequence", default=None, help="localize only this sequence (default: the evaluation sequences)")
    parser.add_argument("--loc-matcher", choices=MATCHERS, default=None, help="groundret localize --matcher (default bf)")
    parser.add_argument("--first-candidates", type=int, help="groundret localize --first-candidates of a top k (default off)")
    parser.add_argument("--seed", type=int, default=0, help="seed of data, training, k-means and the random baseline")


def run(args: argparse.Namespace) -> int:
    conf = {"synth": args.synth, "resolution": args.resolution, "area_m2": args.area_m2,
            "textures": parse_name_list(args.textures), "k": args.k, "families": parse_name_list(args.families) or [],
            "family_minutes": args.family_minutes, "models": args.models, "family_steps": args.family_steps, "threads": args.threads,
            "sweep_features": parse_name_list(args.sweep_features), "sweep_keypoints": args.sweep_keypoints,
            "sweep_queries": args.sweep_queries, "geo_soft": args.geo_soft, "geo_weights": args.geo_weights,
            "localize": parse_name_list(args.localize) or [],
            "map_rerank": None if args.map_rerank is None else parse_name_list(args.map_rerank) or [],
            "compact": None if args.compact is None else parse_name_list(args.compact) or [], "compact_dims": args.compact_dims, "compact_pq": args.compact_pq,
            "compact_power": args.compact_power, "loc_queries": args.loc_queries, "loc_sequence": args.loc_sequence,
            "matcher": args.loc_matcher, "first_candidates": args.first_candidates, "seed": args.seed, "argv": (getattr(args, "argv", None) or [])[2:]}
    print(main(conf, args.data, args.out))
    return 0
