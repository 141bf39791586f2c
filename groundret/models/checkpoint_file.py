"""The checkpoint file of every model family: a torch file holding a dict with ``format``
(``CHECKPOINT_FORMAT``), ``config`` (JSON), the weights, and optional history and compact-projection
blocks. Reading it needs no model family (``checkpoint`` turns it into a model)."""
from __future__ import annotations

import json
from pathlib import Path

from groundret.errors import InputError

CHECKPOINT_FORMAT = "groundret-dml-1"


def read_checkpoint(path: str | Path) -> dict:
    """The raw checkpoint dict; a missing, corrupt or foreign file is an InputError."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found" if not path.exists() else "checkpoint is not a file")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, pickle of foreign objects, not a torch file at all
        raise InputError(path, f"not a readable groundret checkpoint ({type(exc).__name__})") from None
    if not isinstance(raw, dict) or raw.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not a groundret DML checkpoint (no format {CHECKPOINT_FORMAT!r})")
    try:
        raw["config"] = json.loads(raw["config"])
        raw["history"] = json.loads(raw.get("history", "{}"))
        if "projection_config" in raw:  # optional compact-embedding block (groundret.models.compact)
            raw["projection_config"] = json.loads(raw["projection_config"])
    except (KeyError, TypeError, json.JSONDecodeError):
        raise InputError(path, "checkpoint has no valid configuration") from None
    return raw
