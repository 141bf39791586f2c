"""Stage: ``groundret train``, the command line of both DML families.

* ``sift_netvlad`` (the default, the family of the shipped default model): a NetVLAD head
  per texture over RootSIFT descriptors (``groundret.training.netvlad``);
* ``cnn``, the CPU CNN family (pixels in): dense descriptors of a small fully-convolutional
  net aggregated by a NetVLAD head, one model per texture (``groundret.training.dense``);
* the image CNNs of ``groundret.models.backbones.BACKBONES`` (pixels in;
  ``groundret.training.cnn``), with torchrun.

Every family keeps the best checkpoint on held-out validation (validated at step 0 too;
``groundret.training.best``), and its model card names the kept step.

Both resume a killed or interrupted run exactly with ``--resume`` (the CNNs from the
checkpoint in ``--out``, NetVLAD from ``OUT.partial``): the same weights as one run.

Each option's help gives its default for each family; an option that does not apply to
the chosen family is refused, never silently ignored.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from groundret.data.dataset import parse_name_list
from groundret.errors import InputError
from groundret.models.dense_cnn import DENSE_MODELS, DenseConf, dense_conf
from groundret.models.netvlad import LOCAL_MODELS, NetVladConf, conf_with
from groundret.training.cnn import DEFAULT_STEPS, DEFAULTS, LOSSES
from groundret.training.netvlad import DEFAULT_CHECKPOINT_EVERY
from groundret.training.report import train_command

# the family that won the measurements (README, retrieval): fewer retrieval failures and more
# queries localized from its top k on the demo floors, ahead at every threshold on both real-photo sets
DEFAULT_BACKBONE = "cnn"
# CNN-only options: refused with --backbone sift_netvlad rather than silently ignored
CNN_ONLY = ("embedding_dim", "input_size", "weights", "loss", "group_size", "weight_decay", "no_augment",
            "rotate_deg", "val_every", "val_k", "curve")
NETVLAD_ONLY = ("clusters", "descriptors", "reference_blur")
DENSE_ONLY = ("warmup", "local_norm", "kernels", "descriptor_dim", "attention", "regions")
# options the dense cnn family takes besides the common ones
DENSE_OPTIONS = ("clusters", "input_size", "no_augment", "rotate_deg", "val_every", "curve") + DENSE_ONLY


def _both(cnn: object, netvlad: object, dense: object = None) -> str:
    dense = cnn if dense is None else dense
    return f"default {netvlad} for sift_netvlad, {dense} for cnn, {cnn} for the image CNNs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from groundret.models.backbones import BACKBONES

    nv = NetVladConf()
    dc = DenseConf()
    parser.add_argument("data", type=Path, nargs="+", help="dataset folder (SPEC layout); the cnn family takes several, "
                                                           "their floors named FOLDER/texture")
    parser.add_argument("--out", type=Path, required=True, help="checkpoint file to write (and to continue with --resume)")
    parser.add_argument("--backbone", choices=list(LOCAL_MODELS) + list(DENSE_MODELS) + list(BACKBONES), default=DEFAULT_BACKBONE,
                        help=f"model family (default {DEFAULT_BACKBONE}). cnn: the CPU CNN family, pixels in, dense "
                             "descriptors of a small fully-convolutional net of C4 group convolutions with a NetVLAD "
                             "head, one network for every floor (or --per-floor), groundret.models.dense_cnn; "
                             "sift_netvlad: a NetVLAD head per texture over SIFT descriptors, groundret.models.netvlad; "
                             "the others are image CNNs with one pooled embedding")
    parser.add_argument("--steps", type=int, help="optimisation steps (default: sift_netvlad "
                        f"{nv.steps} per texture; cnn {dc.steps:,} per floor, all of them for one model for every floor, "
                        f"unbounded under --minutes; image CNNs {DEFAULT_STEPS} unless --minutes)")
    parser.add_argument("--minutes", type=float, help="time budget of this invocation (cnn --per-floor and sift_netvlad: "
                                                      "shared by the floors); stops cleanly and writes the checkpoint")
    parser.add_argument("--batch-size", type=int, help="per step: training images (sift_netvlad, cnn, allpairs) or pairs (pairs) "
                                                       f"({_both(DEFAULTS['batch_size'], nv.batch_size, dc.batch_size)}; "
                                                       f"sift_netvlad and cnn against {nv.references} and {dc.references} references)")
    parser.add_argument("--lr", type=float, help=f"Adam learning rate ({_both(DEFAULTS['lr'], nv.lr, f'{dc.lr:g} (the joint phase, none with the default --warmup 1; the InfoNCE phase: {dc.warmup_lr:g})')})")
    parser.add_argument("--seed", type=int, help=f"seed of k-means / initial weights, batches and augmentation (default {DEFAULTS['seed']})")
    parser.add_argument("--textures", help="comma-separated texture names, looked up in every DATA folder (default: all; "
                                           "sift_netvlad and cnn --per-floor: one model each, cnn and image CNNs: one model "
                                           "for all)")
    parser.add_argument("--val-fraction", type=float, help="held-out tail of each training sequence; the best validated model "
                                                           f"is kept ({_both(DEFAULTS['val_fraction'], nv.val_fraction, dc.val_fraction)})")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    parser.add_argument("--card", type=Path, help="write a model card JSON (command, time, data, validation recall)")
    parser.add_argument("--resume", action="store_true", help="continue the interrupted run of --out exactly where it stopped "
                                                              "(sift_netvlad and cnn: from OUT.partial; image CNNs: from the checkpoint OUT)")
    parser.add_argument("--checkpoint-every", type=int, help="save the run's state every N steps "
                                                             f"({_both('--val-every', DEFAULT_CHECKPOINT_EVERY)}; also at Ctrl-C)")
    nvg = parser.add_argument_group("sift_netvlad options")
    nvg.add_argument("--clusters", type=int, help=f"NetVLAD clusters K (default {nv.clusters} for sift_netvlad, "
                                                  f"{dc.clusters} for cnn)")
    nvg.add_argument("--descriptors", type=int, help=f"strongest SIFT descriptors aggregated per image (default {nv.descriptors})")
    nvg.add_argument("--reference-blur", help="comma-separated Gaussian sigmas (px) of the blurred reference variants, or 'none' "
                                              f"(default {','.join(map(str, nv.reference_blur)) or 'none'})")
    cnn = parser.add_argument_group("CNN options")
    cnn.add_argument("--embedding-dim", type=int, help="embedding size (default: 1000 for torchvision backbones, 128 for smallcnn)")
    cnn.add_argument("--input-size", help="WxH the images are downscaled to (default: backbone width, images' aspect; cnn: "
                                          "the images' size, divided by the smallest integer that makes it at most 192 wide)")
    cnn.add_argument("--weights", type=Path, help="local ImageNet weights (state dict) for a torchvision backbone; never downloaded")
    cnn.add_argument("--loss", choices=list(LOSSES), help="allpairs: overlap loss on every in-batch pair, positives and zeros "
                                                          f"balanced; pairs: the paper's pair list (default {DEFAULTS['loss']})")
    cnn.add_argument("--group-size", type=int, help=f"allpairs: an anchor and group-size - 1 of its positives per group (default {DEFAULTS['group_size']})")
    cnn.add_argument("--weight-decay", type=float, help=f"Adam weight decay (default {DEFAULTS['weight_decay']})")
    cnn.add_argument("--no-augment", action="store_true", help="no flips or rotations (cnn: no rotations and no blur, "
                                                                 "gamma, LED-spot, occlusion or noise)")
    cnn.add_argument("--rotate-deg", type=float, help=f"rotation augmentation range +-degrees (default {DEFAULTS['rotate_deg']:g}, "
                                                      f"cnn {dc.rotate_deg:g})")
    cnn.add_argument("--val-every", type=int, help=f"validate every N steps (default 200; cnn {dc.warmup_val_every} during the InfoNCE "
                                                     f"phase, {dc.val_every} in the joint phase; also at step 0)")
    cnn.add_argument("--val-k", type=int, help="k of the validation recall (default: 100 per 2,014 references, as the benchmark)")
    cnn.add_argument("--warmup", type=float, help=f"cnn: share of the budget spent first on the InfoNCE alone, trunk only, "
                                                  f"before the head is fitted again and both losses train both (default "
                                                  f"{dc.warmup:g}: the InfoNCE alone, no joint phase; 0: no warm-up)")
    cnn.add_argument("--local-norm", type=float, help="cnn: standardise the input over a Gaussian window of sigma this share "
                                                      "of the image width, so that a smooth change of gain (an LED spot at "
                                                      f"night) leaves it as it was (default {dc.local_norm:g}, measured better "
                                                      "than 0 on the demo and both real-photo sets, README; 0: the whole image's "
                                                      "mean and deviation, as checkpoints before the option)")
    cnn.add_argument("--descriptor-dim", type=int, help=f"cnn: size D of the dense local descriptors; the embedding is "
                                                        f"clusters x D (default {dc.dim}: {dc.clusters} x {dc.dim} = "
                                                        f"{dc.embedding_dim:,})")
    cnn.add_argument("--kernels", choices=("c4", "radial"), help="cnn: the trunk's convolutions. c4: every kernel at its four "
                                                                 "quarter turns, features with an orientation axis read out "
                                                                 "invariantly (sees directions, invariant to quarter turns); "
                                                                 "radial: radially symmetric kernels (invariant to any turn, "
                                                                 "blind to directions; checkpoints before the option) "
                                                                 f"(default {'c4' if dc.c4 else 'radial'}: measured better on "
                                                                 "the demo floors and the real-photo check set, 2 to 3 points "
                                                                 "lower on the held-out ground set, README)")
    cnn.add_argument("--attention", type=float, help="cnn: weigh each local descriptor in the aggregation by the length "
                                                     "of the trunk's output there, over its image mean, to this power "
                                                     f"(default {dc.attention:g}: measured better than 0 on the demo and "
                                                     "the held-out ground set, level on the real-photo check set, README; "
                                                     "0: all alike, as checkpoints before the option)")
    cnn.add_argument("--regions", type=int, metavar="N", help="cnn: the region scale retrieval uses with this model (stored "
                                                                 "in it, not trained): besides the whole image, windows of 1/N "
                                                                 "of its side at a stride of 1/(2N), references ranked by their "
                                                                 f"best pair of vectors (default {dc.regions}: measured on the "
                                                                 "demo floors, README; 0: the whole image only; groundret "
                                                                 "retrieve --regions overrides it)")
    cnn.add_argument("--per-floor", action="store_true", help="cnn: one network per floor, each trained on its own "
                                                              "posed sequences and served only for that floor's name "
                                                              "(default: one network for every floor, batches mixing them)")
    cnn.add_argument("--from-map", action="store_true", help="cnn: adapt a model to DATA's floors from their maps alone "
                                                             "(references, their poses, and views composed from them); "
                                                             "no training sequence is read")
    cnn.add_argument("--init", type=Path, help="cnn: the model for every floor to start from (default with --from-map: "
                                               "the shipped default model's network; otherwise a new network)")
    cnn.add_argument("--curve", type=Path, help="write the training curve (loss, validation recall) to this PNG")


def run_netvlad(args: argparse.Namespace) -> int:
    from groundret.training import netvlad

    for name in CNN_ONLY + DENSE_ONLY:
        if getattr(args, name) not in (None, False):
            raise InputError(None, f"--{name.replace('_', '-')} does not apply to --backbone {args.backbone}")
    blur = None
    if args.reference_blur is not None:
        text = args.reference_blur.strip().lower()
        try:
            blur = () if text in ("", "none") else tuple(float(v) for v in text.split(","))
        except ValueError:
            raise InputError(None, f"--reference-blur must be comma-separated numbers or 'none', got {args.reference_blur!r}") from None
    conf = conf_with(reference_blur=blur, clusters=args.clusters, descriptors=args.descriptors, steps=args.steps,
                     batch_size=args.batch_size, lr=args.lr, seed=args.seed, val_fraction=args.val_fraction)
    command = train_command()
    netvlad.main(conf, args.data, args.out, parse_name_list(args.textures), args.minutes, args.threads, args.card, command,
                 resume=args.resume, checkpoint_every=args.checkpoint_every)
    print(args.out)
    return 0


def run_dense(args: argparse.Namespace) -> int:
    from groundret.models.backbones import parse_size
    from groundret.training import dense

    init = args.init
    if args.from_map and init is None:
        from groundret.retrieval.methods.dml import default_model

        init = default_model()
    if args.from_map and args.per_floor:
        raise InputError(None, "--from-map adapts one model for every floor; it does not go with --per-floor")

    for name in CNN_ONLY + NETVLAD_ONLY + ("checkpoint_every",):
        if name not in DENSE_OPTIONS and getattr(args, name) not in (None, False):
            raise InputError(None, f"--{name.replace('_', '-')} does not apply to --backbone {args.backbone}")
    conf = dense_conf(clusters=args.clusters, steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                      val_fraction=args.val_fraction, val_every=args.val_every, warmup_val_every=args.val_every,
                      rotate_deg=args.rotate_deg,
                      warmup=args.warmup, local_norm=args.local_norm,
                      c4=None if args.kernels is None else args.kernels == "c4", dim=args.descriptor_dim,
                      attention=args.attention, regions=args.regions)
    if args.no_augment:
        conf = dense_conf(**{**conf.__dict__, "rotate_deg": 0.0, "photometric": False})
    command = train_command()
    size = parse_size(args.input_size) if args.input_size else None
    if init is not None:  # the model's own architecture, this run's training settings
        for name in ("clusters", "descriptor_dim", "kernels", "local_norm", "attention", "regions", "input_size"):
            if getattr(args, name) is not None:
                raise InputError(None, f"--{name.replace('_', '-')} is the --init model's own; it does not go with --init")
    if not args.per_floor:
        conf = dense_conf(**{**conf.__dict__, "wide_augment": True})  # a model for every floor: conditions drawn widely
    dense.main(conf, args.data, args.out, parse_name_list(args.textures), args.minutes, args.threads, args.card, args.curve,
               command, size, resume=args.resume, per_floor=args.per_floor, from_map=args.from_map, init=init,
               max_steps=None if args.per_floor else args.steps)
    print(args.out)
    return 0


def run(args: argparse.Namespace) -> int:
    from groundret.models.backbones import parse_size
    from groundret.training import cnn

    for name in ("steps", "batch_size", "group_size", "val_every", "checkpoint_every", "threads", "val_k", "clusters",
                 "descriptors"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise InputError(None, f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.minutes is not None and not args.minutes > 0:
        raise InputError(None, f"--minutes must be positive, got {args.minutes}")
    if args.backbone in DENSE_MODELS:
        return run_dense(args)
    for name in ("per_floor", "from_map", "init"):
        if getattr(args, name) not in (None, False):
            raise InputError(None, f"--{name.replace('_', '-')} applies only to --backbone cnn")
    if len(args.data) > 1:
        raise InputError(args.data[1], f"--backbone {args.backbone} trains on one dataset folder")
    args.data = args.data[0]
    if args.backbone in LOCAL_MODELS:
        return run_netvlad(args)
    for only, family in ((NETVLAD_ONLY, LOCAL_MODELS), (DENSE_ONLY, DENSE_MODELS)):
        for name in only:
            if getattr(args, name) is not None:
                raise InputError(None, f"--{name.replace('_', '-')} applies only to --backbone {', '.join(family)}")

    conf = {"backbone": args.backbone, "embedding_dim": args.embedding_dim,
            "input_size": list(parse_size(args.input_size)) if args.input_size else None,
            "weights": str(args.weights) if args.weights else None, "batch_size": args.batch_size, "lr": args.lr,
            "weight_decay": args.weight_decay, "seed": args.seed, "textures": parse_name_list(args.textures),
            "augment": False if args.no_augment else None, "rotate_deg": args.rotate_deg,
            "val_fraction": args.val_fraction, "val_k": args.val_k, "loss": args.loss, "group_size": args.group_size,
            "steps": args.steps, "minutes": args.minutes, "val_every": args.val_every,
            "checkpoint_every": args.checkpoint_every, "threads": args.threads,
            "curve": args.curve, "card": args.card}
    if args.weights is not None and not args.weights.is_file():
        raise InputError(args.weights, "weights file not found (weights are only read from a local file; nothing is downloaded)")
    cnn.main(conf, args.data, args.out, resume=args.resume)
    print(args.out)
    return 0
