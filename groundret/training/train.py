"""Stage: ``groundret train``, the command line of every DML family.

* ``cnn`` (the default, the family of the shipped default model): the CPU CNN family, pixels
  in, dense descriptors of a small fully-convolutional net aggregated by a NetVLAD head; one
  network for every floor, or one per floor (``groundret.training.dense``);
* ``sift_netvlad``: a NetVLAD head per texture over RootSIFT descriptors
  (``groundret.training.netvlad``);
* the paper's image CNNs, ``resnet50`` and ``densenet161`` (``groundret.training.cnn``, with
  torchrun), for users with ImageNet weights on disk or a GPU.

A family's settings are its conf (``DenseConf``, ``NetVladConf``, the image CNNs' ``DEFAULTS``):
the defaults, then a named preset (``--preset``), then ``--set NAME=VALUE`` entries, in that order
(hloc's named confs merged over defaults). ``--show-settings`` prints the result. A setting
that the chosen family does not have is refused, never silently ignored.

Every family keeps the best checkpoint on held-out validation (validated at step 0 too), names
the kept step in its model card, and resumes a killed or interrupted run exactly with ``--resume``.
"""
from __future__ import annotations

import argparse
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from groundret.data.dataset import parse_name_list
from groundret.errors import InputError
from groundret.models.dense_cnn import DENSE_MODELS, DenseConf, dense_conf
from groundret.models.netvlad import LOCAL_MODELS, NetVladConf, conf_with
from groundret.settings import merge_settings, print_settings

# what a rerun does after Ctrl-C (groundret.cli.interrupted_message)
ON_INTERRUPT = "rerun the same command with --resume to continue from the last checkpoint"

DEFAULT_BACKBONE = "cnn"
DEFAULT_PRESET = "demo"
# Named presets: settings merged over each family's defaults ("image": the image CNNs).
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "quick": {"cnn": {"steps": 300, "warmup_val_every": 100, "val_every": 100}, "sift_netvlad": {"steps": 20},
              "image": {"steps": 500, "val_every": 100}},
    "demo": {"cnn": {}, "sift_netvlad": {}, "image": {}},
    "paper": {"cnn": {"steps": 8_000, "warmup_val_every": 2_000}, "sift_netvlad": {"steps": 320},
              "image": {"loss": "pairs", "steps": 40_000, "val_every": 1_000}},
}
PRESET_HELP = {"quick": "a first model in minutes", "demo": "the defaults",
               "paper": "longer runs; the image CNNs on the paper's pair list"}
# the cnn family's settings that make up the network: an --init model brings its own
ARCHITECTURE = ("width", "dim", "clusters", "isotropic", "c4", "local_norm", "attention", "regions", "input_size")


def family_of(backbone: str) -> str:
    """The settings family of a backbone: cnn, sift_netvlad or image."""
    return backbone if backbone in DENSE_MODELS or backbone in LOCAL_MODELS else "image"


def defaults(backbone: str) -> dict[str, Any]:
    """A family's settings, defaults resolved (None: chosen from the data)."""
    family = family_of(backbone)
    if family == "cnn":
        return {**asdict(DenseConf()), "input_size": None}
    if family == "sift_netvlad":
        return {**asdict(NetVladConf()), "checkpoint_every": None}
    from groundret.training.cnn import DEFAULT_STEPS, DEFAULT_VAL_EVERY, DEFAULTS

    skip = ("backbone", "textures", "seed", "weights")
    return {**{k: v for k, v in DEFAULTS.items() if k not in skip}, "steps": DEFAULT_STEPS, "val_every": DEFAULT_VAL_EVERY,
            "checkpoint_every": None}


