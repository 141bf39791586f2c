"""The ``groundret`` command line: a thin layer over one module per pipeline stage.

Each verb's module defines ``add_arguments(parser)`` and ``run(args) -> int``. Modules are
imported only for the verb that runs, so ``groundret --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable, Sequence

from groundret.errors import InputError

# verb -> (module, one-line help)
VERBS: dict[str, tuple[str, str]] = {
    "synth": ("groundret.data.synth.cli", "generate a procedural ground-texture dataset (SPEC layout)"),
    "photos": ("groundret.data.photos", "build the real-photo check set (maps cut from real photographs)"),
    "pairs": ("groundret.data.pairs", "count and write the balanced training pairs of a dataset"),
    "train": ("groundret.training.train", "train the deep metric learning model (overlap loss)"),
    "retrieve": ("groundret.retrieval.retrieve", "retrieve the top-k references of each query -> RETRIEVALS.tsv"),
    "evaluate": ("groundret.evaluation.evaluate", "score RETRIEVALS.tsv files: R_x@k, failures, plots"),
    "sweep-bow": ("groundret.retrieval.bow_sweep", "sweep Bag-of-Words feature type and keypoint count per texture"),
    "localize": ("groundret.localization.localize", "initial localization by feature matching against candidates"),
    "benchmark": ("groundret.evaluation.benchmark", "every method, retrieval and localization, one report"),
}


def _top_parser(prog: str, verbs: dict[str, tuple[str, str]], description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="verbs:\n" + "\n".join(f"  {v:<10} {h}" for v, (_, h) in verbs.items())
                                     + f"\n\nrun '{prog} VERB --help' for a verb's options")
    parser.add_argument("verb", choices=list(verbs), metavar="VERB", help="one of: " + ", ".join(verbs))
    parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def run_verbs(prog: str, verbs: dict[str, tuple[str, str]], description: str, argv: Sequence[str] | None = None) -> int:
    """Dispatch ``argv`` to a verb module; turn InputError into one line and exit status 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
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
    return guarded(prog, lambda: module.run(args))


def guarded(prog: str, action: Callable[[], int | None]) -> int:
    try:
        code = action()
    except InputError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    return int(code or 0)


def main(argv: Sequence[str] | None = None) -> None:
    sys.exit(run_verbs("groundret", VERBS, "Retrieval and initial localization for ground cameras.", argv))


if __name__ == "__main__":
    main()
