"""Training of the NetVLAD family: one head per texture, from k-means to the overlap loss.

See ``groundret.models.netvlad`` for the model. Per texture: the head starts from k-means
centroids of the reference descriptors with a least-squares scale (``initial_head``), is
trained with the overlap loss over (training image, reference) pairs, and the penalties of
the blurred reference variants are fitted on the training images afterwards
(``fit_variant_penalties``). Validation recall on held-out images is recorded before and
after training. An interrupted run resumes exactly (``--resume``; ``netvlad_state``).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from groundret.data.dataset import Texture
from groundret.errors import InputError
from groundret.metrics import recall_at_k
from groundret.interrupts import deferred
from groundret.models.checkpoint import CHECKPOINT_FORMAT, write_state
from groundret.training.best import BestKeeper
from groundret.models.netvlad import (NetVladConf, NetVladModel, embed_descriptors, image_descriptors,
                                      rank_with_penalties, squared_distances)
from groundret.models.netvlad_head import NetVladHead
from groundret.training.validation import split_validation, val_k

DEFAULT_CHECKPOINT_EVERY = 10  # steps between saved states of a head in training (a few ms each)
VAL_EVERY = 10  # steps between validations; the best validated head (step 0 included) is kept


def kmeans_centroids(x: np.ndarray, mask: np.ndarray, k: int, iters: int, seed: int) -> np.ndarray:
    """k-means (faiss) of the valid descriptors (M, n, D) with mask (M, n) -> (k, D) float32;
    fewer points than k repeat some."""
    import faiss

    pts = np.ascontiguousarray(x[mask])
    if len(pts) == 0:
        raise InputError(None, "no local descriptors in the reference images: NetVLAD cannot be initialised")
    if len(pts) < k:
        pts = pts[np.random.default_rng(seed).integers(0, len(pts), k)]
    km = faiss.Kmeans(int(pts.shape[1]), k, niter=iters, seed=seed, verbose=False)
    km.train(pts)
    return np.ascontiguousarray(km.centroids, np.float32)


def _recall0(queries: np.ndarray, refs: np.ndarray, overlap: Any, k: int) -> dict:
    """R_0@k, R_20@k and failures of (Q, D) query against (R, D) reference embeddings (exact search)."""
    from groundret.nn.index import build_index

    _, idx = build_index("brute", refs).search(queries, min(k, len(refs)))
    rec, fail = recall_at_k(overlap, idx)
    return {"R0": rec[0], "R20": rec[20], "failures": fail, "queries": int(len(queries)), "k": int(idx.shape[1])}


def _pick_references(overlap: np.ndarray, rows: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """References of a step: those overlapping any of ``rows`` (at most n), then random others."""
    n_refs = overlap.shape[1]
    if n >= n_refs:
        return np.arange(n_refs)
    pos = np.flatnonzero((overlap[rows] > 0).any(0))
    if len(pos) > n:
        return np.sort(rng.choice(pos, n, replace=False))
    rest = np.setdiff1d(np.arange(n_refs), pos)
    return np.sort(np.concatenate([pos, rng.choice(rest, n - len(pos), replace=False)]))


@dataclass
class TrainingData:
    """One texture's training inputs (descriptors padded as ``padded_descriptors``).

    Attributes:
        xr, mr: references (R, n, 128), (R, n).
        xq, mq, overlap: loss queries, the training images then every reference, and their
            true overlaps with the references (Q, R).
        xv, mv, val_overlap: held-out validation images and their overlaps (CSR), or empty.
    """

    xr: np.ndarray
    mr: np.ndarray
    xq: np.ndarray
    mq: np.ndarray
    overlap: np.ndarray
    xv: np.ndarray
    mv: np.ndarray
    val_overlap: Any
    training_images: int


def training_data(texture: Texture, conf: NetVladConf) -> TrainingData:
    """Descriptors and overlaps of a texture's posed training sequences (minus the held-out tail)."""
    from groundret.geometry.overlap import overlap_matrix

    held = split_validation(texture, conf.val_fraction, 1000)
    parts: dict[bool, tuple[list[str], list[np.ndarray]]] = {False: ([], []), True: ([], [])}
    for name in texture.train_sequences:
        seq = texture.sequences[name]
        if seq.poses is None:
            continue
        for path, pose in zip(seq.paths, seq.poses):
            parts[path in held][0].append(path)
            parts[path in held][1].append(pose)
    refs = texture.database
    size = texture.image_size

    def overlaps(poses: list[np.ndarray]):
        return overlap_matrix(np.asarray(poses, np.float64).reshape(-1, 3, 3), refs.poses, size)

    xr, mr = image_descriptors(texture, refs.paths, conf)
    xt, mt = image_descriptors(texture, parts[False][0], conf)
    xv, mv = image_descriptors(texture, parts[True][0], conf)
    ov_train = overlaps(parts[False][1]).toarray()
    ov_refs = overlap_matrix(refs.poses, refs.poses, size).toarray()
    return TrainingData(xr, mr, np.concatenate([xt, xr]), np.concatenate([mt, mr]),
                        np.concatenate([ov_train, ov_refs]).astype(np.float32), xv, mv, overlaps(parts[True][1]),
                        len(parts[False][0]))


