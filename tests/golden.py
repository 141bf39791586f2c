"""The golden pipeline: every stage on ``tiny`` through the command line (its entry point, in this
process), outputs normalised.

``run_pipeline(work)`` runs synth, retrieve with every method (and each shipped DML
model), evaluate, localize (all references and top-k) and ``groundviz log``, then returns
``{relative path: content}`` for every output: text files as they are, JSON with its timing
fields dropped, TSV with its timing columns dropped, images as their shape and 8 x 8 block
means, and the .rrd file as its sorted entity-path list.

``same(got, expected)`` compares them as a machine other than the one that wrote the
expectation computes them: numbers (in JSON, and the numeric fields of TSV rows) to a relative
1e-3, image block means to half a gray level, everything else exactly. Another CPU's vector
units round floats differently (seen: a few rendered pixels one gray level off, distances off
in their sixth digit; the default model's, through its float16 components and product-quantised
codes, up to 7.8e-4 relative on an Intel Xeon against the AMD EPYC that wrote the expectation,
every ranking the same; 1.5e-3 the other way round), so byte digests failed on a correct run.
A retrieval's distances (``RETRIEVAL_DISTANCE``, the last field of a ``retrievals/*.tsv`` row) are
therefore compared to a relative 5e-3: a reference whose float features move by such rounding can
land a sub-vector on the neighbouring product-quantiser code; the references and their order
are still compared exactly.

The expectation lives in ``tests/golden/tiny.json``. When a change means to change outputs,
regenerate it with::

    .venv/bin/python tests/golden.py --update

and review the diff of ``tests/golden/tiny.json`` in that commit.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import sys
from pathlib import Path

from cli_runner import run_in_process

EXPECTED = Path(__file__).parent / "golden" / "tiny.json"
ROOT = Path(__file__).resolve().parents[1]
K = 5
# Keys and TSV columns that hold wall-clock measurements (never reproducible).
TIMING = re.compile(r"(^|_)(time|times|seconds|ms|elapsed|duration)(_|$)|time_ms|_ms_|^ms_|seconds|wall")
# Keys that name what this machine ran on (the nearest-neighbour back end "bf" picked for the
# CPU): the results are the same on every back end, these names are not.
MACHINE = {"backends"}
IMAGE_SUFFIXES = {".png", ".pgm", ".jpg", ".jpeg", ".tif", ".tiff"}
REL_TOL, ABS_TOL = 1e-3, 1e-6  # numbers
DISTANCE_REL_TOL = 5e-3        # the distance of a retrievals/*.tsv row (see the docstring)
RETRIEVAL_DISTANCE = re.compile(r"(^|/)retrievals/[^/]+\.tsv$")
GRAY_TOL = 0.5                 # image block means, gray levels
BLOCKS = 8

# (name, method, extra arguments) of every retrieval the golden run makes.
RETRIEVALS = (
    ("dml", "dml", []),  # the default: the compact cnn-family model
    ("dml_netvlad", "dml", ["--model", str(ROOT / "assets" / "models" / "dml_netvlad_demo.pt")]),
    ("bow", "bow", []),
    ("imagenet", "imagenet", ["--imagenet-backbone", "smallcnn"]),
    ("random", "random", ["--seed", "3"]),
)


def _cli(prog: str, *args: str, env: dict[str, str]) -> None:
    res = run_in_process(prog, *args, env=env)
    if res.code != 0:
        raise RuntimeError(f"{prog} {' '.join(args)} failed ({res.code}):\n{res.stderr}")


def _drop_timing(value):
    if isinstance(value, dict):
        return {k: _drop_timing(v) for k, v in value.items() if not TIMING.search(str(k)) and k not in MACHINE}
    if isinstance(value, list):
        return [_drop_timing(v) for v in value]
    return value


def _normalise(path: Path, work: Path):
    rel = path.relative_to(work).as_posix()
    suffix = path.suffix.lower()
    if suffix in IMAGE_SUFFIXES:
        return _image_fingerprint(path)
    if suffix == ".rrd":
        from rerun.chunk import RrdReader

        return sorted({str(chunk.entity_path) for chunk in RrdReader(path).stream()})
    text = path.read_text(encoding="utf-8")
    text = text.replace(str(work), "<work>").replace(str(ROOT), "<root>")
    if suffix == ".json":
        return _drop_timing(json.loads(text))
    if suffix == ".tsv":
        rows = [line.split("\t") for line in text.splitlines()]
        keep = [i for i, name in enumerate(rows[0]) if not TIMING.search(name)] if rows else []
        return ["\t".join(row[i] for i in keep if i < len(row)) for row in rows]
    del rel
    return text.splitlines()


def _image_fingerprint(path: Path) -> dict:
    """{"image": shape, "blocks": the mean of each of BLOCKS x BLOCKS blocks (per channel)}."""
    import cv2
    import numpy as np

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return {"unreadable": hashlib.sha256(path.read_bytes()).hexdigest()}
    h, w = img.shape[:2]
    rows, cols = np.array_split(np.arange(h), BLOCKS), np.array_split(np.arange(w), BLOCKS)
    means = [float(img[r[0]:r[-1] + 1, c[0]:c[-1] + 1].mean()) for r in rows if len(r) for c in cols if len(c)]
    return {"image": list(img.shape), "blocks": " ".join(f"{m:.2f}" for m in means)}  # one line in the file


def _same_field(a: str, b: str, rel_tol: float = REL_TOL) -> bool:
    if a == b:
        return True
    try:
        x, y = float(a), float(b)
    except ValueError:
        return False
    return math.isclose(x, y, rel_tol=rel_tol, abs_tol=ABS_TOL)


def same(got, expected, key: str = "") -> bool:
    """Whether a normalised output matches its expectation up to another machine's rounding
    (``key``: the output's file name, or the JSON key above the value)."""
    if isinstance(got, dict) and isinstance(expected, dict):
        if got.keys() != expected.keys():
            return False
        if "blocks" in got and "image" in got:
            a, b = ([float(v) for v in d["blocks"].split()] for d in (got, expected))
            return got["image"] == expected["image"] and len(a) == len(b) and all(abs(x - y) <= GRAY_TOL for x, y in zip(a, b))
        return all(same(got[k], expected[k], k) for k in got)
    if isinstance(got, list) and isinstance(expected, list):
        return len(got) == len(expected) and all(same(a, b, key) for a, b in zip(got, expected))
    if isinstance(got, bool) or isinstance(expected, bool):
        return got == expected
    if isinstance(got, (int, float)) and isinstance(expected, (int, float)):
        return math.isclose(got, expected, rel_tol=REL_TOL, abs_tol=ABS_TOL)
    if isinstance(got, str) and isinstance(expected, str) and "\t" in got:
        fa, fb = got.split("\t"), expected.split("\t")
        tols = [REL_TOL] * len(fa)
        if RETRIEVAL_DISTANCE.search(key) and tols:
            tols[-1] = DISTANCE_REL_TOL
        return len(fa) == len(fb) and all(_same_field(a, b, t) for a, b, t in zip(fa, fb, tols))
    return got == expected


def run_pipeline(work: Path) -> dict:
    """Run every stage on ``tiny`` under ``work``; return the normalised outputs."""
    work = Path(work)
    env = {"GROUNDRET_CACHE": str(work / "cache")}
    data, out = work / "data", work / "out"
    _cli("groundret", "synth", str(data), "--preset", "tiny", "--seed", "0", env=env)
    for name, method, extra in RETRIEVALS:
        tsv = out / "retrievals" / f"{name}.tsv"
        _cli("groundret", "retrieve", str(data), "--method", method, "--k", str(K), *extra, "--out", str(tsv), env=env)
        _cli("groundret", "evaluate", str(data), str(tsv), "--no-plots", "--out", str(out / "evaluation" / name), env=env)
    _cli("groundret", "localize", str(data), "--all", "--out", str(out / "localization" / "all"), env=env)
    for name in ("dml", "bow"):
        _cli("groundret", "localize", str(data), "--retrievals", str(out / "retrievals" / f"{name}.tsv"), "--k", str(K),
             "--out", str(out / "localization" / name), env=env)
    _cli("groundviz", "log", str(data), "--retrievals", str(out / "retrievals" / "dml.tsv"),
         "--retrievals", str(out / "retrievals" / "bow.tsv"), "--localization", str(out / "localization" / "dml"),
         "--localization", str(out / "localization" / "bow"), "--out", str(out / "recording.rrd"), env=env)
    files = sorted(p for root in (data, out) for p in root.rglob("*") if p.is_file())
    return {p.relative_to(work).as_posix(): _normalise(p, work) for p in files}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--update", action="store_true", help=f"rewrite {EXPECTED.relative_to(ROOT)}")
    parser.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one)")
    args = parser.parse_args(argv)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        got = run_pipeline(args.work or Path(tmp))
    text = json.dumps(got, indent=1, sort_keys=True) + "\n"
    if args.update:
        EXPECTED.parent.mkdir(exist_ok=True)
        tmp_path = EXPECTED.with_suffix(".json.tmp")
        tmp_path.write_text(text, encoding="utf-8")
        os.replace(tmp_path, EXPECTED)
        print(f"wrote {EXPECTED} ({len(got)} files)")
        return 0
    expected = json.loads(EXPECTED.read_text(encoding="utf-8"))
    differ = sorted(k for k in set(got) | set(expected) if k not in got or k not in expected or not same(got[k], expected[k], k))
    print("\n".join(differ) if differ else "golden outputs match")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
