"""The ``groundret`` command line: a thin layer over one module per pipeline stage.

Each verb's module defines ``add_arguments(parser)`` and ``run(args) -> int``. Modules are
imported only for the verb that runs, so ``groundret --help`` stays fast. Bad input ends a
verb with one line and exit status 2; Ctrl-C or SIGTERM with one line saying what a rerun does
(``ON_INTERRUPT``) and exit status 130; never with a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable, Sequence

from groundret.errors import InputError
from groundret.interrupts import terminate_interrupts

# verb -> (module, one-line help)
VERBS: dict[str, tuple[str, str]] = {
    "synth": ("groundret.data.synth.cli", "generate a procedural ground-texture dataset (SPEC layout)"),
    "photos": ("groundret.data.photos", "build the real-photo check set (maps cut from real photographs)"),
    "stress": ("groundret.data.stress", "a copy of a dataset with its test frames strongly blurred and dimmed"),
    "pairs": ("groundret.training.pairs", "count and write the balanced training pairs of a dataset"),
    "train": ("groundret.training.train", "train the deep metric learning model (overlap loss)"),
    "index": ("groundret.localization.index_map", "a map's stores: its references' vectors in a vector database (Milvus), their features on disk"),
    "retrieve": ("groundret.retrieval.retrieve", "retrieve the top-k references of each query -> RETRIEVALS.tsv"),
    "project": ("groundret.training.projection", "fit a compact-embedding projection (PCA-whitening, float16) for a DML model"),
    "map-rerank": ("groundret.retrieval.map_rerank", "re-rank a RETRIEVALS.tsv by where its candidates lie on the map"),
    "evaluate": ("groundret.evaluation.evaluate", "score RETRIEVALS.tsv files: R_x@k, failures, plots"),
    "sweep-bow": ("groundret.retrieval.bow_sweep", "sweep Bag-of-Words feature type and keypoint count per texture"),
    "localize": ("groundret.localization.localize", "initial localization by feature matching against candidates"),
    "benchmark": ("groundret.evaluation.benchmark", "every method, retrieval and localization, one report"),
    "paper": ("groundret.evaluation.paper", "the paper's Table 3, plots and localization timings in one resumable run"),
}


def _top_parser(prog: str, verbs: dict[str, tuple[str, str]], description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="verbs:\n" + "\n".join(f"  {v:<10} {h}" for v, (_, h) in verbs.items())
                                     + f"\n\nrun '{prog} VERB --help' for a verb's options")
    parser.add_argument("verb", choices=list(verbs), metavar="VERB", help="one of: " + ", ".join(verbs))
    parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


# What a rerun does after Ctrl-C: a verb module's own ``ON_INTERRUPT`` line, else this one.
DEFAULT_ON_INTERRUPT = "no output was left half-written; rerun the same command to redo it"


def interrupted_message(prog: str, verb: str | None, verbs: dict[str, tuple[str, str]] | None = None) -> str:
    """The one line a command prints when Ctrl-C (or SIGTERM) stops it: the verb module's
    ``ON_INTERRUPT`` (what a rerun does) where it has one."""
    module = sys.modules.get(verbs[verb][0]) if verbs and verb in verbs else None
    what = f"{prog} {verb}" if verb else prog
    return f"{what}: interrupted; {getattr(module, 'ON_INTERRUPT', DEFAULT_ON_INTERRUPT)}"


def run_verbs(prog: str, verbs: dict[str, tuple[str, str]], description: str, argv: Sequence[str] | None = None) -> int:
    """Dispatch ``argv`` to a verb module; InputError -> one line and exit status 2, Ctrl-C or
    SIGTERM -> one line and exit status 130 (never a traceback)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    verb = argv[0] if argv and argv[0] in verbs else None
    with terminate_interrupts():
        return guarded(prog, lambda: _dispatch(prog, verbs, description, argv), verb, verbs)


def _dispatch(prog: str, verbs: dict[str, tuple[str, str]], description: str, argv: list[str]) -> int | None:
    top = _top_parser(prog, verbs, description)
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0 if argv else 2
    if argv[0] == "--version":
        from groundret import __version__

        print(f"{prog} {__version__}")
        return 0
    if argv[0] not in verbs:
        top.print_usage(sys.stderr)
        print(f"{prog}: error: unknown verb {argv[0]!r} (choose from {', '.join(verbs)})", file=sys.stderr)
        return 2
    verb = argv[0]
    module_name, help_text = verbs[verb]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"{prog} {verb}", description=help_text)
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    args.argv = [prog, *argv]  # the command line as given, for what records it (model cards, reports)
    return module.run(args)


def guarded(prog: str, action: Callable[[], int | None], verb: str | None = None,
            verbs: dict[str, tuple[str, str]] | None = None) -> int:
    """Run ``action``: its exit status, 2 after an InputError, 130 after Ctrl-C, 1 after an
    OSError (a full disk: one line each, never a traceback)."""
    try:
        code = action()
    except InputError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(interrupted_message(prog, verb, verbs), file=sys.stderr, flush=True)
        return 130
    except BrokenPipeError:
        return 0
    except OSError as exc:  # the machine, not the input: a full disk, a vanished folder (nothing half-written)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{prog}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 1
    return int(code or 0)


def main(argv: Sequence[str] | None = None) -> None:
    sys.exit(run_verbs("groundret", VERBS, "Retrieval and initial localization for ground cameras.", argv))


if __name__ == "__main__":
    main()