def initial_head(td: TrainingData, conf: NetVladConf) -> Any:
    """The untrained head: k-means centroids of the references, identity projection, and the
    least-squares scale, so that the starting distances already fit ``1 - o`` on average."""
    import torch

    torch.manual_seed(conf.seed)
    head = NetVladHead(conf.clusters, conf.alpha, conf.variants)
    with torch.no_grad():
        head.centroids.copy_(torch.from_numpy(kmeans_centroids(td.xr, td.mr, conf.clusters, conf.kmeans_iters, conf.seed)))
        d0 = torch.cdist(torch.from_numpy(embed_descriptors(head, td.xq, td.mq)), torch.from_numpy(embed_descriptors(head, td.xr, td.mr)))
        head.log_scale.fill_(least_squares_log_scale(d0, torch.from_numpy(td.overlap), conf.positive_weight))
    head.eval()
    return head


def least_squares_log_scale(d0: Any, overlap: Any, positive_weight: float) -> float:
    """log s of the scale s minimising ``sum w (s d0 - (1 - o))^2`` over (Q, R) tensors of
    starting distances ``d0`` and overlaps ``o`` (w = ``positive_weight`` where o > 0, else 1)."""
    import torch

    w = torch.where(overlap > 0, float(positive_weight), 1.0)
    return math.log(float((w * d0 * (1 - overlap)).sum() / (w * d0 * d0).sum().clamp_min(1e-12)))


def _score(idx: np.ndarray, overlap: Any) -> tuple[int, float]:
    rec, fail = recall_at_k(overlap, idx)
    return fail, float(np.nan_to_num(rec[0]))


def reference_variants(head: Any, texture: Texture, conf: NetVladConf, sharp: np.ndarray) -> list[np.ndarray]:
    """Embeddings (R, D) of the references: ``sharp`` (already embedded), then one per blur sigma."""
    out = [sharp]
    for sigma in conf.reference_blur:
        out.append(embed_descriptors(head, *image_descriptors(texture, texture.database.paths, conf, sigma)))
    return out


def fit_variant_penalties(variants: list[np.ndarray], queries: np.ndarray, overlap: Any, k: int) -> tuple[np.ndarray, dict]:
    """Penalties (V,) of the reference variants (R, D) each, fitted on (Q, D) training queries
    with their overlaps (Q, R) CSR.

    The blur variants are added one at a time (those not yet added are left out), each by a
    grid search of its penalty relative to the sharp one in ``[-0.5, 0.5] x`` the median
    squared distance (41 steps); the best has the fewest retrieval failures at k, then the
    highest R_0@k, then the smallest |penalty|. Shifted so that the smallest is 0. Without
    blur variants or training queries: zeros.
    """
    penalty = np.zeros(len(variants))
    if len(variants) == 1 or len(queries) == 0:
        return penalty.astype(np.float32), {"penalties": penalty.tolist()}
    sq = [squared_distances(queries, v) for v in variants]
    k = min(k, len(variants[0]))
    penalty[1:] = np.inf  # variants not added yet
    start = _score(rank_with_penalties(sq, penalty, k), overlap)
    grid = np.linspace(-0.5, 0.5, 41) * float(np.median(sq[0]))
    for v in range(1, len(variants)):
        best = None
        for c in grid:
            trial = penalty.copy()
            trial[v] = c
            fail, r0 = _score(rank_with_penalties(sq, trial - trial.min(), k), overlap)
            key = (-fail, r0, -abs(c))
            if best is None or key > best[0]:
                best = (key, c)
        penalty[v] = best[1]
    penalty -= penalty.min()
    fail, r0 = _score(rank_with_penalties(sq, penalty, k), overlap)
    return penalty.astype(np.float32), {"penalties": penalty.tolist(), "training_images": int(len(queries)), "k": int(k),
                                        "sharp_only": {"failures": start[0], "R0": start[1]},
                                        "with_variants": {"failures": fail, "R0": r0}}