def settings(backbone: str, preset: str = DEFAULT_PRESET, given: list[str] | None = None) -> tuple[dict, set[str]]:
    """The family's settings: defaults, then ``preset``, then ``given`` (NAME=VALUE entries).

    Returns (settings, the names ``given`` set). A name the family does not have, or a value
    that does not parse, is an InputError.
    """
    from groundret.models.backbones import parse_size

    family = family_of(backbone)
    size = {"input_size": lambda text: None if text.strip().lower() in ("", "none") else list(parse_size(text))}
    out, named = merge_settings(defaults(backbone), PRESETS[preset][family], given or [], f"--backbone {backbone}",
                                parsers=size, kinds={"embedding_dim": "int", "val_k": "int", "checkpoint_every": "int"})
    if family == "cnn" and "val_every" in named and "warmup_val_every" not in named:
        out["warmup_val_every"] = out["val_every"]  # the default trains the InfoNCE phase only
    for name in ("steps", "batch_size", "val_every", "checkpoint_every", "clusters", "descriptors", "group_size"):
        if name in named and out.get(name) is not None and out[name] <= 0:
            raise InputError(None, f"--set {name} must be positive, got {out[name]}")
    return out, named


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from groundret.models.backbones import USER_BACKBONES

    parser.add_argument("data", type=Path, nargs="*", help="dataset folders (SPEC layout); with several, floors are "
                                                           "named FOLDER/texture (cnn only)")
    parser.add_argument("--out", type=Path, help="checkpoint file to write (and to continue with --resume)")
    parser.add_argument("--backbone", default=DEFAULT_BACKBONE, metavar="{" + ",".join([*DENSE_MODELS, *LOCAL_MODELS, *USER_BACKBONES]) + "}",
                        help="model family (default cnn: the CPU CNN, one network for every floor; sift_netvlad: "
                             "NetVLAD over SIFT, one head per floor; resnet50, densenet161: the paper's image CNNs)")
    parser.add_argument("--preset", default=DEFAULT_PRESET, choices=list(PRESETS),
                        help="named settings: " + "; ".join(f"{n}: {h}" for n, h in PRESET_HELP.items())
                             + f" (default {DEFAULT_PRESET})")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="one setting over the preset, e.g. clusters=64 (repeatable; see --show-settings)")
    parser.add_argument("--show-settings", action="store_true", help="print the family's settings at this preset and exit")
    parser.add_argument("--minutes", type=float, help="time budget; stops cleanly and writes the checkpoint (default: none)")
    parser.add_argument("--steps", type=int, help="optimisation steps (default: the preset's; cnn: per floor, "
                                                  "summed for one network for every floor)")
    parser.add_argument("--textures", help="comma-separated texture names, looked up in every folder (default: all)")
    parser.add_argument("--seed", type=int, help="seed of weights, k-means, batches and augmentation (default 0)")
    parser.add_argument("--per-floor", action="store_true", help="cnn: one network per floor (default: one for all)")
    parser.add_argument("--from-map", action="store_true", help="cnn: adapt to DATA's floors from their maps alone "
                                                                "(no training sequence is read)")
    parser.add_argument("--init", type=Path, help="cnn: the model to start from (default with --from-map: the shipped "
                                                  "default; otherwise a new network)")
    parser.add_argument("--weights", type=Path, help="image CNNs: local ImageNet weights (state dict); never downloaded")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    parser.add_argument("--card", type=Path, help="write a model card JSON (command, data, validation, kept step)")
    parser.add_argument("--curve", type=Path, help="cnn and image CNNs: write the training curve to this PNG")
    parser.add_argument("--resume", action="store_true", help="continue the interrupted run of --out where it stopped")


def _refuse(args: argparse.Namespace, names: tuple[str, ...], why: str) -> None:
    for name in names:
        if getattr(args, name) not in (None, False):
            raise InputError(None, f"--{name.replace('_', '-')} {why}")


