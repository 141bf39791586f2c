"""The state of an unfinished NetVLAD training run, so that ``--resume`` continues it exactly.

``groundret train --backbone sift_netvlad --out OUT`` keeps its progress in ``OUT.partial``
(a ``torch.save`` dict read back with ``weights_only``; never a model: ``load_model`` refuses
it) and writes ``OUT`` only once every head is trained, so an interrupted run never replaces
a finished model. The state holds the run's identity (configuration, textures, dataset
fingerprints: a resume on other data or options is refused), every finished head with its
history, and the head in training: weights, Adam state, the batch generator's state, the step
and the losses so far. Since training draws its batches from that generator alone, the
resumed run computes exactly what the uninterrupted one would have.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundret.errors import InputError
from groundret.io import fsync_folder
from groundret.models.checkpoint import write_state

PARTIAL_FORMAT = "groundret-netvlad-partial-1"


def training_data(data: Path, textures: list[str] | None, threads: int | None) -> tuple[Any, list[str], dict]:
    """A training run's data, shared by the families that keep ``OUT.partial``: torch's thread
    count set, the dataset (``InputError`` where it has no texture folder), its texture names
    and their part of the run's identity (names and dataset fingerprints)."""
    import torch

    from groundret.data.dataset import load_dataset

    if threads:
        torch.set_num_threads(int(threads))
    dataset = load_dataset(data, textures)
    if not dataset.textures:
        raise InputError(data, "no texture folder to train on")
    names = list(dataset.textures)
    return dataset, names, {"textures": names, "data": {n: t.fingerprint() for n, t in dataset.textures.items()}}


def partial_path(out: Path) -> Path:
    """Where the run writing ``out`` keeps its unfinished state."""
    out = Path(out)
    return out.with_name(out.name + ".partial")


@dataclass
class RunState:
    """``finished``: texture -> {"head": state dict, "history": dict}; ``current``: the head in
    training (``progress`` of ``groundret.training.netvlad``) or None."""

    identity: dict
    finished: dict[str, dict] = field(default_factory=dict)
    current: dict | None = None
    elapsed_s: float = 0.0


def write_partial(path: Path, state: RunState) -> None:
    """Store ``state`` durably (atomic rename, fsync)."""
    current = None
    if state.current is not None:
        current = {**state.current, "history": json.dumps(state.current["history"]), "rng": json.dumps(state.current["rng"])}
    write_state(path, {"format": PARTIAL_FORMAT, "identity": json.dumps(state.identity), "elapsed_s": float(state.elapsed_s),
                       "finished": {n: {"head": f["head"], "history": json.dumps(f["history"])} for n, f in state.finished.items()},
                       "current": current})


def _differs(stored: dict, identity: dict) -> str | None:
    """The first setting in which a stored run differs from this one, in words."""
    for key in identity:
        old, new = stored.get(key), identity[key]
        if isinstance(new, dict) and isinstance(old, dict):
            for sub in sorted(set(old) | set(new)):
                if old.get(sub) != new.get(sub):
                    return f"{key} {sub} = {old.get(sub)!r}, not {new.get(sub)!r}"
        elif old != new:
            return f"{key} = {old!r}, not {new!r}"
    return None


def read_partial(path: Path, identity: dict) -> RunState:
    """The state stored in ``path``; an unreadable file or another run's state is an InputError."""
    import torch

    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(raw, dict) or raw.get("format") != PARTIAL_FORMAT:
            raise ValueError("format")
        stored = json.loads(raw["identity"])
        finished = {n: {"head": f["head"], "history": json.loads(f["history"])} for n, f in raw["finished"].items()}
        current = raw["current"]
        if current is not None:
            current = {**current, "history": json.loads(current["history"]), "rng": json.loads(current["rng"])}
    except Exception as exc:  # truncated, foreign or from another version: never trusted
        raise InputError(path, f"not a readable interrupted NetVLAD run ({type(exc).__name__}); "
                               "drop --resume to start over") from None
    why = _differs(stored, identity)
    if why is not None:
        raise InputError(path, f"the interrupted run was started with {why}; cannot resume it exactly "
                               "(drop --resume to start over)")
    return RunState(identity, finished, current, float(raw.get("elapsed_s", 0.0)))


def drop_partial(path: Path) -> None:
    """The run is finished: its state goes (after the checkpoint is in place)."""
    path.unlink(missing_ok=True)
    fsync_folder(path.parent)


def head_from_state(conf: Any, state: dict) -> Any:
    """A finished head (eval mode) from its state dict."""
    from groundret.models.netvlad_head import NetVladHead

    head = NetVladHead(conf.clusters, conf.alpha, conf.variants)
    head.load_state_dict(state)
    return head.eval()


def optimizer_for(head: Any, conf: Any) -> Any:
    """Adam over a head: centroids and projection at ``lr``, sharpness and scale at 10 x."""
    import torch

    return torch.optim.Adam([{"params": [head.centroids, head.projection], "lr": conf.lr},
                             {"params": [head.log_alpha, head.log_scale], "lr": 10 * conf.lr}])
