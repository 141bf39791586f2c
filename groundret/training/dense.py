"""Training of the CPU CNN family (``--backbone cnn``, ``groundret.models.dense_cnn``).

Per texture, from scratch:

1. **Start.** Random trunk weights (seeded); the head's centroids are k-means of the
   untrained dense descriptors of the references, its sharpness ``alpha`` makes the nearest
   centroid 100 times as likely as the second on the median descriptor, and its scale is
   the least-squares fit of the starting distances to ``1 - o`` (as the SIFT NetVLAD
   family, ``groundret.training.netvlad``).
2. **Steps.** ``batch_size`` loss queries (training images and references) against
   ``references`` references (the overlapping ones first). The queries are augmented:
   rotation (the overlap and the correspondences follow the rotated pose exactly,
   ``groundret.training.augment``) and blur, gamma, LED spot, occlusion and noise. The loss
   is the overlap loss of SPEC section 2 over every (query, reference) pair, plus
   ``nce_weight`` times an InfoNCE over the dense descriptors of corresponding ground points
   of overlapping pairs (the poses give those correspondences to the pixel).
   The first ``warmup`` share of the budget trains the trunk alone on the InfoNCE; then the
   head is fitted again to the trained descriptors (as in 1.) and both losses train both.
   By default (``warmup`` 1) the InfoNCE trains alone for the whole budget: the joint phase
   lowered held-out recall at its first validation on every demo and paper texture.
3. **Kept model.** Held-out recall (R_0@k on the tail of each training sequence) is measured
   at step 0, every ``warmup_val_every`` steps of the warm-up (the head fitted to that step's
   descriptors first), at its end and every ``val_every`` steps after it; the best
   validated weights are the ones kept, so training never ends worse than it started on
   validation. The card names the kept step.

``--minutes`` is shared by the textures (each gets its share of what is left).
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
from groundret.interrupts import deferred
from groundret.models.dense_cnn import DenseConf, DenseModel, DenseNetVlad
from groundret.training.augment import AugmentParams, augmented_overlap, augmented_pose, photometric, warp_images
from groundret.training.best import BestKeeper
from groundret.training.dense_data import DenseData, correspondences, dense_data, input_size, sample_grid
from groundret.training.dense_head import _initial_model_and_refs, _tensor, fit_head, initial_model, validate
from groundret.training.netvlad import _pick_references
from groundret.training.validation import val_k

MIN_VAL_K = 5  # validation of a small map (30 references: benchmark k = 1) is not decided by rank 1 alone


def _augment(td: DenseData, conf: DenseConf, rows: np.ndarray,
             rng: np.random.Generator) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
    """Augmented query images (B, 1, h, w), their poses (B, 3, 3), the maps from their pixels
    to the unrotated images' (B, 3, 3), full resolution, and the rotation angles (B,)."""
    b = len(rows)
    wh = np.tile(np.asarray(td.image_wh, float), (b, 1))
    lim = np.radians(conf.rotate_deg)
    angle = rng.uniform(-lim, lim, b) * (rng.random(b) < 0.5) if lim > 0 else np.zeros(b)
    poses = td.query_poses[rows]
    x = warp_images(_tensor(td.pixels[td.query_rows[rows]]), np.zeros(b, bool), angle, wh)
    _, rotated = augmented_pose(poses, wh, np.zeros(b, bool), angle)
    frames = np.linalg.solve(poses, rotated)
    if conf.photometric:
        x = photometric(x, rng, x.shape[-1] / 160.0)
    return x, rotated, frames, angle