def progress(texture: str, step: int, head: Any, opt: Any, rng: np.random.Generator, history: dict,
             done: bool = False, best: BestKeeper | None = None) -> dict:
    """The resumable state of a head in training after ``step`` (``done``: no step is left;
    ``best``: the best validated head so far)."""
    import torch

    return {"texture": texture, "step": int(step), "done": bool(done), "head": head.state_dict(), "optimizer": opt.state_dict(),
            "rng": rng.bit_generator.state, "rng_torch": torch.get_rng_state(), "history": history,
            "best_head": (best.state if best is not None and best.state is not None else {})}


def train_texture(texture: Texture, conf: NetVladConf, deadline: float | None = None, log=print,
                  resume: dict | None = None, save: Callable[[dict], None] | None = None,
                  every: int = DEFAULT_CHECKPOINT_EVERY) -> tuple[Any, dict]:
    """Initialise (``initial_head``) and train one texture's head. Returns (head, history).

    ``resume``: a ``progress`` state to continue from (exactly); ``save(progress)`` is called
    every ``every`` steps, when the steps end, and at Ctrl-C or SIGTERM, which are held back
    to the end of the step in progress so that the saved state is always whole.
    """
    import torch
    from scipy import sparse

    from groundret.training.losses import cross_overlap_loss
    from groundret.training.netvlad_state import optimizer_for

    td = training_data(texture, conf)
    k = val_k(None, len(td.xr))
    rng = np.random.default_rng([conf.seed, 17])
    if resume is None:
        head = initial_head(td, conf)
        history: dict = {"texture": texture.name, "training_images": td.training_images, "references": len(td.xr), "loss": [],
                         "val": []}
        opt = optimizer_for(head, conf)
        step, done = 0, False
        keeper = BestKeeper()
    else:
        head = NetVladHead(conf.clusters, conf.alpha, conf.variants)
        head.load_state_dict(resume["head"])
        opt = optimizer_for(head, conf)
        opt.load_state_dict(resume["optimizer"])
        rng.bit_generator.state = resume["rng"]
        torch.set_rng_state(resume["rng_torch"])
        history, step, done = resume["history"], int(resume["step"]), bool(resume.get("done", False))
        keeper = BestKeeper()
        if history.get("kept") is not None and resume.get("best_head"):
            keeper = BestKeeper.from_dict({"step": history["kept"]["step"], "val": history["kept"], "state": resume["best_head"]})

    def check() -> None:
        """Validation at this step (sharp references); the head is kept if it is the best so far."""
        if len(td.xv):
            v = {"step": step, **_recall0(embed_descriptors(head, td.xv, td.mv), embed_descriptors(head, td.xr, td.mr),
                                          td.val_overlap, k)}
            history.setdefault("val", []).append(v)
            keeper.offer(step, v, head.state_dict())
            history["kept"] = keeper.summary()

    if step == 0 and not history.get("val"):
        check()
        if history.get("val"):
            history["val_start"] = {key: v for key, v in history["val"][0].items() if key != "step"}
    xq, mq, xr, mr, ov = (torch.from_numpy(a) for a in (td.xq, td.mq, td.xr, td.mr, td.overlap))
    head.train()
    with deferred() as interrupt:  # Ctrl-C waits for the end of the step; deferred raises it after the save below
        while not done and step < conf.steps and not interrupt.pending:
            step += 1
            rows = np.sort(rng.choice(len(xq), min(conf.batch_size, len(xq)), replace=False))
            cols = _pick_references(td.overlap, rows, conf.references, rng)
            rows_t, cols_t = torch.from_numpy(rows), torch.from_numpy(cols)
            loss = cross_overlap_loss(head(xq[rows_t], mq[rows_t]), head(xr[cols_t], mr[cols_t]), ov[rows_t][:, cols_t],
                                      conf.positive_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            history["loss"].append(loss.item())
            done = step >= conf.steps or (deadline is not None and time.monotonic() > deadline)
            if step % VAL_EVERY == 0 or (done and (not history.get("val") or history["val"][-1]["step"] != step)):
                check()
            if save is not None and (done or step % every == 0):
                save(progress(texture.name, step, head, opt, rng, history, done, keeper))
        if interrupt.pending and save is not None:  # between two steps the state is whole: keep it
            save(progress(texture.name, step, head, opt, rng, history, done, keeper))
    history["steps"] = step
    if keeper.state is not None:  # the best validated head, not the last one
        head.load_state_dict(keeper.state)
    head.eval()
    # every reference variant embedded once, for the fit and the validation
    variants = reference_variants(head, texture, conf, embed_descriptors(head, td.xr, td.mr))
    n = td.training_images
    penalty, history["variant_fit"] = fit_variant_penalties(
        variants, embed_descriptors(head, td.xq[:n], td.mq[:n]), sparse.csr_matrix(td.overlap[:n]), k)
    with torch.no_grad():
        head.variant_penalty.copy_(torch.from_numpy(penalty))
    if len(td.xv):
        queries = embed_descriptors(head, td.xv, td.mv)
        history["val_end"] = _recall0(queries, variants[0], td.val_overlap, k)
        sq = [squared_distances(queries, v) for v in variants]
        fail, r0 = _score(rank_with_penalties(sq, penalty, min(k, len(td.xr))), td.val_overlap)
        history["val_variants"] = {"R0": r0, "failures": fail, "queries": int(len(queries))}
        s, e, f = history["val_start"], history["val_end"], history["val_variants"]
        log(f"train: {texture.name}: {step} steps, kept step {history['kept']['step']}, validation R_0@{k} {s['R0']:.3f} -> {e['R0']:.3f} "
            f"(with blurred reference variants {f['R0']:.3f}), failures {s['failures']} -> {e['failures']} "
            f"({f['failures']}) of {e['queries']} held-out images; penalties {np.round(penalty, 4).tolist()}")
    return head, history


def main(conf: NetVladConf, data: Path, out: Path, textures: list[str] | None = None, minutes: float | None = None,
         threads: int | None = None, card: Path | None = None, command: str = "", resume: bool = False,
         checkpoint_every: int | None = None) -> Path:
    """Train one head per texture of ``data`` and write the checkpoint ``out`` (atomically).

    Progress is kept in ``OUT.partial`` (``groundret.training.netvlad_state``) after every
    finished head, every ``checkpoint_every`` steps and at Ctrl-C; ``resume`` continues from it
    and gives the weights of an uninterrupted run.
    """
    import sys

    from groundret.io import atomic_write_json
    from groundret.training.netvlad_state import (RunState, drop_partial, head_from_state, partial_path, read_partial,
                                                  training_data, write_partial)

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    conf = conf.check()
    dataset, names, data_identity = training_data(data, textures, threads)
    identity = json.loads(json.dumps({"netvlad": asdict(conf), **data_identity}))  # as stored: tuples become lists
    partial = partial_path(out)
    state = RunState(identity)
    if resume and partial.exists():
        state = read_partial(partial, identity)
        at = state.current
        log(f"train: resuming {partial}: {len(state.finished)} of {len(names)} textures trained"
            + (f", {at['texture']} at step {at['step']}" if at else ""))
    elif resume:
        log(f"groundret: warning: {partial} does not exist (nothing to resume); starting a new run")
    elif partial.exists():
        log(f"groundret: warning: {partial} holds an interrupted run; starting over (add --resume to continue it)")
    start, before = time.monotonic(), state.elapsed_s

    def save(current: dict | None) -> None:
        state.current, state.elapsed_s = current, before + time.monotonic() - start
        write_partial(partial, state)

    heads, histories = {}, {}
    todo = [n for n in names if n not in state.finished]
    for name in names:
        if name in state.finished:
            heads[name], histories[name] = head_from_state(conf, state.finished[name]["head"]), state.finished[name]["history"]
            continue
        # --minutes is the budget of this invocation, shared by the heads it still has to train
        deadline = None if minutes is None else start + 60.0 * minutes * (todo.index(name) + 1) / len(todo)
        at = state.current if state.current is not None and state.current["texture"] == name else None
        heads[name], histories[name] = train_texture(dataset.textures[name], conf, deadline, log, resume=at, save=save,
                                                     every=checkpoint_every or DEFAULT_CHECKPOINT_EVERY)
        state.finished[name] = {"head": heads[name].state_dict(), "history": histories[name]}
        save(None)
    model = NetVladModel(heads, conf)
    config = {"backbone": "sift_netvlad", "embedding_dim": model.embedding_dim, "netvlad": asdict(conf), "heads": names}
    write_state(out, {"format": CHECKPOINT_FORMAT, "config": json.dumps(config), "model": model.state_dict(),
                      "history": json.dumps(histories)})
    seconds = before + time.monotonic() - start
    if card is not None:
        atomic_write_json(card, {"checkpoint": out.name, "command": command, "training_minutes": round(seconds / 60.0, 2),
                                 "data": {"folder": str(data), "textures": names}, "config": config,
                                 "validation": {n: {"start": h.get("val_start"), "kept": h.get("kept"), "end": h.get("val_end"),
                                                    "end_with_variants": h.get("val_variants"), "steps": h["steps"],
                                                    "variant_fit": h.get("variant_fit")}
                                                for n, h in histories.items()},
                                 "size_bytes": out.stat().st_size})
    drop_partial(partial)  # last: until the checkpoint and card are in place, a rerun can still finish them
    return out
