"""``groundviz demo``: the whole job on the embedded default, for a new user after ``make demo``.

Stages, each reused when its inputs are unchanged (keys recorded in ``DIR/stages.json``):

1. ``data``: the synthetic demo dataset, ``groundret.data.synth.generate(DIR/data, preset='demo')``;
2. ``retrieve-M`` for M in the methods (default DML with the shipped model, and BoW):
   ``DIR/retrievals/M.tsv`` via ``groundret.retrieval.retrieve.main``;
3. ``localize-M``: ``DIR/localization/M/`` via ``groundret.localization.localize.main`` (DML by default);
4. ``record``: ``DIR/demo.rrd`` via ``groundviz.recording.main``;
5. unless ``--no-serve``: the web viewer on 127.0.0.1 with the URL printed.

Nothing comes from the network.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

from groundret.cache import file_digest, make_key
from groundret.errors import InputError
from groundret.io import atomic_write_json

DEFAULTS = {
    "preset": "demo",
    # The two hardest textures and an easy one keep `make demo` to minutes on 2 cores;
    # `--textures all` runs every texture of the preset.
    "textures": ["concrete", "wood", "carpet"],
    "seed": 0,
    "methods": ["dml", "bow"],
    "localize": ["dml"],         # methods whose retrievals are localized
    "k": 20,                     # references retrieved per query
    "localize_k": 10,            # candidates matched per query
}


def _say(message: str) -> None:
    print(f"groundviz demo: {message}", file=sys.stderr, flush=True)


class Stages:
    """``DIR/stages.json``: stage name -> key of the inputs that made its outputs."""

    def __init__(self, root: Path) -> None:
        self.path = root / "stages.json"
        self.done: dict[str, str] = {}
        if self.path.exists():
            try:
                self.done = dict(json.loads(self.path.read_text(encoding="utf-8")))
            except (ValueError, TypeError):
                self.done = {}  # an unreadable record trusts nothing: every stage reruns

    def run(self, name: str, key: str, outputs: list[Path], make: Callable[[], object]) -> bool:
        """Run ``make`` unless ``name`` was finished with ``key`` and its outputs exist; True if it ran."""
        if self.done.get(name) == key and all(p.exists() for p in outputs):
            _say(f"{name}: reusing {', '.join(str(p) for p in outputs)}")
            return False
        self.done.pop(name, None)
        atomic_write_json(self.path, self.done)
        t0 = time.perf_counter()
        _say(f"{name} ...")
        make()
        self.done[name] = key
        atomic_write_json(self.path, self.done)
        _say(f"{name}: done in {time.perf_counter() - t0:.1f} s")
        return True


def _method_args(method: str, data: Path, out: Path, extra: list[str]) -> argparse.Namespace:
    """The method's options at their defaults, exactly as ``groundret retrieve`` would parse them."""
    from groundret.retrieval import retrieve

    parser = argparse.ArgumentParser()
    retrieve.add_arguments(parser)
    return parser.parse_args([str(data), "--method", method, "--out", str(out), *extra])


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
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(out)
    data = out / "data"

    data_key = make_key(stage="data", version=__version__, preset=conf["preset"], textures=conf["textures"], seed=conf["seed"])
    if data.exists() and "data" not in stages.done and any(data.iterdir()):
        raise InputError(data, "exists and was not made by groundviz demo; choose another --out")

    def make_data() -> None:
        from groundret.data.synth import generate

        if data.exists():
            shutil.rmtree(data)  # ours (stages.json says so) and out of date
        generate(data, preset=conf["preset"], textures=conf["textures"], seed=conf["seed"])

    stages.run("data", data_key, [data], make_data)
    dataset = load_dataset(data, check_images=False)
    prints = {name: tex.fingerprint() for name, tex in dataset.textures.items()}

    methods = available_methods(list(conf["methods"]))
    if not methods:
        raise InputError(None, "no retrieval method available for the demo")
    retrievals: dict[str, Path] = {}
    for m in methods:
        path = out / "retrievals" / f"{m}.tsv"
        args = _method_args(m, data, path, [])
        model = None
        if m == "dml":
            from groundret.retrieval.methods.dml import default_model

            model = file_digest(default_model())
        key = make_key(stage="retrieve", method=m, k=conf["k"], data=prints, model=model)

        def make(m=m, path=path, args=args) -> None:
            from groundret.retrieval import retrieve

            retrieve.main({"method": m, "k": conf["k"], "textures": None, "sequence": None, "args": args}, data, path)

        stages.run(f"retrieve-{m}", key, [path], make)
        retrievals[m] = path

    localizations: dict[str, Path] = {}
    wanted = [m for m in conf["localize"] if m in retrievals]
    if conf["localize"] and not wanted:  # e.g. DML skipped for a missing model: localize what there is
        wanted = [methods[0]]
        _say(f"localizing the {methods[0]} retrievals instead of {', '.join(conf['localize'])}")
    for m in wanted:
        folder = out / "localization" / m
        key = make_key(stage="localize", retrievals=file_digest(retrievals[m]), k=conf["localize_k"], data=prints)

        def make(m=m, folder=folder) -> None:
            from groundret.localization import localize

            localize.main({"mode": "retrievals", "k": conf["localize_k"]}, data, folder, retrievals[m])

        stages.run(f"localize-{m}", key, [folder / "poses.tsv"], make)
        localizations[m] = folder

    # Methods with a localization first: --localization pairs with --retrievals in order.
    order = [m for m in retrievals if m in localizations] + [m for m in retrievals if m not in localizations]
    files = [retrievals[m] for m in order]
    locs = [localizations[m] for m in order if m in localizations]
    rrd = out / "demo.rrd"
    from groundviz import recording

    rec_key = make_key(stage="record", files=[file_digest(p) for p in files], locs=[file_digest(p / "poses.tsv") for p in locs],
                       data=prints, conf=recording.DEFAULTS)
    stages.run("record", rec_key, [rrd], lambda: recording.main({}, data, files, rrd, locs))
    return {"data": data, "retrievals": files, "localization": locs, "recording": rrd}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo); reruns reuse it")
    parser.add_argument("--no-serve", action="store_true", help="write the outputs and exit")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind the viewer (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="viewer port (default 8080; a taken port moves to the next free one)")
    parser.add_argument("--textures", default=",".join(DEFAULTS["textures"]),
                        help="comma-separated textures of the preset, or 'all' (default: concrete,wood,carpet)")
    parser.add_argument("--methods", default=",".join(DEFAULTS["methods"]),
                        help="retrieval methods (default dml,bow; dml needs the shipped assets/models/dml_netvlad_demo.pt)")
    parser.add_argument("--localize", default=",".join(DEFAULTS["localize"]), help="methods whose retrievals are localized (default dml; '' for none)")
    parser.add_argument("--preset", default=DEFAULTS["preset"], help="synthetic preset (default demo)")
    parser.add_argument("--k", type=int, default=DEFAULTS["k"], help="references retrieved per query (default 20)")


def run(args: argparse.Namespace) -> int:
    from groundret.data.dataset import parse_name_list

    textures = parse_name_list(args.textures)
    conf = {"textures": "all" if textures == ["all"] else textures, "methods": parse_name_list(args.methods),
            "localize": parse_name_list(args.localize) or [], "preset": args.preset, "k": args.k}
    t0 = time.perf_counter()
    made = main(conf, args.out)
    _say(f"all stages done in {time.perf_counter() - t0:.1f} s; recording {made['recording']} "
         f"(open it with: rerun {made['recording']})")
    if args.no_serve:
        print(made["recording"])
        return 0
    from groundviz.app import serve_until_interrupted

    serve_until_interrupted(made["data"], made["retrievals"], made["localization"], args.host, args.port)
