"""The ``groundviz`` command line: ``log`` (Rerun recording), ``serve`` (web viewer), ``demo``."""
from __future__ import annotations

from typing import Sequence

from groundret.cli import run_verbs

VERBS: dict[str, tuple[str, str]] = {
    "log": ("groundviz.recording", "write a Rerun recording (.rrd) of a dataset and its retrievals"),
    "serve": ("groundviz.app", "serve the web viewer (Viser) of a dataset and its retrievals"),
    "demo": ("groundviz.demo", "demo data, DML and BoW retrievals, localization, recording and viewer"),
}


def main(argv: Sequence[str] | None = None) -> None:
    import sys

    sys.exit(run_verbs("groundviz", VERBS, "groundviz: inspect ground-camera retrieval and localization.", argv))


if __name__ == "__main__":
    main()
