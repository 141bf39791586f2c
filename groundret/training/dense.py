"""Training of the CPU CNN family (``--backbone cnn``, ``groundret.models.dense_cnn``).

By default **one network for every floor**: all the floors given (one dataset folder or
several) train one trunk and head together, each step's batch drawn across them (the paper's
setup: one generalized model), and the model embeds any floor afterwards, whatever its name.
``per_floor``: one network per floor, each trained on its own. ``from_map``: the floors'
maps alone (``dense_data_from_map``: references and views composed from them), no training
sequence read, from the model given by ``init`` (``groundret train DATA --from-map``).

1. **Start.** Random trunk weights (seeded), or ``init``'s network; the head's centroids are
   k-means of the dense descriptors of the references (pooled over the floors), its sharpness
   ``alpha`` makes the nearest centroid 100 times as likely as the second on the median
   descriptor, and its scale is the least-squares fit of the starting distances to ``1 - o``
   (as the SIFT NetVLAD family, ``groundret.training.netvlad``).
2. **Steps.** ``batch_size`` loss queries (training images and references, or map views)
   against ``references`` references (the overlapping ones first). The queries are augmented:
   rotation (the overlap and the correspondences follow the rotated pose exactly,
   ``groundret.training.augment``) and blur, gamma, LED spot, occlusion and noise (a model for
   every floor: also contrast, dim frames, motion blur and JPEG). The loss is the overlap loss
   of SPEC section 2 over every (query, reference) pair, plus ``nce_weight`` times an InfoNCE
   over the dense descriptors of corresponding ground points of overlapping pairs (the poses
   give those correspondences to the pixel). The first ``warmup`` share of the budget trains
   the trunk alone on the InfoNCE; then the head is fitted again to the trained descriptors (as
   in 1.) and both losses train both. By default (``warmup`` 1) the InfoNCE trains alone for
   the whole budget.
3. **Kept model.** Held-out recall (R_0@k on the tail of each training sequence, or on held-out
   map views; the mean over the floors) is measured at step 0, every ``warmup_val_every`` steps
   of the warm-up (the head fitted to that step's descriptors first), at its end and every
   ``val_every`` steps after it; the best validated weights are the ones kept, so training
   never ends worse than it started on validation. The card names the kept step and the floors.

``--minutes`` is the budget of this invocation (per floor: shared among the floors). The run's
state is saved to ``OUT.partial`` every minute and at Ctrl-C; ``--resume`` continues from it.
"""
from __future__ import annotations

import copy
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import numpy as np

from groundret.data.dataset import Texture, load_dataset
from groundret.errors import InputError
from groundret.models.dense_cnn import DenseConf, DenseModel, DenseNetVlad, dense_conf
from groundret.training.dense_data import DenseData, dense_data, dense_data_from_map, input_size
from groundret.training.dense_head import initial_model
from groundret.training.dense_loop import train_floors

# the settings of a run that --init takes from this run rather than from the model it starts from
INIT_TRAINING_FIELDS = ("steps", "batch_size", "references", "lr", "warmup", "warmup_lr", "warmup_val_every",
                        "val_fraction", "val_every", "rotate_deg", "photometric", "wide_augment", "seed")
def floor_data(texture: Texture, conf: DenseConf, size: tuple[int, int], from_map: bool) -> DenseData:
    """One floor's training inputs: its posed sequences (and map), or with ``from_map`` its map alone."""
    if from_map:
        return dense_data_from_map(texture, size, conf.seed)
    td = dense_data(texture, size, conf.val_fraction)
    if len(td.ref_rows) == 0:
        raise InputError(texture.root, "no references to train on")
    return td


def load_floors(data: list[Path], textures: list[str] | None, threads: int | None) -> tuple[dict[str, Texture], dict]:
    """The floors of one or more dataset folders by name (``FOLDER/texture`` where several folders
    are given) and their part of the run's identity."""
    from groundret.training.netvlad_state import training_data

    floors: dict[str, Texture] = {}
    identity: dict = {"textures": [], "data": {}}
    wanted = set(textures or [])
    if len(data) > 1 and textures:  # several folders: each gives the named floors it has
        from groundret.data.dataset import load_dataset

        present = {f: [n for n in textures if n in load_dataset(f, check_images=False).textures] for f in data}
        missing = sorted(wanted - {n for names in present.values() for n in names})
        if missing:
            raise InputError(data[0], f"--textures: no folder has texture {missing[0]!r}")
    for folder in data:
        chosen = present[folder] if len(data) > 1 and textures else textures
        if chosen is not None and not chosen:
            continue
        dataset, names, ident = training_data(folder, chosen, threads)
        for name in names:
            key = name if len(data) == 1 else f"{Path(folder).name}/{name}"
            if key in floors:
                raise InputError(folder, f"floor {key!r} is given twice (name the dataset folders apart)")
            floors[key] = dataset.textures[name]
            identity["textures"].append(key)
            identity["data"][key] = ident["data"][name]
    return floors, identity


