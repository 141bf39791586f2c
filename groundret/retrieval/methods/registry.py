"""Retrieval methods, one module each, registered by name in ``REGISTRY``.

A method module defines:

* ``Options``: a frozen dataclass of its options with their defaults. A field's ``arg``
  metadata names its argparse destination where that differs from the field name
  (``--bow-feature`` -> ``bow_feature``); only the command line (``retrieve.options_from_args``)
  reads parsed arguments;
* ``add_arguments(parser)``: its own options (prefixed by the method name where they could clash);
* ``retrieve_texture(texture, sequences, k, options) -> dict[str, tuple[np.ndarray, np.ndarray]]``:
  for each sequence name, ``(distances (Q, k) float64, indices (Q, k) int64 into texture.database)``
  (the order of ``Index.search``), best first, smaller distance closer. Q is the length of the
  sequence, in file order.
* ``describe(options) -> dict``: what made the retrievals (model file, parameters) for the sidecar.

Modules are imported lazily so that one method's heavy dependencies never slow another.
"""
from __future__ import annotations

import importlib
from types import ModuleType

REGISTRY: dict[str, str] = {
    "dml": "groundret.retrieval.methods.dml",
    "bow": "groundret.retrieval.methods.bow",
    "imagenet": "groundret.retrieval.methods.imagenet",
    "random": "groundret.retrieval.methods.random",
}

# other names a method answers to: ``cnn`` is the SPEC's name of the ImageNet-features baseline
ALIASES: dict[str, str] = {"cnn": "imagenet"}


def canonical_name(name: str) -> str:
    """A method's registry name (an alias resolved; unknown names unchanged)."""
    return ALIASES.get(name, name)


def load_method(name: str) -> ModuleType:
    name = canonical_name(name)
    if name not in REGISTRY:
        raise KeyError(f"unknown method {name!r} (known: {', '.join(REGISTRY)})")
    module = importlib.import_module(REGISTRY[name])
    for attr in ("Options", "add_arguments", "retrieve_texture", "describe"):
        if not hasattr(module, attr):
            raise TypeError(f"method module {module.__name__} lacks {attr}")
    return module