def run_netvlad(args: argparse.Namespace, conf: dict, command: str) -> int:
    from groundret.training import netvlad

    _refuse(args, ("weights", "curve"), f"does not apply to --backbone {args.backbone}")
    every = conf.pop("checkpoint_every")
    nv = conf_with(**{**conf, "steps": args.steps or conf["steps"], "seed": args.seed})
    netvlad.main(nv, args.data[0], args.out, parse_name_list(args.textures), args.minutes, args.threads, args.card,
                 command, resume=args.resume, checkpoint_every=every)
    return 0


def run_dense(args: argparse.Namespace, conf: dict, named: set[str], command: str) -> int:
    from groundret.training import dense

    _refuse(args, ("weights",), f"does not apply to --backbone {args.backbone}")
    if args.from_map and args.per_floor:
        raise InputError(None, "--from-map adapts one model for every floor; it does not go with --per-floor")
    init = args.init
    if args.from_map and init is None:
        from groundret.retrieval.methods.dml import default_model

        init = default_model()
    if init is not None:  # the model's own architecture, this run's training settings
        for name in ARCHITECTURE:
            if name in named:
                raise InputError(None, f"--set {name} is the --init model's own; it does not go with --init")
    size = conf.pop("input_size")
    known = {f.name for f in fields(DenseConf)}
    dc = dense_conf(**{**{k: v for k, v in conf.items() if k in known}, "steps": args.steps or conf["steps"],
                       "seed": args.seed})
    if not args.per_floor:
        dc = dense_conf(**{**dc.__dict__, "wide_augment": True})  # a model for every floor: conditions drawn widely
    dense.main(dc, args.data, args.out, parse_name_list(args.textures), args.minutes, args.threads, args.card, args.curve,
               command, tuple(size) if size else None, resume=args.resume, per_floor=args.per_floor,
               from_map=args.from_map, init=init, max_steps=None if args.per_floor else args.steps)
    return 0


def run_image(args: argparse.Namespace, conf: dict, command: str) -> int:
    from groundret.training import cnn

    if args.weights is not None and not args.weights.is_file():
        raise InputError(args.weights, "weights file not found (weights are only read from a local file; nothing is downloaded)")
    steps = conf.pop("steps")
    cnn.main({**conf, "backbone": args.backbone, "weights": str(args.weights) if args.weights else None, "seed": args.seed,
              "textures": parse_name_list(args.textures), "steps": args.steps or (None if args.minutes else steps),
              "minutes": args.minutes, "threads": args.threads, "curve": args.curve, "card": args.card,
              "command": command}, args.data[0], args.out, resume=args.resume)
    return 0


def run(args: argparse.Namespace) -> int:
    import shlex

    from groundret.models.backbones import BACKBONES

    if args.backbone not in (*DENSE_MODELS, *LOCAL_MODELS, *BACKBONES):  # the test model is accepted, not offered
        raise InputError(None, f"--backbone: unknown family {args.backbone!r} "
                               f"(known: {', '.join([*DENSE_MODELS, *LOCAL_MODELS, 'resnet50', 'densenet161'])})")
    conf, named = settings(args.backbone, args.preset, args.set)
    if args.show_settings:
        print_settings(conf)
        return 0
    if not args.data:
        raise InputError(None, "a dataset folder is required")
    if args.out is None:
        raise InputError(None, "--out is required")
    for name in ("steps", "threads"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise InputError(None, f"--{name} must be positive, got {value}")
    if args.minutes is not None and not args.minutes > 0:
        raise InputError(None, f"--minutes must be positive, got {args.minutes}")
    command = shlex.join(args.argv) if getattr(args, "argv", None) else ""
    if family_of(args.backbone) == "cnn":
        code = run_dense(args, conf, named, command)
    else:
        _refuse(args, ("per_floor", "from_map", "init"), "applies only to --backbone cnn")
        if len(args.data) > 1:
            raise InputError(args.data[1], f"--backbone {args.backbone} trains on one dataset folder")
        code = run_netvlad(args, conf, command) if args.backbone in LOCAL_MODELS else run_image(args, conf, command)
    print(args.out)
    return code