def main(conf: DenseConf, data: Path | list[Path], out: Path, textures: list[str] | None = None, minutes: float | None = None,
         threads: int | None = None, card: Path | None = None, curve: Path | None = None, command: str = "",
         size: tuple[int, int] | None = None, resume: bool = False, per_floor: bool = False, from_map: bool = False,
         init: Path | None = None, max_steps: int | None = None, milestones: tuple[float, ...] = (),
         at_milestone: Callable[[float, Any], None] | None = None) -> Path:
    """Train the cnn family on the floors of ``data`` (one folder or several) and write the checkpoint ``out`` (atomically).

    By default one network for every floor (``SHARED``): a step's batch mixes the floors, and the
    model embeds any floor at ``input_size`` of its images (``size``: one fixed input size
    instead). ``per_floor``: one network per floor, each trained on its own (``minutes`` shared
    among them). ``from_map``: the floors' maps alone (their references, and views composed from
    them), no training sequence read. ``init``: a shared cnn checkpoint to start from (its
    architecture kept; this run's training settings used). ``max_steps``: steps of a shared run
    (default ``conf.steps`` a floor, unbounded under ``minutes``).

    The run's state is kept in ``OUT.partial`` (each finished per-floor network, and the network
    in training every minute and at Ctrl-C); ``resume`` continues from it.
    """
    from groundret.io import atomic_write_json
    from groundret.models.checkpoint import CHECKPOINT_FORMAT, load_model, write_state
    from groundret.models.dense_cnn import SHARED, input_size as floor_input_size
    from groundret.training.netvlad_state import RunState, drop_partial, partial_path, read_partial, write_partial
    from groundret.training.report import write_texture_curves

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    folders = [Path(d) for d in (data if isinstance(data, (list, tuple)) else [data])]
    start_net, init_digest = None, None
    if init is not None:
        loaded = load_model(init)
        if not getattr(loaded.model, "shared", False):
            raise InputError(init, "--init needs a cnn model for every floor (groundret train without --per-floor)")
        if per_floor:
            raise InputError(init, "--init starts one model for every floor; it does not go with --per-floor")
        conf = dense_conf(**{**asdict(loaded.model.conf), **{k: v for k, v in asdict(conf).items()
                                                             if k in INIT_TRAINING_FIELDS}})
        start_net, init_digest = loaded.model.nets[SHARED], loaded.digest
    conf = conf.check()
    floors, data_identity = load_floors(folders, textures, threads)
    names = list(floors)
    identity = json.loads(json.dumps({"dense": asdict(conf), "input_size": None if size is None else list(size),
                                      "per_floor": per_floor, "from_map": from_map, "init": init_digest, **data_identity}))
    sizes = {n: tuple(size) if size else floor_input_size(t.image_size) for n, t in floors.items()}
    if per_floor and not size:  # one input size for every network of a per-floor model
        first = sizes[names[0]]
        sizes = {n: first for n in names}
    tds = {n: floor_data(floors[n], conf, sizes[n], from_map) for n in names}  # bad input: one line, before any work
    for n in names:
        if len(tds[n].query_rows) == 0:
            raise InputError(floors[n].root, "no references or posed training images to train on")
    partial = partial_path(out)
    state = RunState(identity)
    if resume and partial.exists():
        state = read_partial(partial, identity)
        log(f"train: resuming {partial}")
    start, before, cpu0 = time.monotonic(), state.elapsed_s, time.process_time()

    def save_current(unit: str) -> Callable[[dict], None]:
        def save(progress: dict) -> None:
            state.current = {"unit": unit, **progress, "history": json.loads(progress["history"]),
                             "rng": json.loads(progress["rng"])}
            state.elapsed_s = before + time.monotonic() - start
            write_partial(partial, state)
        return save

    def progress_of(unit: str) -> dict | None:
        cur = state.current
        if cur is None or cur.get("unit") != unit:
            return None
        return {**cur, "history": json.dumps(cur["history"]), "rng": json.dumps(cur["rng"])}

    nets, histories = {}, {}
    if per_floor:
        todo = [n for n in names if n not in state.finished]
        for name in names:
            net = DenseNetVlad(conf)
            if name in state.finished:
                net.load_state_dict(state.finished[name]["head"])
                nets[name], histories[name] = net.eval(), state.finished[name]["history"]
                continue
            budget = None if minutes is None else start + 60.0 * minutes * (todo.index(name) + 1) / len(todo) - time.monotonic()
            nets[name], histories[name] = train_floors([tds[name]], [name], conf, budget, log, progress=progress_of(name),
                                                       save=save_current(name))
            state.finished[name] = {"head": copy.deepcopy(nets[name].state_dict()), "history": histories[name]}
            state.current = None
            state.elapsed_s = before + time.monotonic() - start
            write_partial(partial, state)
        model = DenseModel(nets, conf, sizes[names[0]])
    else:
        steps = max_steps if max_steps is not None else (10 ** 9 if minutes is not None else conf.steps * len(names))
        net, hist = train_floors([tds[n] for n in names], names, conf, None if minutes is None else 60.0 * minutes, log,
                                 net=start_net, max_steps=steps, progress=progress_of(SHARED), save=save_current(SHARED),
                                 milestones=milestones, at_milestone=at_milestone)
        nets[SHARED], histories[SHARED] = net, hist
        model = DenseModel(nets, conf, tuple(size) if size else None, names)
    write_state(out, {"format": CHECKPOINT_FORMAT, "config": json.dumps(model.config()), "model": model.state_dict(),
                      "history": json.dumps(histories)})
    seconds = before + time.monotonic() - start
    if curve is not None:
        write_texture_curves(histories, curve, f"cnn on {', '.join(f.name for f in folders)}: {len(names)} floors, "
                                               f"{seconds / 60:.1f} min")
    if card is not None:
        atomic_write_json(card, {"checkpoint": out.name, "command": command, "training_minutes": round(seconds / 60.0, 2),
                                 # CPU time this process got (wall time x cores where the machine is not shared)
                                 "cpu_minutes_this_invocation": round((time.process_time() - cpu0) / 60.0, 2),
                                 "data": {"folders": [str(f) for f in folders], "textures": names,
                                          "from_map": from_map, "init": None if init is None else str(init)},
                                 "trained_on": names, "config": model.config(),
                                 "validation": {n: {"start": h.get("val_start"), "kept": h.get("kept"),
                                                    "last": h["val"][-1] if h.get("val") else None, "steps": h["steps"],
                                                    "warmup_steps": h.get("warmup_steps"),
                                                    "seconds": h.get("seconds")}
                                                for n, h in histories.items()},
                                 "size_bytes": out.stat().st_size})
    drop_partial(partial)
    log(f"train: {'one cnn model per floor' if per_floor else 'one cnn model'} for {len(names)} floor(s), "
        f"{seconds / 60:.1f} min -> {out}")
    return out


