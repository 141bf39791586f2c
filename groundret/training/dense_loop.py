"""The training loop of the cnn family (``groundret.training.dense``): one network on one or more floors.

``train_floors`` trains a trunk (and, in a joint phase, its head) on the floors' inputs
(``groundret.training.dense_data``): each step's batch drawn across the floors, the InfoNCE over
the dense descriptors of corresponding ground points (and the overlap loss in the joint phase),
the head fitted to the trunk at every validation, the best validated weights kept; its state
saved for a resume, and milestones at which the kept network is handed out.
"""
from __future__ import annotations

import contextlib
import copy
import json
import time
from typing import Any, Callable

import numpy as np

from groundret.interrupts import deferred
from groundret.models.dense_cnn import DenseConf, DenseNetVlad
from groundret.training.augment import AugmentParams, augmented_overlap, augmented_pose, photometric, warp_images
from groundret.training.best import BestKeeper
from groundret.training.dense_data import DenseData, correspondences, sample_grid
from groundret.training.dense_head import _tensor, fit_head, validate_floors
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
        x = photometric(x, rng, x.shape[-1] / 160.0, conf.wide_augment)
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


class Clock:
    """Training time of one run: seconds spent before (a resumed run) plus those since, less the
    pauses (``pause``: a milestone's evaluation does not eat the budget)."""

    def __init__(self, before: float = 0.0) -> None:
        self.t0, self.before, self.paused = time.monotonic(), float(before), 0.0

    def spent(self) -> float:
        return self.before + time.monotonic() - self.t0 - self.paused

    @contextlib.contextmanager
    def pause(self):
        t = time.monotonic()
        try:
            yield
        finally:
            self.paused += time.monotonic() - t


def _draw(tds: list[DenseData], batch: int, rng: np.random.Generator) -> list[tuple[int, np.ndarray]]:
    """One step's loss queries: (floor, sorted rows) groups. One floor: ``batch`` of its rows; several:
    each of the ``batch`` images from a floor drawn uniformly, so a batch mixes floors."""
    if len(tds) == 1:
        n = len(tds[0].query_rows)
        return [(0, np.sort(rng.choice(n, min(batch, n), replace=False)))]
    which = rng.integers(0, len(tds), batch)
    out = []
    for f in np.unique(which):
        n = len(tds[f].query_rows)
        out.append((int(f), np.sort(rng.choice(n, min(int((which == f).sum()), n), replace=False))))
    return out


def _mixed(terms: list[tuple[Any, int]]) -> Any:
    """The mean of per-group losses weighted by their group sizes; the groups without pairs
    (a loss that needs no gradient) count as zero."""
    import torch

    total = sum(n for _, n in terms)
    live = [(loss, n) for loss, n in terms if loss.requires_grad]
    if not live:
        return torch.zeros(())
    return sum(loss * (n / total) for loss, n in live)


def _rng_state(rng: np.random.Generator) -> dict:
    return json.loads(json.dumps(rng.bit_generator.state))


def _rng_from(state: dict) -> np.random.Generator:
    rng = np.random.default_rng()
    rng.bit_generator.state = state
    return rng


