"""``groundviz demo``: the whole job on the embedded default, for a new user after ``make demo``.

Stages, each reused when its inputs are unchanged (``groundret.stages``: keys recorded in
``DIR/stages/<stage>.json``; a ``DIR/stages.json`` from earlier versions is still honoured).
The inputs include the digest of the code each stage runs (``groundret.cache.code_digest``;
the generator's for the data). A run stopped at any moment (Ctrl-C, SIGKILL) resumes when
run again: finished stages are reused, and an interrupted ``data`` stage keeps the images
it finished; a ``DIR/data`` that no run of the demo started is refused, never deleted:

1. ``data``: the synthetic demo dataset, ``groundret.data.synth.generate.generate(DIR/data, preset='demo')``;
2. ``retrieve-M`` for M in the methods (default DML with the shipped model, and BoW):
   ``DIR/retrievals/M.tsv`` via ``groundret.retrieval.retrieve.main``;
3. ``rerank-M`` for M in ``map_rerank`` (default DML where it retrieves): ``DIR/retrievals/M+map.tsv``, the retrieval
   re-ranked on the map via ``groundret.retrieval.map_rerank.main`` (its defaults);
4. ``localize-M``: ``DIR/localization/M/`` via ``groundret.localization.localize.main`` (DML by default);
5. ``record``: ``DIR/demo.rrd`` via ``groundviz.recording.main``;
6. unless ``--no-serve``: the web viewer on 127.0.0.1 with the URL printed.

Nothing comes from the network.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from groundret.cache import code_digest, file_digest
from groundret.errors import InputError
from groundret.stages import Messages, Runner, Stage

# what a rerun does after Ctrl-C (groundret.cli.interrupted_message)
ON_INTERRUPT = "rerun the same command to resume: finished stages are reused"

DEFAULTS = {
    "preset": "demo",
    # The two hardest textures and an easy one keep `make demo` to minutes on 2 cores;
    # `--textures all` runs every texture of the preset.
    "textures": ["concrete", "wood", "carpet"],
    "seed": 0,
    "methods": ["dml", "bow"],
    "map_rerank": None,          # methods also shown re-ranked on the map (as M+map); None: dml where retrieved
    "localize": ["dml"],         # methods whose retrievals are localized
    "k": 20,                     # references retrieved per query
    "localize_k": 10,            # candidates matched per query
}


def _say(message: str) -> None:
    print(f"groundviz demo: {message}", file=sys.stderr, flush=True)


# The demo's own progress lines (a stage is one line each way, no position).
MESSAGES = Messages(start="{name} ...", reused="{name}: reusing {outputs}", done="{name}: done in {seconds:.1f} s")


def available_methods(methods: list[str]) -> list[str]:
    """Drop DML (loudly) where the shipped model is missing."""
    out = []
    for m in methods:
        if m == "dml":
            from groundret.retrieval.methods.dml import default_model

            if not default_model().is_file():
                _say(f"warning: the shipped DML model {default_model()} is missing; DML skipped")
                continue
        out.append(m)
    return out


def main(conf: dict, out: Path) -> dict:
    """Run (or reuse) every stage under ``out``; returns the paths of what it made.

    conf keys: see DEFAULTS.
    """
    from groundret import __version__
    from groundret.data.dataset import load_dataset

    conf = {**DEFAULTS, **{k: v for k, v in conf.items() if v is not None}}
    if conf["textures"] == "all":
        conf["textures"] = None  # the preset's own list
    if conf["map_rerank"] is None:
        conf["map_rerank"] = [m for m in ("dml",) if m in conf["methods"]]
    unknown = [m for m in conf["map_rerank"] if m not in conf["methods"]]
    if unknown:
        raise InputError(None, f"--map-rerank: {unknown[0]!r} is not among the retrieval methods ({', '.join(conf['methods'])})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Runner(out, _say, MESSAGES, legacy=out / "stages.json")
    data = out / "data"

    if data.exists() and not stages.has_record("data") and any(data.iterdir()):
        raise InputError(data, "exists and was not made by groundviz demo; choose another --out")
    from groundret.data.synth.generate import generate, generator_digest

    def make_data() -> None:
        if data.exists() and not resuming:
            shutil.rmtree(data)  # ours (its stage record says so) and out of date
        generate(data, preset=conf["preset"], textures=conf["textures"], seed=conf["seed"])

    data_stage = Stage("data", [data], {"version": __version__, "preset": conf["preset"], "textures": conf["textures"],
                                        "seed": conf["seed"], "generator": generator_digest()}, make_data)
    # The same data stage, killed earlier: generate keeps the images it finished.
    resuming = stages.recorded_key("data") == stages.key(data_stage)
    stages.run(data_stage)
    dataset = load_dataset(data, check_images=False)
    prints = {name: tex.fingerprint() for name, tex in dataset.textures.items()}

    methods = available_methods(list(conf["methods"]))
    if not methods:
        raise InputError(None, "no retrieval method available for the demo")
    from groundret.retrieval import map_rerank

    retrievals: dict[str, Path] = {}
    for m in methods:
        path = out / "retrievals" / f"{m}.tsv"
        model = None
        if m == "dml":
            from groundret.retrieval.methods.dml import default_model

            model = file_digest(default_model())

        def make(m=m, path=path) -> None:
            from groundret.retrieval import retrieve

            # Every option at the default of `groundret retrieve`.
            retrieve.main({"method": m, "k": conf["k"], "textures": None, "sequence": None}, data, path)

        stages.run(Stage(f"retrieve-{m}", [path], {"method": m, "k": conf["k"], "data": prints, "model": model,
                                                   "code": code_digest("groundret.retrieval.retrieve")}, make,
                         key_name="retrieve"))
        retrievals[m] = path
        if m in conf["map_rerank"]:  # right after its source, so the viewer lists the two together
            path = out / "retrievals" / f"{m}{map_rerank.SUFFIX}.tsv"
            stages.run(map_rerank.stage(m, data, retrievals[m], path, {"data": prints,
                                        "code": code_digest("groundret.retrieval.map_rerank")}, key_name="rerank"))
            retrievals[f"{m}{map_rerank.SUFFIX}"] = path

    localizations: dict[str, Path] = {}
    wanted = [m for m in conf["localize"] if m in retrievals]
    if conf["localize"] and not wanted:  # e.g. DML skipped for a missing model: localize what there is
        wanted = [methods[0]]
        _say(f"localizing the {methods[0]} retrievals instead of {', '.join(conf['localize'])}")
    for m in wanted:
        folder = out / "localization" / m

        def make(m=m, folder=folder) -> None:
            from groundret.localization import localize

            localize.main({"mode": "retrievals", "k": conf["localize_k"]}, data, folder, retrievals[m])

        stages.run(Stage(f"localize-{m}", [folder / "poses.tsv"], {"retrievals": file_digest(retrievals[m]),
                                                                   "k": conf["localize_k"], "data": prints,
                                                                   "code": code_digest("groundret.localization.localize")},
                         make, key_name="localize"))
        localizations[m] = folder

    # Methods with a localization first: --localization pairs with --retrievals in order.
    order = [m for m in retrievals if m in localizations] + [m for m in retrievals if m not in localizations]
    files = [retrievals[m] for m in order]
    locs = [localizations[m] for m in order if m in localizations]
    rrd = out / "demo.rrd"
    from groundviz import recording

    rec_inputs = {"files": [file_digest(p) for p in files], "locs": [file_digest(p / "poses.tsv") for p in locs],
                  "data": prints, "conf": recording.DEFAULTS, "code": code_digest("groundviz.recording")}
    stages.run(Stage("record", [rrd], rec_inputs, lambda: recording.main({}, data, files, rrd, locs)))
    return {"data": data, "retrievals": files, "localization": locs, "recording": rrd}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo); reruns reuse it")
    parser.add_argument("--no-serve", action="store_true", help="write the outputs and exit")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind the viewer (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="viewer port (default 8080; a taken port moves to the next free one)")
    parser.add_argument("--textures", default=",".join(DEFAULTS["textures"]),
                        help="comma-separated textures of the preset, or 'all' (default: concrete,wood,carpet)")
    parser.add_argument("--methods", default=",".join(DEFAULTS["methods"]),
                        help="retrieval methods (default dml,bow; dml needs the shipped assets/models/dml_general_compact.pt)")
    parser.add_argument("--map-rerank", default=None,
                        help="methods whose retrievals are also re-ranked on the map, shown as M+map (default dml; '' for none)")
    parser.add_argument("--localize", default=",".join(DEFAULTS["localize"]),
                        help="methods whose retrievals are localized, M+map among them (default dml; '' for none)")
    parser.add_argument("--preset", default=DEFAULTS["preset"], help="synthetic preset (default demo)")
    parser.add_argument("--k", type=int, default=DEFAULTS["k"], help="references retrieved per query (default 20)")


def run(args: argparse.Namespace) -> int:
    from groundret.data.dataset import parse_name_list

    textures = parse_name_list(args.textures)
    conf = {"textures": "all" if textures == ["all"] else textures, "methods": parse_name_list(args.methods),
            "map_rerank": None if args.map_rerank is None else parse_name_list(args.map_rerank) or [],
            "localize": parse_name_list(args.localize) or [], "preset": args.preset, "k": args.k}
    t0 = time.perf_counter()
    made = main(conf, args.out)
    _say(f"all stages done in {time.perf_counter() - t0:.1f} s; recording {made['recording']} "
         f"(open it with: rerun {made['recording']})")
    if args.no_serve:
        print(made["recording"])
        return 0
    from groundviz.app import serve_until_interrupted

    try:
        serve_until_interrupted(made["data"], made["retrievals"], made["localization"], args.host, args.port)
    except KeyboardInterrupt:  # Ctrl-C is how the viewer is meant to stop: the work is all done
        _say(f"viewer stopped; the outputs stay in {args.out}")
    return 0