def write_untrained(data: Path, out: Path, textures: list[str] | None = None, conf: DenseConf | None = None,
                    size: tuple[int, int] | None = None) -> Path:
    """The checkpoint of the untrained start (step 0 of ``train_texture``: the same seed, the
    k-means head and its scale), to measure what training adds."""
    from groundret.models.checkpoint import CHECKPOINT_FORMAT, write_state

    conf = (conf or DenseConf()).check()
    dataset = load_dataset(data, textures)
    size = tuple(size) if size else input_size(next(iter(dataset.textures.values())).image_size)
    nets = {}
    for name, texture in dataset.textures.items():
        td = dense_data(texture, size, conf.val_fraction)
        nets[name] = initial_model(td, conf, np.random.default_rng([conf.seed, 23])).eval()
    model = DenseModel(nets, conf, size)
    write_state(out, {"format": CHECKPOINT_FORMAT, "config": json.dumps(model.config()), "model": model.state_dict(),
                      "history": json.dumps({"untrained": True})})
    return out


if __name__ == "__main__":  # python -m groundret.training.dense DATA --out UNTRAINED.pt
    import argparse

    parser = argparse.ArgumentParser(description="write the untrained start of the cnn family (for comparisons)")
    parser.add_argument("data", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--textures")
    parser.add_argument("--threads", type=int)
    args = parser.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    print(write_untrained(args.data, args.out, args.textures.split(",") if args.textures else None))
