"""Stage: retrieve the top-k references of every query -> RETRIEVALS.tsv (SPEC section 4)."""
from __future__ import annotations

import argparse
import sys
from dataclasses import fields
from pathlib import Path
from types import ModuleType
from typing import Any

from groundret.data.dataset import load_dataset, parse_name_list, resolve_sequences
from groundret.errors import InputError
from groundret.retrieval.methods.registry import REGISTRY, canonical_name, load_method
from groundret.formats import Retrievals, write_retrievals

DEFAULT_K = 100


def check_k(k: int, where: str = "--k") -> int:
    if k <= 0:
        raise InputError(None, f"{where} must be a positive integer, got {k}")
    return k


def method_options(method: ModuleType, given: Any = None) -> Any:
    """The method's ``Options``: ``given`` itself, or built from a mapping of its fields
    (those left out at their defaults), or every default for None."""
    if isinstance(given, method.Options):
        return given
    names = {f.name for f in fields(method.Options)}
    unknown = sorted(set(given or {}) - names)
    if unknown:
        raise ValueError(f"{method.__name__}: unknown option {unknown[0]!r} (known: {', '.join(sorted(names))})")
    return method.Options(**dict(given or {}))


def main(conf: dict, data: Path, out: Path) -> Path:
    """Run one method over the selected textures and sequences and write ``out``.

    conf keys: ``method`` (name in REGISTRY), ``k``, ``textures`` (list or None),
    ``sequence`` (name or None), ``options`` (the method's ``Options``, or a dict of some of
    its fields; missing: the defaults of ``groundret retrieve``).
    """
    method = load_method(conf["method"])
    options = method_options(method, conf.get("options"))
    k = check_k(int(conf.get("k", DEFAULT_K)))
    dataset = load_dataset(data, conf.get("textures"))
    result = Retrievals(method=canonical_name(conf["method"]), meta={"k": k, "data": str(data), **method.describe(options)})
    for texture in dataset.textures.values():
        sequences = resolve_sequences(texture, conf.get("sequence"))
        if not sequences:
            print(f"groundret: warning: texture {texture.name} has no evaluation sequence; skipped", file=sys.stderr)
            continue
        k_tex = min(k, len(texture.database))
        if k_tex < k:
            print(f"groundret: warning: {texture.name}: k = {k} is larger than the map ({len(texture.database)} references); using k = {k_tex}", file=sys.stderr)
        found = method.retrieve_texture(texture, sequences, k_tex, options)
        refs = texture.database.paths
        for seq in sequences:
            dist, idx = found[seq.name]
            assert idx.shape == (len(seq), k_tex), (idx.shape, len(seq), k_tex)
            for qi, query in enumerate(seq.paths):
                result.add(texture.name, seq.name, query, [refs[j] for j in idx[qi]], dist[qi])
    return write_retrievals(out, result)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    parser.add_argument("--method", required=True, type=canonical_name, choices=list(REGISTRY),
                        help="retrieval method: dml (the learned model), bow (Bag-of-Words), imagenet (an image CNN's "
                             "features, untrained without --imagenet-weights; also named cnn), random")
    parser.add_argument("--k", type=int, default=DEFAULT_K, help="references retrieved per query (default 100)")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")
    parser.add_argument("--sequence", help="sequence name (default: the evaluation sequences)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random baseline")
    parser.add_argument("--out", type=Path, required=True, help="RETRIEVALS.tsv to write")
    for name in REGISTRY:
        group = parser.add_argument_group(f"{name} options")
        load_method(name).add_arguments(group)


def options_from_args(name: str, args: argparse.Namespace) -> Any:
    """The ``Options`` of method ``name`` from parsed ``groundret retrieve`` arguments."""
    cls = load_method(name).Options
    return cls(**{f.name: getattr(args, f.metadata.get("arg", f.name)) for f in fields(cls)})


def run(args: argparse.Namespace) -> int:
    conf = {"method": args.method, "k": args.k, "textures": parse_name_list(args.textures),
            "sequence": args.sequence, "options": options_from_args(args.method, args)}
    path = main(conf, args.data, args.out)
    print(path)
    return 0
