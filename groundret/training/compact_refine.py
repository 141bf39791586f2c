"""Refining a block PCA projection on the full embedding's ranking and the true overlaps (``project --refine``).

A PCA keeps the directions of most variance, while retrieval needs the full embedding's order
of the nearest references, which lives partly in directions of little variance. Starting from
the PCA, the projection's components (each output reads one block, ``compact.Projection``) are
trained so that, for the fit set's training images q, the softmax over references r of
``-(||P q - P r||^2 + penalty_v) / tau`` (the nearest of r's variants) matches the same softmax of
the full squared distances: a cross-entropy over the references (listwise distillation), the
full embedding's own ranking kept, near neighbours first. ``tau`` is ``tau_fraction`` x the
median over the fit queries of ``d_k - d_1``, the spread of their k nearest full distances, so
it follows the embedding's scale on every texture.

With ``overlap_weight`` w > 0 and the fit images' overlaps with the references (their poses are
known: they are training images), the target is (1 - w) x that softmax + w x the query's overlaps
normalized to sum 1 (the ground truth of SPEC section 2: references that overlap more come
first), for a query that overlaps one reference; the full ranking alone for one that overlaps
none. The full ranking is a teacher with its own errors; the overlaps correct them, and the
share left to the teacher keeps what it knows of conditions the training images do not show.

Training never ends worse than it began: the held-out recall (``validate``) is measured at step
0 (the PCA itself) and every ``validate_every`` steps, and the best is kept
(``groundret.training.best``: highest R_0@k, then R_20@k, then fewest failures; a tie goes to
the later step).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from groundret.errors import InputError
from groundret.models.compact import Projection


@dataclass(frozen=True)
class RefineConf:
    """steps: optimiser steps (0: the PCA as fitted). batch: fit queries a step. max_refs:
    references a step (all on a map this small or smaller; else each query's nearest and random
    others, and with the overlap target the references it overlaps). tau_fraction: the softmax
    temperature over the spread of the k nearest distances. overlap_weight: the share of the
    target that is the fit images' true overlaps (0: the full embedding's ranking alone)."""

    steps: int = 0
    lr: float = 1e-3
    batch: int = 64
    max_refs: int = 512
    nearest: int = 16
    tau_fraction: float = 0.1
    overlap_weight: float = 0.25
    validate_every: int = 250
    seed: int = 0

    def check(self) -> "RefineConf":
        if self.steps < 0:
            raise InputError(None, f"--refine must be 0 or more steps, got {self.steps}")
        if not (self.lr > 0 and self.batch > 0 and self.max_refs > 0 and self.tau_fraction > 0 and self.validate_every > 0):
            raise InputError(None, "the refinement's rate, batch, reference count, temperature and validation interval must be positive")
        if not 0.0 <= self.overlap_weight <= 1.0:
            raise InputError(None, f"--refine-overlap must be in [0, 1], got {self.overlap_weight}")
        return self


def _padded(proj: Projection) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """components (d, S) -> (B, m, S) zero-padded per block, its (B, m) mask, and the block cuts (B + 1,)."""
    cuts = np.searchsorted(proj.block_of, np.arange(proj.blocks + 1))
    per = np.diff(cuts)
    width = max(int(per.max()), 1)
    s = proj.input_dim // proj.blocks
    comp = np.zeros((proj.blocks, width, s), np.float32)
    mask = np.zeros((proj.blocks, width), np.float32)
    for b in np.flatnonzero(per):
        comp[b, :per[b]] = proj.components[cuts[b]:cuts[b + 1]]
        mask[b, :per[b]] = 1.0
    return comp, mask, cuts


def _unpadded(comp: np.ndarray, cuts: np.ndarray) -> np.ndarray:
    per = np.diff(cuts)
    return np.concatenate([comp[b, :per[b]] for b in range(len(per)) if per[b]]).astype(np.float32)


def _nearest_variant(q: Any, variants: list[Any], penalty: np.ndarray) -> Any:
    """(Q, D) and [(R, D), ...] torch tensors -> (Q, R): min over v of ||q - r_v||^2 + penalty[v]
    (differentiable: the training step's projected distances and the full target alike)."""
    import torch

    out = None
    for r, p in zip(variants, penalty):
        d = ((q * q).sum(1)[:, None] + (r * r).sum(1)[None] - 2.0 * q @ r.T).clamp_min(0) + float(p)
        out = d if out is None else torch.minimum(out, d)
    return out


def full_squared_distances(queries: np.ndarray, variants: list[np.ndarray], penalty: np.ndarray):
    """(Q, R) float32 torch tensor: min over the variants v of ||q - r_v||^2 + penalty[v]."""
    import torch

    def tensor(x: np.ndarray) -> Any:
        return torch.from_numpy(np.ascontiguousarray(x, np.float32))

    return _nearest_variant(tensor(queries), [tensor(v) for v in variants], penalty)


def temperature(full: Any, k: int, fraction: float) -> float:
    """``fraction`` x the median over queries of (k-th - 1st) nearest full squared distance."""
    import torch

    k = max(2, min(int(k), full.shape[1]))
    near = torch.topk(full, k, dim=1, largest=False).values
    spread = float(torch.median(near[:, -1] - near[:, 0]))
    return fraction * spread if spread > 0 else fraction


def distillation_target(full: Any, tau: float, overlap: Any | None, weight: float) -> Any:
    """(Q, R) target distributions: softmax(-full / tau) per row, blended with the row's overlaps
    normalized to sum 1 (``weight`` of it) where ``overlap`` (Q, R) has a positive entry in the row."""
    import torch

    target = torch.softmax(-full / tau, dim=1)
    if overlap is None or weight <= 0:
        return target
    total = overlap.sum(1, keepdim=True)
    truth = overlap / total.clamp_min(1e-12)
    return torch.where(total > 0, (1.0 - weight) * target + weight * truth, target)


def refine(proj: Projection, queries: np.ndarray, variants: list[np.ndarray], penalty: np.ndarray, k: int,
           conf: RefineConf, validate: Callable[[Projection], dict] | None = None, log=print,
           overlap: np.ndarray | None = None) -> tuple[Projection, dict]:
    """The refined projection and what the refinement did.

    Args:
        proj: a fitted projection (its ``mean`` stays; its components are trained).
        queries: (Q, D) full embeddings of training images (the distillation's queries).
        variants: [(R, D), ...] the references' full embeddings, one array a variant.
        penalty: (V,) the variants' squared-distance penalties in the full space.
        k: the validation k (and the temperature's spread).
        validate: held-out validation of a projection -> {"R0", "R20", "failures"}; None: the last step is kept.
        overlap: (Q, R) the queries' overlaps with the references (used where ``conf.overlap_weight`` > 0).
    Returns:
        (projection, {"steps", "kept_step", "tau", "validation": [(step, val)], "loss": [(step, loss)]}).
    """
    import torch

    from groundret.training.best import BestKeeper

    conf = conf.check()
    info: dict = {"steps": int(conf.steps), "kept_step": 0, "validation": [], "loss": []}
    if conf.steps == 0 or len(queries) < 2 or not len(variants) or not len(variants[0]):
        return proj, info
    comp, mask, cuts = _padded(proj)
    blocks, s = proj.blocks, proj.input_dim // proj.blocks
    mean = torch.from_numpy(proj.mean)

    def centred(x: np.ndarray) -> Any:
        return (torch.from_numpy(np.ascontiguousarray(x, np.float32)) - mean).reshape(len(x), blocks, s)

    q_c, v_c = centred(queries), [centred(v) for v in variants]
    full = full_squared_distances(queries, variants, penalty)
    tau = temperature(full, k, conf.tau_fraction)
    truth = (torch.from_numpy(np.asarray(overlap, np.float32)) if overlap is not None and conf.overlap_weight > 0
             else None)
    info["tau"] = tau
    weights = torch.nn.Parameter(torch.from_numpy(comp))
    mask_t = torch.from_numpy(mask)[:, :, None]
    opt = torch.optim.Adam([weights], lr=conf.lr)
    rng = np.random.default_rng(conf.seed)
    n_refs = len(variants[0])
    keeper = BestKeeper()

    def current() -> Projection:
        return replace(proj, components=_unpadded(weights.detach().numpy(), cuts))

    def offer(step: int) -> None:
        if validate is not None:
            val = validate(current())
            info["validation"].append((step, val))
            keeper.offer(step, val, {"components": weights.detach().clone()})

    def project(x: Any) -> Any:
        return torch.einsum("nbs,bms->nbm", x, weights * mask_t).reshape(len(x), -1)

    offer(0)
    for step in range(1, conf.steps + 1):
        qi = torch.from_numpy(rng.choice(len(queries), min(conf.batch, len(queries)), replace=False))
        if n_refs <= conf.max_refs:
            ri = torch.arange(n_refs)
        else:  # each query's nearest, then random others up to max_refs
            near = torch.topk(full[qi], min(conf.nearest, n_refs), dim=1, largest=False).indices.reshape(-1)
            picks = [near, torch.from_numpy(rng.choice(n_refs, conf.max_refs, replace=False))]
            if truth is not None:  # the references the queries overlap, so the target's truth is in the step
                picks.append(torch.nonzero(truth[qi] > 0)[:, 1])
            ri = torch.unique(torch.cat(picks))
        dist = _nearest_variant(project(q_c[qi]), [project(v[ri]) for v in v_c], penalty)
        target = distillation_target(full[qi][:, ri], tau, None if truth is None else truth[qi][:, ri], conf.overlap_weight)
        loss = -(target * torch.log_softmax(-dist / tau, dim=1)).sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % conf.validate_every == 0 or step == conf.steps:
            info["loss"].append((step, float(loss.detach())))
            offer(step)
    if keeper.state is not None:
        weights.data.copy_(keeper.state["components"])
        info["kept_step"] = int(keeper.step)
    else:
        info["kept_step"] = conf.steps
    vals = dict(info["validation"])
    said = (f": held-out R_0@{k} {vals[0]['R0']:.3f} at step 0 (the PCA), {vals[info['kept_step']]['R0']:.3f} at the kept step"
            if vals else "")
    log(f"project: refined {conf.steps} steps (tau {tau:.4g}); kept step {info['kept_step']}{said}")
    return current(), info