def train_floors(tds: list[DenseData], names: list[str], conf: DenseConf, budget_s: float | None = None,
                 log: Callable[[str], None] = print, net: Any = None, max_steps: int | None = None,
                 progress: dict | None = None, save: Callable[[dict], None] | None = None, save_every_s: float = 60.0,
                 milestones: tuple[float, ...] = (), at_milestone: Callable[[float, Any], None] | None = None,
                 fit_start: bool = True) -> tuple[Any, dict]:
    """Train one network on the floors ``tds`` (named ``names``) together; returns (the kept network, history).

    Args:
        tds: each floor's inputs (``dense_data`` or ``dense_data_from_map``); a step's batch mixes them.
        budget_s: training seconds of this call (None: ``max_steps`` alone ends it).
        net: the network to start from (``--init``), else a seeded new one with its head fitted.
        max_steps: steps at most (default ``conf.steps``).
        progress: the state ``save`` stored last (a resumed run continues from it).
        save: stores the run's state (a dict of tensors and plain types) every ``save_every_s``
            seconds and when the run is interrupted.
        milestones, at_milestone: at each of these training seconds the network is validated
            (the head fitted to its trunk) and ``at_milestone(seconds, kept network)`` is called,
            its time not counted.
        fit_start: with ``net`` given, also validate it with its head fitted to these floors at
            step 0 (else as it is only).
    """
    import torch

    t0 = time.monotonic()
    rng = np.random.default_rng([conf.seed, 23])
    max_steps = int(conf.steps if max_steps is None else max_steps)
    ks = [max(val_k(None, len(td.ref_rows)), min(MIN_VAL_K, len(td.ref_rows))) for td in tds]
    label = names[0] if len(names) == 1 else f"{len(names)} floors"
    history: dict = {"training_images": int(sum(td.training_images for td in tds)),
                     "references": int(sum(len(td.ref_rows) for td in tds)),
                     "validation_images": int(sum(len(td.val_rows) for td in tds)), "loss": [], "val": []}
    if len(names) == 1:
        history = {"texture": names[0], **history, "input_size": [int(tds[0].pixels.shape[2]), int(tds[0].pixels.shape[1])]}
    else:
        history["floors"] = list(names)
    keeper = BestKeeper()
    step, phase, head_fitted_at = 0, "warmup" if conf.warmup > 0 else "joint", 0
    opt_state = None
    one = tds if len(tds) > 1 else tds[0]
    if progress is not None:  # a resumed run: where the last save left it
        net = DenseNetVlad(conf)
        net.load_state_dict(progress["net"])
        rng = _rng_from(json.loads(progress["rng"]))
        history = json.loads(progress["history"])
        keeper = BestKeeper.from_dict(progress["keeper"])
        step, phase, head_fitted_at = int(progress["step"]), str(progress["phase"]), int(progress["head_fitted_at"])
        opt_state = progress["optimizer"]
        clock = Clock(float(progress["spent_s"]))
        log(f"train: {label}: resuming at step {step} ({phase}, {clock.spent():.0f} s trained)")
    else:
        clock = Clock()

    def check(ref_embs: Any = None) -> None:
        if not any(len(td.val_rows) for td in tds):
            return
        embs = None if ref_embs is None else (ref_embs if isinstance(ref_embs, list) else [ref_embs])
        v = {"step": step, **validate_floors(net, tds, names, ks, embs)}
        history["val"].append(v)
        kept = keeper.offer(step, v, net.state_dict())
        recent = np.array([l[1:] for l in history["loss"][-conf.val_every:]] or [[np.nan] * 3])
        # a term not computed yet (before the first step; the overlap loss during the warm-up) shows "-"
        mean = [f"{np.nanmean(c):.{places}f}" if np.isfinite(c).any() else "-" for c, places in zip(recent.T, (4, 4, 3))]
        k = ks[0] if len(ks) == 1 else "k"
        log(f"train: {label}: step {step} loss {mean[0]} (overlap {mean[1]}, InfoNCE {mean[2]}) "
            f"val R_0@{k} {v['R0']:.3f} failures {v['failures']}{' (best)' if kept else ''} {time.monotonic() - t0:.0f} s")

    if progress is None:
        if net is None:
            torch.manual_seed(conf.seed)
            net = DenseNetVlad(conf)
            check(fit_head(net, one, conf, rng))
        else:
            net = copy.deepcopy(net)
            check()  # the model it starts from, as it is
            if fit_start:  # and with its head fitted to these floors' references
                check(fit_head(net, one, conf, np.random.default_rng([conf.seed, 29, 0])))
    net.train()
    warm_steps = int(conf.warmup * max_steps)
    warm_budget = None if budget_s is None else conf.warmup * budget_s
    # those a resumed run had not reached; any the start's validation ran past come at the first step
    pending = sorted(m for m in milestones if m > clock.before)
    last_save = time.monotonic()

    def snapshot(opt: Any) -> dict:
        return {"net": copy.deepcopy(net.state_dict()), "optimizer": copy.deepcopy(opt.state_dict()), "rng": json.dumps(_rng_state(rng)),
                "history": json.dumps(history), "keeper": keeper.to_dict(), "step": step, "phase": phase,
                "head_fitted_at": head_fitted_at, "spent_s": clock.spent()}

    def kept_net() -> Any:
        kept = DenseNetVlad(conf)
        kept.load_state_dict(keeper.state if keeper.state is not None else net.state_dict())
        return kept.eval()

    def bookkeeping(opt: Any) -> None:
        """The milestones passed (validated first), and the periodic save."""
        nonlocal last_save, head_fitted_at
        while pending and clock.spent() >= pending[0]:
            mark = pending.pop(0)
            with clock.pause():
                if phase == "warmup":
                    check(fit_head(net, one, conf, np.random.default_rng([conf.seed, 29, step])))
                    head_fitted_at = step
                else:
                    check()
                if at_milestone is not None:
                    at_milestone(mark, kept_net())
        if save is not None and time.monotonic() - last_save >= save_every_s:
            save(snapshot(opt))
            last_save = time.monotonic()

    with deferred() as interrupt:
        def go_on(until: float | None, last: int) -> bool:
            return step < last and not interrupt.pending and not (until is not None and clock.spent() >= until)

        opt = None
        if phase == "warmup":
            opt = torch.optim.Adam(net.trunk.parameters(), lr=conf.warmup_lr)
            if opt_state is not None:
                opt.load_state_dict(opt_state)
            while go_on(warm_budget, warm_steps):
                step += 1
                loss = _mixed([(warmup_loss(net, tds[f], conf, rows, rng), len(rows)) for f, rows in _draw(tds, conf.batch_size, rng)])
                value = float("nan")  # no pair of the batch had enough corresponding points
                if loss.requires_grad:
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    value = float(loss.detach())
                history["loss"].append([step, value, float("nan"), value])
                if step % conf.warmup_val_every == 0 and go_on(warm_budget, warm_steps):
                    # its own generator: how often the warm-up validates leaves its batches as they are
                    check(fit_head(net, one, conf, np.random.default_rng([conf.seed, 29, step])))
                    head_fitted_at = step
                bookkeeping(opt)
            history["warmup_steps"] = step
            # the head fits the last step's trunk (once: the time ran out right after a validation)
            if step and not interrupt.pending and head_fitted_at != step:
                check(fit_head(net, one, conf, rng))
                head_fitted_at = step
            if not interrupt.pending and conf.warmup < 1:
                phase, opt_state = "joint", None
        if phase == "joint" and not interrupt.pending:  # the joint phase
            opt = torch.optim.Adam(net.parameters(), lr=conf.lr)
            if opt_state is not None:
                opt.load_state_dict(opt_state)
            joint_start = int(history.get("warmup_steps", 0))
            while go_on(budget_s, max_steps):
                step += 1
                terms, lov, lnce = [], 0.0, 0.0
                for f, rows in _draw(tds, conf.batch_size, rng):
                    cols = _pick_references(tds[f].overlap, rows, conf.references, rng)
                    loss_f, ov_f, nce_f = step_loss(net, tds[f], conf, rows, cols, rng)
                    terms.append((loss_f, len(rows)))
                    share = len(rows) / conf.batch_size
                    lov, lnce = lov + ov_f * share, lnce + nce_f * share
                loss = _mixed(terms)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                history["loss"].append([step, float(loss.detach()), lov, lnce])
                if (step - joint_start) % conf.val_every == 0:
                    check()
                bookkeeping(opt)
        if interrupt.pending and save is not None and opt is not None:
            save(snapshot(opt))  # a stopped run keeps its progress and can --resume
    if history["val"] and history["val"][-1]["step"] != step and not interrupt.pending:
        check()
    if at_milestone is not None and not interrupt.pending:
        for mark in pending:  # the run ended before these (its steps or its budget ran out): they get its end
            at_milestone(mark, kept_net())
    history["steps"] = step
    history["seconds"] = round(clock.spent(), 1)
    if keeper.state is not None:
        net.load_state_dict(keeper.state)
        history["kept"] = keeper.summary()
        history["val_start"] = history["val"][0]
        log(f"train: {label}: {step} steps, kept step {keeper.step}: validation R_0 "
            f"{history['val_start']['R0']:.3f} at the start -> {keeper.val['R0']:.3f}")
    return net.eval(), history
