"""The paper's GPU path in one prepared run: resnet50 and densenet161 trained with the overlap
loss on the ``microgps`` preset, then retrieval at k = 100 and evaluation, within about 10
minutes on one GPU.

    python -m benchmarks.gpu_backbones [--out bench/gpu] [--minutes 3] [--weights-dir DIR]

Stages (each a ``groundret`` command, printed before it runs; every output under ``--out``):

1. ``groundret synth --preset microgps --textures carpet`` (2,025 references at 640x480, a
   500-image test sequence and four condition sequences; about 4,000 images, some 4 CPU
   minutes, spread over every core) -> ``OUT/data``; skipped when it is there;
2. per backbone: ``GROUNDRET_DEVICE=cuda groundret train`` for ``--minutes`` (the kept
   checkpoint is the best validated one) -> ``OUT/<backbone>.pt`` and its card;
3. ``groundret retrieve --method dml --k 100`` on the GPU, and ``groundret evaluate`` ->
   ``OUT/eval_<backbone>/report.json``; BoW (its defaults) beside them;
4. ``OUT/summary.md`` and ``summary.json``: R_0..R_80@100, failures, training steps and
   the wall time of every stage.

``--weights-dir DIR`` reads local ImageNet weights ``DIR/<backbone>.pth`` (torchvision's
state dicts; nothing is downloaded). Without a GPU it runs on the CPU (slowly: use
``--preset tiny --backbones smallcnn --steps 2`` to check the plumbing, as the test does).
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

from groundret.io import atomic_write_json, atomic_write_text

BACKBONES = ("resnet50", "densenet161")
THRESHOLDS = ("0", "20", "40", "60", "80")


def in_subprocess(args: list[str], env: dict[str, str]) -> int:
    """``python -m groundret ARGS`` in a new process with ``env`` over this one's; its exit status."""
    return subprocess.run([sys.executable, "-m", "groundret", *args], env={**os.environ, **env}).returncode


def _groundret(args: list, env: dict | None = None, execute: Callable[[list[str], dict[str, str]], int] = in_subprocess) -> float:
    """Run one ``groundret`` command (echoed) by ``execute``; its wall time in seconds. A failure stops the run."""
    args = [str(a) for a in args]
    print("+ groundret " + " ".join(args), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    code = execute(args, dict(env or {}))
    if code != 0:
        raise SystemExit(f"gpu_backbones: {' '.join(args[:2])} failed (exit status {code})")
    return time.perf_counter() - t0


def _row(name: str, report: Path, card: Path | None, times: dict) -> dict:
    rep = json.loads(report.read_text())
    recall = rep["mean"]["recall"]  # None where no query has a reference in that overlap band
    row = {"method": name, "recall": {t: None if recall[t] is None else float(recall[t]) for t in THRESHOLDS},
           "failures": int(rep["mean"]["failures"]), "k": int(rep["k"]), "seconds": times}
    if card is not None and card.exists():
        c = json.loads(card.read_text())
        row["kept_step"] = (c.get("kept") or {}).get("step")
        row["steps"] = c.get("steps")
    return row


def main(conf: argparse.Namespace, execute: Callable[[list[str], dict[str, str]], int] = in_subprocess) -> Path:
    """The run of ``conf``; ``execute`` runs each groundret command (default: a process each)."""
    out: Path = conf.out
    run = functools.partial(_groundret, execute=execute)
    data = out / "data"
    out.mkdir(parents=True, exist_ok=True)
    synth_seconds = None  # None: the data was there already
    if not (data / conf.texture / "database.txt").exists():
        synth = ["synth", "--preset", conf.preset, "--textures", conf.texture, "--jobs", str(os.cpu_count() or 1), data]
        synth_seconds = run(synth)
    gpu = {"GROUNDRET_DEVICE": "cuda"}
    rows = []
    for backbone in conf.backbones:
        model, card = out / f"{backbone}.pt", out / f"{backbone}.json"
        train = ["train", data, "--backbone", backbone, "--out", model, "--card", card,
                 "--curve", out / f"{backbone}_curve.png"]
        train += ["--steps", conf.steps] if conf.steps else ["--minutes", conf.minutes]
        if conf.weights_dir is not None:
            train += ["--weights", conf.weights_dir / f"{backbone}.pth"]
        t = {"train": run(train, gpu)}
        tsv = out / f"{backbone}.tsv"
        t["retrieve"] = run(["retrieve", data, "--method", "dml", "--model", model, "--k", conf.k, "--out", tsv], gpu)
        t["evaluate"] = run(["evaluate", data, tsv, "--out", out / f"eval_{backbone}"])
        rows.append(_row(backbone, out / f"eval_{backbone}" / "report.json", card, t))
    t = {"retrieve": run(["retrieve", data, "--method", "bow", "--k", conf.k, "--out", out / "bow.tsv"])}
    t["evaluate"] = run(["evaluate", data, out / "bow.tsv", "--out", out / "eval_bow"])
    rows.append(_row("bow", out / "eval_bow" / "report.json", None, t))

    import torch

    device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU (no GPU found)"
    summary = {"device": device, "preset": conf.preset, "texture": conf.texture, "k": conf.k,
               "minutes": None if conf.steps else conf.minutes, "steps": conf.steps, "rows": rows, "synth_seconds": synth_seconds}
    atomic_write_json(out / "summary.json", summary)
    lines = [f"# The paper's backbones on `{conf.preset}` {conf.texture}, k = {conf.k}", "",
             f"Device: {device}. Made by `python -m benchmarks.gpu_backbones {' '.join(conf.argv)}`.", "",
             "| method | " + " | ".join(f"R_{t}@{conf.k}" for t in THRESHOLDS) + " | failures | kept step / steps | train / retrieve (s) |",
             "|---|" + "---|" * (len(THRESHOLDS) + 3)]
    for r in rows:
        steps = f"{r.get('kept_step')} / {r.get('steps')}" if "kept_step" in r else "–"
        secs = f"{r['seconds'].get('train', 0):.0f} / {r['seconds']['retrieve']:.0f}"
        lines.append(f"| {r['method']} | " + " | ".join("–" if r["recall"][t] is None else f"{100 * r['recall'][t]:.1f}"
                                                        for t in THRESHOLDS)
                     + f" | {r['failures']} | {steps} | {secs} |")
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    return out / "summary.md"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("bench/gpu"), help="output folder (default bench/gpu)")
    p.add_argument("--preset", default="microgps", help="synth preset (default microgps: the paper's scale)")
    p.add_argument("--texture", default="carpet", help="the one texture generated and trained (default carpet)")
    p.add_argument("--backbones", default=",".join(BACKBONES), help=f"comma-separated (default {','.join(BACKBONES)})")
    p.add_argument("--minutes", type=float, default=3.0, help="training budget per backbone (default 3)")
    p.add_argument("--steps", type=int, default=None, help="train this many steps instead of --minutes")
    p.add_argument("--k", type=int, default=100, help="references retrieved per query (default 100, as the paper)")
    p.add_argument("--weights-dir", type=Path, default=None, help="folder of local ImageNet weights <backbone>.pth")
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # the command line, for the summary
    args.backbones = [b for b in args.backbones.split(",") if b]
    return args


if __name__ == "__main__":
    print(main(parse_args()))
