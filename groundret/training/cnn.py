"""Training of the CNN family (pixels in) with the overlap loss.

Pairs: ``groundret.training.pairs.texture_pairs`` of every selected texture (one model for all of
them), minus the pairs whose query is a held-out validation image (the last
``val_fraction`` of each training sequence). The pair list of all textures is one global
table; epoch e visits it in the order ``default_rng([seed, 7, e]).permutation(P)``, so the
data order is a pure function of (seed, stream position): a checkpoint stores the position
and ``--resume`` continues with exactly the next batch.

Losses (``--loss``): ``allpairs`` (default, beyond the paper) supervises every pair of a
batch of ``batch_size`` images, built from groups of an anchor training image and
``group_size - 1`` of its positive references (``AllPairsSampler``); the overlaps of all
same-texture pairs are computed exactly from the augmented poses and the positives
(o >= 0.2) and the rest get equal total weight (``losses.allpairs_overlap_loss``). The
batch of step s is drawn from ``default_rng([seed, 13, s])``. ``pairs`` is the paper's:
``batch_size`` pairs of the pair table per step, in the order below.

Augmentation, and why the overlap stays true:

* **Flip** (probability 0.5): both images of a pair are mirrored together. Mirroring both
  about their own vertical axes is what a mirrored world would look like, ``T -> M T F``
  (``F`` flips image columns, ``M`` mirrors the map), and overlap is invariant under the
  isometry ``M``: the pair keeps its overlap exactly. Flipping only one image would pair
  two unrelated-looking patches, so it is never done.
* **Rotation** (each image independently, probability 0.5, angle uniform in +-45 degrees)
  about the image centre. Pixel ``p`` of the rotated image shows what pixel ``A^-1 p`` of
  the original showed, so its pose becomes ``T' = T A^-1``. The corners of the rotated
  frame show ground the camera never saw; they are filled with the image mean. The
  overlap target is therefore recomputed from the ground each image actually shows,
  ``V = footprint(T') ∩ footprint(T)``: ``o = area(V_q ∩ V_r) / area(V_q)`` (exact
  polygon intersection, shapely). Negatives stay exactly 0 (``V ⊂ footprint(T)``).

The randomness of batch ``s`` comes from ``default_rng([seed, 11, s])`` and is drawn for the
whole global batch before it is split among processes, so one process and several see the
same pairs with the same augmentation.

Checkpoints (``torch.save`` to a temporary file, then rename; loadable with
``weights_only=True``) hold the model, the Adam state, torch's RNG state, the step, the
stream position, a digest of the pair table (a resumed run on changed data is refused),
the configuration as a JSON string and the training history.

Multi-process: run under ``torchrun --nproc_per_node N -m groundret.cli train ...``;
each rank takes a contiguous shard of every global batch, DistributedDataParallel averages
the gradients (gloo on CPU, nccl on GPU); only rank 0 validates and writes files.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from groundret.data.dataset import load_dataset
from groundret.errors import InputError
from groundret.interrupts import deferred
from groundret.training.augment import Augment, draw_augment, make_batch
from groundret.training.best import BestKeeper
from groundret.training.pair_table import batch_ids, build_data
from groundret.training.report import write_card, write_curve
from groundret.training.samplers import AllPairsSampler, make_allpairs_batch
from groundret.training.validation import validate

DEFAULTS: dict[str, Any] = {
    "backbone": "smallcnn",
    "embedding_dim": None,      # backbone default
    "input_size": None,         # backbone default width, images' aspect ratio
    "weights": None,            # local ImageNet weights file for torchvision backbones
    "batch_size": 64,
    "lr": 1e-4,
    "weight_decay": 1e-5,
    "seed": 0,
    "textures": None,
    "augment": True,
    "rotate_deg": 45.0,
    "val_fraction": 0.1,
    "val_max_queries": 100,     # per texture
    "val_k": None,              # default: the paper's k / R = 100 / 2,014 applied to each map, at most 100
    "loss": "allpairs",         # "allpairs": every in-batch pair (see AllPairsSampler); "pairs": the paper's pair list
    "group_size": 4,            # allpairs: images per group (an anchor and group_size - 1 of its positives)
}
LOSSES = ("allpairs", "pairs")
# May change on --resume: they do not alter what the next step computes.
RUN_KEYS = ("steps", "minutes", "val_every", "checkpoint_every", "threads", "curve", "card", "command")
DEFAULT_STEPS = 10_000
DEFAULT_VAL_EVERY = 200


def train_step_allpairs(model: "Any", optimizer: "Any", x: "Any", overlap: "Any", mask: "Any") -> float:
    """One Adam step on a batch from ``make_allpairs_batch``; returns the loss."""
    from groundret.training.losses import allpairs_overlap_loss

    optimizer.zero_grad(set_to_none=True)
    emb = model(x)
    loss = allpairs_overlap_loss(emb, overlap.to(emb.device), mask.to(emb.device))
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def train_step(model: "Any", optimizer: "Any", x: "Any", overlap: "Any") -> float:
    """One Adam step on a batch from ``make_batch``; returns the loss."""
    from groundret.training.losses import overlap_loss

    b = len(overlap)
    optimizer.zero_grad(set_to_none=True)
    emb = model(x)
    loss = overlap_loss(emb[:b], emb[b:], overlap.to(emb.device))
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def _distributed() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def resolve_conf(conf: dict, data: Path) -> dict:
    """Fill backbone defaults (embedding size, input size from the images' aspect ratio)."""
    from groundret.models.backbones import default_input_size, get_spec

    conf = {**DEFAULTS, **{k: v for k, v in conf.items() if v is not None}}
    spec = get_spec(conf["backbone"])
    if conf["embedding_dim"] is None:
        conf["embedding_dim"] = spec.embedding_dim
    if conf["input_size"] is None:
        dataset = load_dataset(data, conf["textures"], check_images=False)
        first = next(iter(dataset.textures.values()))
        conf["input_size"] = list(default_input_size(conf["backbone"], first.image_size))
    conf["input_size"] = [int(v) for v in conf["input_size"]]
    if conf["batch_size"] <= 0:
        raise InputError(None, f"--batch-size must be positive, got {conf['batch_size']}")
    if conf["weights"] is not None:
        conf["weights"] = str(conf["weights"])
    if conf["loss"] not in LOSSES:
        raise InputError(None, f"unknown loss {conf['loss']!r} (known: {', '.join(LOSSES)})")
    return conf


def main(conf: dict, data: Path, out: Path, resume: bool = False) -> Path:
    """Train (or continue training) and write the checkpoint ``out``.

    conf: the model/data keys of ``DEFAULTS`` (None = default) and the run keys ``steps``,
    ``minutes``, ``val_every``, ``checkpoint_every``, ``threads``, ``curve``, ``card``, ``command``
    (the card's; default this process's argv).
    """
    import torch

    from groundret.models.backbones import build_model
    from groundret.models.checkpoint import read_checkpoint, save_checkpoint

    run = {k: conf.get(k) for k in RUN_KEYS}
    model_conf = {k: v for k, v in conf.items() if k not in RUN_KEYS}
    rank, world = _distributed()
    if run["threads"]:
        torch.set_num_threads(int(run["threads"]))
    torch.use_deterministic_algorithms(True)
    raw = None
    if resume and out.exists():
        raw = read_checkpoint(out)
        stored = raw["config"]
        for key, value in model_conf.items():
            if value is not None and key in stored and _norm(value) != _norm(stored[key]):
                raise InputError(out, f"checkpoint was trained with {key} = {stored[key]!r}, not {value!r}; drop the option or start a new checkpoint")
        mconf = stored
    else:
        if resume and rank == 0:
            print(f"groundret: warning: {out} does not exist yet; starting a new run", file=sys.stderr)
        mconf = resolve_conf(model_conf, data)
    steps = int(run["steps"]) if run["steps"] is not None else (None if run["minutes"] is not None else DEFAULT_STEPS)
    budget = float(run["minutes"]) * 60.0 if run["minutes"] is not None else None
    val_every = int(run["val_every"] or DEFAULT_VAL_EVERY)
    ckpt_every = int(run["checkpoint_every"] or val_every)

    device = torch.device("cpu")
    if world > 1:
        import torch.distributed as dist

        if torch.cuda.is_available():
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    else:
        from groundret.retrieval.embed import requested_device

        device = requested_device()

    textures, store, table, val_sets = build_data(mconf, data)
    digest = table.digest()
    torch.manual_seed(mconf["seed"])
    model = build_model(mconf["backbone"], mconf["embedding_dim"], mconf.get("weights")).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=mconf["lr"], weight_decay=mconf["weight_decay"])
    step, position, elapsed_before = 0, 0, 0.0
    history: dict = {"loss": [], "val": [], "pairs": len(table), "textures": [t.name for t in textures]}
    # "model" of a checkpoint: the best validated weights (what inference loads); "resume_model": the last ones
    keeper = BestKeeper()
    if raw is not None:
        if raw.get("pairs_digest") != digest:
            raise InputError(out, "the training pairs differ from those of the checkpoint (dataset or texture selection changed); cannot resume exactly")
        model.load_state_dict(raw.get("resume_model", raw["model"]))
        optimizer.load_state_dict(raw["optimizer"])
        torch.set_rng_state(raw["rng_torch"])
        step, position, elapsed_before = int(raw["step"]), int(raw["position"]), float(raw["elapsed_s"])
        history = raw["history"]
        if history.get("kept") is not None and "resume_model" in raw:
            keeper = BestKeeper.from_dict({"step": history["kept"]["step"], "val": history["kept"], "state": raw["model"]})
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    aug = Augment(enabled=bool(mconf["augment"]), rotate_deg=float(mconf["rotate_deg"]))
    batch = int(mconf["batch_size"])
    order_cache: dict = {}
    loss_kind = mconf.get("loss", "pairs")  # checkpoints from before the option trained on pairs
    sampler = AllPairsSampler(table, int(mconf.get("group_size", 4))) if loss_kind == "allpairs" else None
    t_start = time.perf_counter()
    last_ckpt_step = step

    def checkpoint() -> None:
        nonlocal last_ckpt_step
        if rank == 0:
            extra = None if keeper.state is None else {"model": keeper.state, "resume_model": model.state_dict()}
            save_checkpoint(out, model, optimizer, mconf, step, position, digest,
                            elapsed_before + time.perf_counter() - t_start, history, extra)
        last_ckpt_step = step

    def check() -> None:
        """Validate (rank 0) and keep the weights if they are the best so far."""
        v = validate(model, store, val_sets, mconf["val_k"])
        model.train()
        ks = sorted({t["k"] for t in v["textures"].values()})
        entry = {"step": step, "R0": v["R0"], "R20": v["R20"], "failures": v["failures"], "k": ks[0] if len(ks) == 1 else -1}
        history["val"].append(entry)
        best = keeper.offer(step, entry, model.state_dict())
        history["kept"] = keeper.summary()
        # before the first step there is no loss to show ("-", not nan)
        recent = f"{np.mean([l for _, l in history['loss'][-val_every:]]):.4f}" if history["loss"] else "-"
        print(f"groundret train: step {step} loss {recent} val R_0@k {v['R0']:.3f} R_20@k {v['R20']:.3f} "
              f"failures {v['failures']} (k {ks}){' best' if best else ''} {time.perf_counter() - t_start:.0f} s",
              file=sys.stderr, flush=True)

    from tqdm import tqdm

    bar = tqdm(total=steps, initial=step, unit="step", disable=(rank != 0) or not sys.stderr.isatty(), dynamic_ncols=True)
    window_loss, window_n, window_t, window_pairs = 0.0, 0, time.perf_counter(), 0
    model.train()
    if rank == 0 and step == 0 and val_sets:
        check()  # step 0: training keeps a later model only if it validates at least as well
    try:
        while True:
            stop = (steps is not None and step >= steps) or (budget is not None and time.perf_counter() - t_start >= budget)
            if world > 1:
                import torch.distributed as dist

                flag = torch.tensor([1 if stop else 0], device=device)
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)  # every rank stops at the same step
                stop = bool(flag.item())
            if stop:
                break
            # Ctrl-C waits for the step and its bookkeeping to finish: the checkpoint below is then whole.
            with deferred():
                if sampler is not None:
                    ids, params = sampler.draw(mconf["seed"], step, batch, aug)
                    shard = np.array_split(np.arange(len(ids)), world)[rank]  # each rank: the pairs within its shard
                    x, o, m = make_allpairs_batch(store, sampler, ids[shard], params.take(shard))
                    loss = train_step_allpairs(net, optimizer, x.to(device), o, m)
                else:
                    ids = batch_ids(len(table), mconf["seed"], position, batch, order_cache)
                    params = draw_augment(aug, np.random.default_rng([mconf["seed"], 11, step]), len(ids))
                    shard = np.array_split(np.arange(len(ids)), world)[rank]
                    x, o = make_batch(store, table, ids[shard], params.take(shard))
                    loss = train_step(net, optimizer, x.to(device), o)
                step += 1
                position += batch
                history["loss"].append([step, loss])  # every step: the history is the same however the run was split
            window_loss, window_n, window_pairs = window_loss + loss, window_n + 1, window_pairs + len(ids)
            if step % 10 == 0 or step == steps:
                rate = window_pairs / max(time.perf_counter() - window_t, 1e-9)
                bar.set_postfix(loss=f"{window_loss / window_n:.4f}", pairs_s=f"{rate:.0f}")
                window_loss, window_n, window_t, window_pairs = 0.0, 0, time.perf_counter(), 0
            bar.update(1)
            if rank == 0 and bar.disable and step % 25 == 0:  # a log file gets a line now and then instead of a bar
                print(f"groundret train: step {step} loss {float(np.mean([l for _, l in history['loss'][-25:]])):.4f} "
                      f"{time.perf_counter() - t_start:.0f} s", file=sys.stderr, flush=True)
            if rank == 0 and step % val_every == 0 and val_sets:
                check()
            if step % ckpt_every == 0:
                checkpoint()
    except KeyboardInterrupt:
        checkpoint()  # a stopped run keeps its progress and can --resume
        raise
    finally:
        bar.close()
    if step != last_ckpt_step or not out.exists():
        checkpoint()
    if rank == 0:
        if run["curve"]:
            write_curve(history, Path(run["curve"]), f"{mconf['backbone']} on {data.name}: {len(table)} pairs")
        if run["card"]:
            write_card(Path(run["card"]), out, mconf, history, elapsed_before + time.perf_counter() - t_start, step, data,
                       run.get("command"))
        print(f"groundret train: {step} steps, {(elapsed_before + time.perf_counter() - t_start) / 60:.1f} min -> {out}", file=sys.stderr)
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return out


def _norm(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))

