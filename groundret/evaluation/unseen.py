"""``groundret benchmark --unseen``: the model for every floor on floors its training never saw.

Rows (each an unseen floor, its evaluation sequences as queries):

* **leave one floor out** on the procedural families: for each family F of ``data``, a model
  trained as the shipped one is (``groundret train``, one network, batches mixing floors) on
  every training folder's floors but F's (``data`` and the ``extra`` folders: the same
  families at other seeds and resolutions), and the ``check`` photo set; tested on F in ``data``;
* the ``check`` photo set: a model trained on the procedural folders alone;
* the ``ground`` photo set: the ``general`` model (the shipped one: trained on the procedural
  folders and ``check``; ``ground`` is never trained on).

Columns: that model as it is (searched in each map's own whitening, the retrieval default), and
the same with ``--map-whitening 0`` (``unwhitened``: its vectors as the network makes them); adapted by ``groundret train --from-map`` (the floor's map alone,
its training sequences never read) for each of ``from_map_minutes``, from one run validated and
saved at each mark; the per-floor model trained on the floor's own posed sequences
(``per_floor``: a shipped one per set where given, else trained here, ``per_floor_minutes`` a
floor); Bag-of-Words (``bow_tuned`` where given for the set: its per-texture feature and
keypoint budget, else the defaults), the improved BoW (the same with the angle vote,
``--bow-geo-weight`` ``IMPROVED_GEO_WEIGHT``) and random. Every DML column uses full
embeddings with the model's region vectors. Every figure is R_x@k of SPEC section 2.

Resumable: each model, retrieval and evaluation is a stage of ``groundret.stages`` under
``OUT``; ``OUT/unseen.json`` and ``OUT/unseen.md`` are written at the end from whatever is done.
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundret.errors import InputError
from groundret.io import atomic_write_json, atomic_write_text

IMPROVED_GEO_WEIGHT = 4.0  # the angle vote's weight the BoW sweep picked on five of the six demo textures
COLUMNS = ("generalized", "from-map", "per-floor", "bow", "bow-improved", "random")


@dataclass(frozen=True)
class UnseenConf:
    """What ``groundret benchmark --unseen`` runs (see the module doc)."""

    data: Path
    extra: tuple[Path, ...] = ()
    check: Path | None = None
    ground: Path | None = None
    general: Path | None = None            # the model for the ground rows (default: train it here)
    train_minutes: float = 6.0             # each leave-one-out model, and the check row's
    from_map_minutes: tuple[float, ...] = (1.0, 3.0, 5.0)
    per_floor: dict = field(default_factory=dict)  # set ("data", "check", "ground") -> per-floor checkpoint
    per_floor_minutes: float = 3.3
    bow_tuned: dict = field(default_factory=dict)  # set -> sweep.json
    k: dict = field(default_factory=dict)          # set -> k (default: scaled to the map, 100 per 2,014, at least 5)
    threads: int | None = None
    seed: int = 0

    def check_inputs(self) -> "UnseenConf":
        if not self.train_minutes > 0 or not self.per_floor_minutes > 0:
            raise InputError(None, "--train-minutes and --per-floor-minutes must be positive")
        if not self.from_map_minutes or any(not m > 0 for m in self.from_map_minutes):
            raise InputError(None, f"--from-map-minutes must be positive numbers, got {list(self.from_map_minutes)}")
        for path in (self.data, *self.extra, self.check, self.ground):
            if path is not None and not Path(path).is_dir():
                raise InputError(path, "dataset folder not found")
        for path in (self.general, *self.per_floor.values(), *self.bow_tuned.values()):
            if path is not None and not Path(path).is_file():
                raise InputError(path, "file not found")
        return self


def _say(message: str) -> None:
    print(f"groundret benchmark: {message}", file=sys.stderr, flush=True)


def _k_for(texture: Any, conf: UnseenConf, group: str) -> int:
    from groundret.retrieval.bow_sweep import dataset_k

    return int(conf.k.get(group) or max(5, dataset_k([texture])))


def main(conf: UnseenConf, out: Path) -> Path:
    """Run the unseen-floor benchmark into ``out``; returns ``out``/unseen.md."""
    from groundret.cache import make_key
    from groundret.data.dataset import load_dataset
    from groundret.retrieval.methods.dml import ranking_inputs
    from groundret.stages import Runner, Stage

    conf = conf.check_inputs()
    out = Path(out)
    runner = Runner(out, _say)
    # the baselines first (they take no time budget, so what runs beside them changes nothing but
    # their wall time), then the models, whose training is bounded by minutes
    baselines: list[Stage] = []
    stages: list[Stage] = []
    sets = {"data": conf.data, "check": conf.check, "ground": conf.ground}
    datasets = {g: load_dataset(p) for g, p in sets.items() if p is not None}
    procedural = [conf.data, *conf.extra]
    families = list(datasets["data"].textures)
    check_names = list(datasets["check"].textures) if "check" in datasets else []
    mdir, rdir, edir = out / "models", out / "retrievals", out / "evaluation"
    minutes = tuple(sorted(set(float(m) for m in conf.from_map_minutes)))
    rows: list[dict] = []  # one per unseen floor: its group, name, folder, k and the files of each column

    def fingerprint(folders: list[Path], names: list[str] | None) -> str:
        parts = {}
        for f in folders:
            ds = load_dataset(f, check_images=False)
            parts[str(f)] = {n: t.fingerprint() for n, t in ds.textures.items() if names is None or n in names}
        return make_key(**parts)

    def train_stage(name: str, folders: list[Path], names: list[str] | None, per_floor: bool = False,
                    minutes_total: float | None = None) -> Path:
        from groundret.models.dense_cnn import DenseConf, dense_conf
        from groundret.training import dense

        path = mdir / f"{name}.pt"
        # the shipped model's recipe (groundret train ... --val-every 2000); per floor: the defaults
        dc = DenseConf() if per_floor else dense_conf(wide_augment=True, warmup_val_every=2000, val_every=2000)
        budget = minutes_total if minutes_total is not None else conf.train_minutes
        stages.append(Stage(f"train-{name}", [path], {"data": fingerprint(folders, names), "names": names,
                                                      "per_floor": per_floor, "minutes": budget,
                                                      "conf": json.loads(json.dumps(dc.__dict__))},
                            lambda: dense.main(dc, folders, path, names, budget, conf.threads,
                                               card=path.with_suffix(".json"), per_floor=per_floor,
                                               command=f"groundret benchmark --unseen (stage train-{name})")))
        return path

    def from_map_stage(name: str, folder: Path, floor: str, init: Path) -> list[Path]:
        from groundret.models.dense_cnn import DenseConf, dense_conf
        from groundret.training import dense

        paths = [mdir / f"{name}+map{m:g}.pt" for m in minutes]
        target = mdir / f"{name}+map.pt"

        def run() -> None:
            from groundret.models.checkpoint import load_model

            # as groundret train DATA --from-map --init MODEL --minutes M: the model's architecture, the
            # default training settings
            run_conf = dense_conf(wide_augment=True)
            base = load_model(init).model.conf
            dc = dense_conf(**{**base.__dict__, **{k: getattr(run_conf, k) for k in dense.INIT_TRAINING_FIELDS}})

            def save(seconds: float, net: Any) -> None:
                _write_shared(paths[min(range(len(minutes)), key=lambda i: abs(60.0 * minutes[i] - seconds))], net, dc, [floor])

            dense.main(run_conf, [folder], target, [floor], max(minutes), conf.threads, card=target.with_suffix(".json"),
                       from_map=True, init=init, milestones=tuple(60.0 * m for m in minutes), at_milestone=save,
                       command=f"groundret benchmark --unseen (stage from-map-{name})")

        stages.append(Stage(f"from-map-{name}", paths, {"data": fingerprint([folder], [floor]), "init": lambda: _digest(init),
                                                       "minutes": list(minutes),
                                                       "conf": json.loads(json.dumps(DenseConf().__dict__))}, run))
        return paths

    def retrieve_stage(name: str, folder: Path, floor: str, method: str, k: int, options: dict, key: dict) -> Path:
        from groundret.retrieval import retrieve

        path = rdir / f"{name}.tsv"
        rconf = {"method": method, "k": k, "textures": [floor], "sequence": None, "options": options}
        (stages if method == "dml" else baselines).append(Stage(f"retrieve-{name}", [path], {"data": fingerprint([folder], [floor]), "method": method, "k": k,
                                                         **key}, lambda: retrieve.main(rconf, folder, path)))
        return path

    def evaluate_stage(name: str, folder: Path, floor: str, k: int, tsv: Path, baseline: bool = False) -> Path:
        from groundret.evaluation import evaluate

        target = edir / name
        (baselines if baseline else stages).append(Stage(f"evaluate-{name}", [target / "report.json"],
                            {"data": fingerprint([folder], [floor]), "k": k, "file": lambda: _digest(tsv)},
                            lambda: evaluate.main({"k": k, "plots": False}, folder, target, [tsv])))
        return target / "report.json"

    def floor_row(group: str, floor: str, model: Path, per_floor: Path | None) -> None:
        folder = sets[group]
        texture = datasets[group].textures[floor]
        k = _k_for(texture, conf, group)
        tag = f"{group}-{floor}"
        cells: dict[str, Path] = {}

        def dml(column: str, ckpt: Path, **given: Any) -> None:
            options = {"model": ckpt, **given}
            tsv = retrieve_stage(f"{tag}-{column}", folder, floor, "dml", k, options,
                                 {"model": lambda: _digest(ckpt), **ranking_inputs(options)})
            cells[column] = evaluate_stage(f"{tag}-{column}", folder, floor, k, tsv)

        dml("generalized", model)
        dml("unwhitened", model, map_whitening=0)  # the same model, its vectors as they are
        for m, path in zip(minutes, from_map_stage(tag, folder, floor, model)):
            dml(f"from-map-{m:g}", path)
        if per_floor is not None:
            dml("per-floor", per_floor)
        tuned = conf.bow_tuned.get(group)
        bow = {"seed": conf.seed, **({"tuned": Path(tuned)} if tuned else {})}
        for column, options in (("bow", bow), ("bow-improved", {**bow, "geo_weight": IMPROVED_GEO_WEIGHT})):
            tsv = retrieve_stage(f"{tag}-{column}", folder, floor, "bow", k, options,
                                 {"options": {k2: str(v) for k2, v in options.items()},
                                  "tuned": (lambda t=tuned: _digest(Path(t))) if tuned else None})
            cells[column] = evaluate_stage(f"{tag}-{column}", folder, floor, k, tsv, baseline=True)
        tsv = retrieve_stage(f"{tag}-random", folder, floor, "random", k, {"seed": conf.seed}, {"seed": conf.seed})
        cells["random"] = evaluate_stage(f"{tag}-random", folder, floor, k, tsv, baseline=True)
        rows.append({"group": group, "floor": floor, "k": k, "cells": cells})

    def per_floor_model(group: str) -> Path | None:
        given = conf.per_floor.get(group)
        if given is not None:
            return Path(given)
        names = list(datasets[group].textures)
        return train_stage(f"per-floor-{group}", [sets[group]], names, per_floor=True,
                           minutes_total=conf.per_floor_minutes * len(names))

    data_per_floor = per_floor_model("data")
    for family in families:  # leave one floor out
        keep = [f for f in families if f != family] + check_names
        folders = procedural + ([conf.check] if conf.check is not None else [])
        floor_row("data", family, train_stage(f"without-{family}", folders, keep), data_per_floor)
    if conf.ground is not None:
        general = Path(conf.general) if conf.general else train_stage("general", procedural + (
            [conf.check] if conf.check is not None else []), None)
        ground_per_floor = per_floor_model("ground")
        for floor in datasets["ground"].textures:
            floor_row("ground", floor, general, ground_per_floor)
    if conf.check is not None:
        procedural_only = train_stage("procedural", procedural, families)
        check_per_floor = per_floor_model("check")
        for floor in check_names:
            floor_row("check", floor, procedural_only, check_per_floor)

    try:
        todo = baselines + stages
        for i, stage in enumerate(todo, start=1):
            runner.run(stage, f"[{i}/{len(todo)}]")
    finally:
        write_report(out, conf, rows, minutes)
    return out / "unseen.md"


def _digest(path: Path) -> str:
    from groundret.cache import file_digest

    return file_digest(Path(path))


def _write_shared(path: Path, net: Any, dc: Any, floors: list[str]) -> None:
    """A checkpoint of one network for every floor (``net``, trained on ``floors``)."""
    from groundret.models.checkpoint import CHECKPOINT_FORMAT, write_state
    from groundret.models.dense_cnn import SHARED, DenseModel

    model = DenseModel({SHARED: net}, dc, None, floors)
    write_state(path, {"format": CHECKPOINT_FORMAT, "config": json.dumps(model.config()), "model": model.state_dict(),
                       "history": json.dumps({})})


def _read(report: Path) -> dict | None:
    if not Path(report).is_file():
        return None
    raw = json.loads(Path(report).read_text())
    tex = next(iter(raw["textures"].values()))
    return {"recall": {int(t): math.nan if v is None else float(v) for t, v in tex["recall"].items()},
            "failures": int(tex["failures"]),
            "queries": int(tex["queries"])}


def _mean(values: list[float]) -> float:
    """The mean of the finite values (nan where none is: no query had a reference at that overlap)."""
    finite = [v for v in values if not math.isnan(v)]
    return sum(finite) / len(finite) if finite else math.nan


def _pct(value: float) -> str:
    return "-" if math.isnan(value) else f"{100 * value:.1f}"


GROUPS = {"data": "Procedural floors, leave one floor out", "check": "The check photo set, unseen",
          "ground": "The ground photo set, unseen"}


def write_report(out: Path, conf: UnseenConf, rows: list[dict], minutes: tuple[float, ...]) -> Path:
    """``out``/unseen.json and unseen.md from the evaluations done so far (a missing one: not run)."""
    columns = ["generalized", "unwhitened", *[f"from-map-{m:g}" for m in minutes], "per-floor", "bow", "bow-improved", "random"]
    result: dict = {"columns": columns, "groups": {}}
    for group in ("data", "check", "ground"):
        mine = [r for r in rows if r["group"] == group]
        if not mine:
            continue
        floors = {r["floor"]: {"k": r["k"], **{c: _read(p) for c, p in r["cells"].items()}} for r in mine}
        mean = {}
        for c in columns:
            got = [f[c] for f in floors.values() if f.get(c)]
            if got and len(got) == len(floors):
                mean[c] = {"recall": {t: _mean([g["recall"][t] for g in got]) for t in (0, 20, 40, 60, 80)},
                           "failures": sum(g["failures"] for g in got), "queries": sum(g["queries"] for g in got)}
        result["groups"][group] = {"floors": floors, "mean": mean}
    atomic_write_json(out / "unseen.json", result)
    lines = ["# The model for every floor, on floors it never saw", "",
             "Made by `groundret benchmark --unseen` (its command line is in `command.txt` beside this file).", ""]
    for group, res in result["groups"].items():
        ks = sorted({f["k"] for f in res["floors"].values()})
        queries = sum((f.get("random") or {}).get("queries", 0) for f in res["floors"].values())
        lines += [f"## {GROUPS[group]}", "", f"k = {', '.join(map(str, ks))}; {queries} queries over "
                  f"{len(res['floors'])} floors; mean of the floors' R_x@k, failures summed.", "",
                  "| method | R_0 | R_20 | R_40 | R_60 | R_80 | failures |", "|---|---|---|---|---|---|---|"]
        for c in columns:
            m = res["mean"].get(c)
            if m is None:
                lines.append(f"| {c} | not run | | | | | |")
                continue
            lines.append(f"| {c} | " + " | ".join(_pct(m["recall"][t]) for t in (0, 20, 40, 60, 80))
                         + f" | {m['failures']} |")
        lines += ["", "R_0@k (failures) per floor:", "", "| floor | " + " | ".join(columns) + " |",
                  "|---|" + "---|" * len(columns)]
        for name, f in res["floors"].items():
            lines.append(f"| {name} | " + " | ".join("-" if not f.get(c) else f"{_pct(f[c]['recall'][0])} ({f[c]['failures']})"
                                                   for c in columns) + " |")
        lines.append("")
    return atomic_write_text(out / "unseen.md", "\n".join(lines))
