"""The checkpoint format of every DML family, written durably and read with ``weights_only``.

A checkpoint is a ``torch.save`` dict of tensors and plain types: ``format``
(``CHECKPOINT_FORMAT``), ``config`` (a JSON string: the family in ``backbone`` and its
configuration), ``model`` (the state dict), ``history`` (a JSON string) and, for a CNN run
that can be resumed, the optimiser and RNG state, the step, the stream position and the
pair-table digest. Optional: ``projection`` and ``projection_config``, the compact-embedding
projection of ``groundret project`` (format ``groundret-projection-1``, see
``groundret.models.compact``; a checkpoint without them loads as before). It is read with ``torch.load(weights_only=True)``: no pickled objects.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundret.cache import file_digest
from groundret.errors import InputError
from groundret.io import atomic_path

from groundret.models.checkpoint_file import CHECKPOINT_FORMAT, read_checkpoint


def write_state(path: Path, state: dict) -> Path:
    """``torch.save`` ``state`` to ``path`` atomically and durably (a temporary file, fsynced,
    renamed, the folder fsynced: a power cut leaves the old file or the new one, whole).
    torch reports a failed write (a full disk) as a RuntimeError: raised as an OSError naming
    ``path`` and torch's reason, which the command line prints as one line."""
    import torch

    with atomic_path(path) as tmp:
        try:
            torch.save(state, tmp)
        except RuntimeError as exc:
            reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            raise OSError(f"{path}: could not write the checkpoint (is the disk full?): {reason}") from None
    return path


def save_checkpoint(path: Path, model: Any, optimizer: Any, conf: dict, step: int, position: int,
                    digest: str, elapsed: float, history: dict, extra: dict | None = None) -> None:
    """A resumable CNN-family checkpoint: model, Adam and RNG state, step, stream position, pair digest.

    ``extra``: more entries, which replace those above (the CNN trainer stores the best
    validated weights as ``model`` and the weights to resume from as ``resume_model``).
    """
    import torch

    state = {"format": CHECKPOINT_FORMAT, "config": json.dumps(conf), "model": model.state_dict(),
             "optimizer": optimizer.state_dict(), "rng_torch": torch.get_rng_state(), "step": int(step),
             "position": int(position), "pairs_digest": digest, "elapsed_s": float(elapsed),
             "history": json.dumps(history), **(extra or {})}
    write_state(path, state)


def reads_local_features(config: dict) -> bool:
    """Whether a checkpoint's ``config`` is a NetVLAD model's (``groundret.models.netvlad``): one
    that reads SIFT descriptors, not pixels."""
    from groundret.models.netvlad import LOCAL_MODELS

    return config.get("backbone") in LOCAL_MODELS


@dataclass
class LoadedModel:
    """A model ready for inference, with what made it."""

    model: Any  # groundret.models.backbones.EmbeddingNet, in eval mode
    config: dict
    path: Path
    digest: str
    # groundret.models.compact.ModelProjection: the compact-embedding block, or None (full embeddings)
    projection: Any = None

    @property
    def on_local_features(self) -> bool:
        """A NetVLAD model (``groundret.models.netvlad``): it reads SIFT descriptors, not pixels."""
        return reads_local_features(self.config)

    @property
    def input_size(self) -> tuple[int, int]:
        if self.config.get("input_size") is None:
            raise ValueError("a model for every floor has no input size of its own: call for_texture(texture) first")
        w, h = self.config["input_size"]
        return int(w), int(h)

    def for_texture(self, texture: Any) -> "LoadedModel":
        """The model as it embeds ``texture`` (a ``groundret.data.dataset.Texture``): for the cnn
        family, that floor's network (its own, else the one for every floor) at the input size
        it reads that floor's images at; any other family, itself."""
        from dataclasses import replace

        if not hasattr(self.model, "for_texture"):
            return self
        net = self.model.for_texture(texture.name, self.path)
        size = self.model.input_size_for(texture.image_size)
        return replace(self, model=net, config={**self.config, "input_size": list(size)})


def model_from_checkpoint(raw: dict, path: Path) -> Any:
    from groundret.models.backbones import build_model
    from groundret.models.dense_cnn import DENSE_MODELS, DenseModel
    from groundret.models.netvlad import LOCAL_MODELS, NetVladModel

    conf = raw["config"]
    if conf.get("backbone") in LOCAL_MODELS:
        return NetVladModel.from_state(conf, raw.get("model", {}), path)
    if conf.get("backbone") in DENSE_MODELS:  # one network per texture: DenseModel.for_texture
        return DenseModel.from_state(conf, raw.get("model", {}), path)
    try:
        model = build_model(conf["backbone"], conf["embedding_dim"])
        model.load_state_dict(raw["model"])
    except (KeyError, RuntimeError, TypeError) as exc:
        raise InputError(path, f"checkpoint weights do not fit its configuration ({type(exc).__name__})") from None
    return model


def load_model(path: str | Path) -> LoadedModel:
    """Load a checkpoint for inference (eval mode, CPU)."""
    path = Path(path)
    raw = read_checkpoint(path)
    model = model_from_checkpoint(raw, path)
    model.eval()
    from groundret.models.compact import ModelProjection

    return LoadedModel(model, raw["config"], path, file_digest(path), ModelProjection.from_raw(raw, path))