def _infonce(net: Any, td: DenseData, conf: DenseConf, dq: Any, q_poses: np.ndarray, frames: np.ndarray,
             refs: np.ndarray, dr: Any, rng: np.random.Generator) -> Any:
    """The mean InfoNCE of query descriptor maps dq (B, D, h, w) against the descriptor maps
    dr (B, D, h, w) of one reference each (``refs`` (B,) columns, -1: none); zero without pairs."""
    import torch

    from groundret.training.losses import dense_infonce

    terms = []
    for i, j in enumerate(refs):
        if j < 0:
            continue
        idx, pts = correspondences(q_poses[i], td.ref_poses[j], tuple(dq.shape[-2:]), td.scale, frames[i], td.image_wh)
        if len(idx) < 16:
            continue
        pick = rng.choice(len(idx), min(conf.nce_points, len(idx)), replace=False)
        a = dq[i].flatten(1).T[torch.from_numpy(idx[pick])]
        terms.append(dense_infonce(a, sample_grid(dr[i], pts[pick]), conf.temperature))
    return torch.stack(terms).mean() if terms else torch.zeros(())


def _overlapping(overlap: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(B,) one column of each row of ``overlap`` (B, C) with overlap >= 0.2, drawn; -1 where none."""
    out = np.full(len(overlap), -1)
    for i, row in enumerate(overlap):
        cand = np.flatnonzero(row >= 0.2)
        if len(cand):
            out[i] = int(rng.choice(cand))
    return out


def warmup_loss(net: Any, td: DenseData, conf: DenseConf, rows: np.ndarray, rng: np.random.Generator) -> Any:
    """The warm-up loss of one step: the InfoNCE alone, each of ``rows`` against one
    overlapping reference (of all of them), the head untouched."""
    xq, q_poses, frames, _ = _augment(td, conf, rows, rng)
    refs = _overlapping(td.overlap[rows], rng)
    dr = net.dense(_tensor(td.pixels[td.ref_rows[np.maximum(refs, 0)]]))
    return _infonce(net, td, conf, net.dense(xq), q_poses, frames, refs, dr, rng)


def step_loss(net: Any, td: DenseData, conf: DenseConf, rows: np.ndarray, cols: np.ndarray,
              rng: np.random.Generator) -> tuple[Any, float, float]:
    """The loss of one joint step: overlap loss over (rows x cols) plus ``nce_weight`` x dense
    InfoNCE. Returns (loss tensor, overlap-loss value, InfoNCE value)."""
    import torch

    from groundret.training.losses import cross_overlap_loss

    xq, q_poses, frames, angle = _augment(td, conf, rows, rng)
    overlap = td.overlap[np.ix_(rows, cols)].copy()
    pos = np.argwhere((overlap > 0) & (angle[:, None] != 0))
    if len(pos):  # a rotated query shows part of its footprint only: its overlaps follow what it shows
        wh = np.tile(np.asarray(td.image_wh, float), (len(pos), 1))
        params = AugmentParams(np.zeros(len(pos), bool), angle[pos[:, 0]], np.zeros(len(pos)))
        overlap[pos[:, 0], pos[:, 1]] = augmented_overlap(td.query_poses[rows][pos[:, 0]], td.ref_poses[cols][pos[:, 1]], wh, params)
    dq, wq = net.dense_and_weight(xq)
    dr, wr = net.dense_and_weight(_tensor(td.pixels[td.ref_rows[cols]]))
    loss_ov = cross_overlap_loss(net.aggregate(dq, wq), net.aggregate(dr, wr),
                                 torch.from_numpy(overlap.astype(np.float32)), conf.positive_weight)
    nce = torch.zeros(())
    if conf.nce_weight > 0:
        pick = _overlapping(overlap, rng)
        nce = _infonce(net, td, conf, dq, q_poses, frames, np.where(pick >= 0, cols[np.maximum(pick, 0)], -1),
                       dr[torch.from_numpy(np.maximum(pick, 0))], rng)
    return loss_ov + conf.nce_weight * nce, float(loss_ov.detach()), float(nce.detach())


def train_texture(texture: Texture, conf: DenseConf, size: tuple[int, int], deadline: float | None = None,
                  log: Callable[[str], None] = print) -> tuple[Any, dict]:
    """Initialise and train one texture's model; returns (the kept model, history)."""
    import torch

    t0 = time.monotonic()
    td = dense_data(texture, size, conf.val_fraction)
    if len(td.query_rows) == 0 or len(td.ref_rows) == 0:
        raise InputError(texture.root, "no references or posed training images to train on")
    rng = np.random.default_rng([conf.seed, 23])
    net, fitted_refs = _initial_model_and_refs(td, conf, rng)
    k = max(val_k(None, len(td.ref_rows)), min(MIN_VAL_K, len(td.ref_rows)))
    history: dict = {"texture": texture.name, "training_images": td.training_images, "references": int(len(td.ref_rows)),
                     "validation_images": int(len(td.val_rows)), "input_size": list(size), "loss": [], "val": []}
    keeper = BestKeeper()

    def check(step: int, ref_emb: np.ndarray | None = None) -> None:
        if len(td.val_rows):
            v = {"step": step, **validate(net, td, k, ref_emb)}
            history["val"].append(v)
            kept = keeper.offer(step, v, net.state_dict())
            recent = np.array([l[1:] for l in history["loss"][-conf.val_every:]] or [[np.nan] * 3])
            # a term not computed yet (before the first step; the overlap loss during the warm-up) shows "-"
            mean = [f"{np.nanmean(c):.{places}f}" if np.isfinite(c).any() else "-" for c, places in zip(recent.T, (4, 4, 3))]
            log(f"train: {texture.name}: step {step} loss {mean[0]} (overlap {mean[1]}, InfoNCE {mean[2]}) "
                f"val R_0@{k} {v['R0']:.3f} failures {v['failures']}{' (best)' if kept else ''} {time.monotonic() - t0:.0f} s")

    check(0, fitted_refs)
    del fitted_refs
    net.train()
    step = 0
    # The warm-up: the trunk learns local descriptors that the poses' correspondences tell
    # apart, the head left alone; then the head is fitted again to them. Without it the first
    # joint steps pull the trunk away from the descriptors the k-means head was fitted to;
    # with it they still lowered held-out recall, hence the default of no joint phase.
    warm_steps = int(conf.warmup * conf.steps)
    warm_until = None if deadline is None else t0 + conf.warmup * (deadline - t0)
    with deferred() as interrupt:
        def go_on(until: float | None, last: int) -> bool:
            return step < last and not interrupt.pending and not (until is not None and time.monotonic() > until)

        if conf.warmup > 0:
            head_fitted_at = 0
            opt = torch.optim.Adam(net.trunk.parameters(), lr=conf.warmup_lr)
            while go_on(warm_until, warm_steps):
                step += 1
                rows = rng.choice(len(td.query_rows), min(conf.batch_size, len(td.query_rows)), replace=False)
                loss = warmup_loss(net, td, conf, np.sort(rows), rng)
                value = float("nan")  # no pair of the batch had enough corresponding points
                if loss.requires_grad:
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    value = float(loss.detach())
                history["loss"].append([step, value, float("nan"), value])
                if step % conf.warmup_val_every == 0 and go_on(warm_until, warm_steps):
                    # its own generator: how often the warm-up validates leaves its batches as they are
                    check(step, fit_head(net, td, conf, np.random.default_rng([conf.seed, 29, step])))
                    head_fitted_at = step
            history["warmup_steps"] = step
            # the head fits the last step's trunk (once: the time ran out right after a validation)
            if step and not interrupt.pending and head_fitted_at != step:
                check(step, fit_head(net, td, conf, rng))
        if conf.warmup < 1:  # the joint phase
            opt = torch.optim.Adam(net.parameters(), lr=conf.lr)
            joint_start = step
            while go_on(deadline, conf.steps):
                step += 1
                rows = np.sort(rng.choice(len(td.query_rows), min(conf.batch_size, len(td.query_rows)), replace=False))
                cols = _pick_references(td.overlap, rows, conf.references, rng)
                loss, lov, lnce = step_loss(net, td, conf, rows, cols, rng)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                history["loss"].append([step, float(loss.detach()), lov, lnce])
                if (step - joint_start) % conf.val_every == 0:
                    check(step)
    if history["val"] and history["val"][-1]["step"] != step and not interrupt.pending:
        check(step)
    history["steps"] = step
    history["seconds"] = round(time.monotonic() - t0, 1)
    if keeper.state is not None:
        net.load_state_dict(keeper.state)
        history["kept"] = keeper.summary()
        history["val_start"] = history["val"][0]
        log(f"train: {texture.name}: {step} steps, kept step {keeper.step}: validation R_0@{k} "
            f"{history['val_start']['R0']:.3f} at the start -> {keeper.val['R0']:.3f}")
    return net.eval(), history


def main(conf: DenseConf, data: Path, out: Path, textures: list[str] | None = None, minutes: float | None = None,
         threads: int | None = None, card: Path | None = None, curve: Path | None = None, command: str = "",
         size: tuple[int, int] | None = None, resume: bool = False) -> Path:
    """Train one model per texture of ``data`` and write the checkpoint ``out`` (atomically).

    Every finished texture is kept in ``OUT.partial``; ``resume`` starts again after the last
    finished texture (an interrupted texture is trained again from its start).
    """
    from groundret.io import atomic_write_json
    from groundret.models.checkpoint import CHECKPOINT_FORMAT, write_state
    from groundret.training.netvlad_state import (RunState, drop_partial, partial_path, read_partial, training_data,
                                                  write_partial)
    from groundret.training.report import write_texture_curves

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    conf = conf.check()
    dataset, names, data_identity = training_data(data, textures, threads)
    size = tuple(size) if size else input_size(next(iter(dataset.textures.values())).image_size)
    identity = json.loads(json.dumps({"dense": asdict(conf), "input_size": list(size), **data_identity}))
    partial = partial_path(out)
    state = RunState(identity)
    if resume and partial.exists():
        state = read_partial(partial, identity)
        log(f"train: resuming {partial}: {len(state.finished)} of {len(names)} textures trained")
    start, before, cpu0 = time.monotonic(), state.elapsed_s, time.process_time()
    nets, histories = {}, {}
    todo = [n for n in names if n not in state.finished]
    for name in names:
        net = DenseNetVlad(conf)
        if name in state.finished:
            net.load_state_dict(state.finished[name]["head"])
            nets[name], histories[name] = net.eval(), state.finished[name]["history"]
            continue
        deadline = None if minutes is None else start + 60.0 * minutes * (todo.index(name) + 1) / len(todo)
        nets[name], histories[name] = train_texture(dataset.textures[name], conf, size, deadline, log)
        state.finished[name] = {"head": copy.deepcopy(nets[name].state_dict()), "history": histories[name]}
        state.elapsed_s = before + time.monotonic() - start
        write_partial(partial, state)
    model = DenseModel(nets, conf, size)
    write_state(out, {"format": CHECKPOINT_FORMAT, "config": json.dumps(model.config()), "model": model.state_dict(),
                      "history": json.dumps(histories)})
    seconds = before + time.monotonic() - start
    if curve is not None:
        write_texture_curves(histories, curve, f"cnn on {Path(data).name}: {len(names)} textures, {seconds / 60:.1f} min")
    if card is not None:
        atomic_write_json(card, {"checkpoint": out.name, "command": command, "training_minutes": round(seconds / 60.0, 2),
                                 # CPU time this process got (wall time x cores where the machine is not shared)
                                 "cpu_minutes_this_invocation": round((time.process_time() - cpu0) / 60.0, 2),
                                 "data": {"folder": str(data), "textures": names}, "config": model.config(),
                                 "validation": {n: {"start": h.get("val_start"), "kept": h.get("kept"),
                                                    "last": h["val"][-1] if h.get("val") else None, "steps": h["steps"],
                                                    "warmup_steps": h.get("warmup_steps"),
                                                    "seconds": h.get("seconds")}
                                                for n, h in histories.items()},
                                 "size_bytes": out.stat().st_size})
    drop_partial(partial)
    log(f"train: {len(names)} cnn models, {seconds / 60:.1f} min -> {out}")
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
