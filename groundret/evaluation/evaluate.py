"""Stage: score RETRIEVALS.tsv files -> report.json, report.md and plots (SPEC sections 2 and 4).

One file: ``OUT/report.json`` (exactly the SPEC's keys), ``OUT/report.md`` and the plots.
Several files: ``OUT/<label>/report.json`` and ``report.md`` per method, plus
``OUT/comparison.json``, a comparison ``OUT/report.md`` (the paper's Table 3) and the plots
with one line or bar per method. Labels are the method names of the sidecars, made unique
with the file names where two files share a method.

Plots: ``recall_at_k.png`` (R_0@k over k, one panel per texture and one for the mean, one
line per method), ``recall_at_k_<x>.png`` for the other thresholds, and
``below_above_40.png`` (correct vs available retrievals below / at least 40 % overlap, the
paper's Figures 5 and 6).
"""
from __future__ import annotations

import argparse
import io
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from groundret.data.dataset import Dataset, Texture, load_dataset
from groundret.errors import InputError
from groundret.io import atomic_write_bytes, atomic_write_json, atomic_write_text
from groundret.markdown import percent, table
from groundret.metrics import THRESHOLDS, mean_scores, recall_curve, score_texture
from groundret.formats import Retrievals, check_against_dataset, read_retrievals

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix


@dataclass
class MethodReport:
    """The evaluation of one RETRIEVALS file.

    Attributes:
        label: unique display name; report: the SPEC report.json object;
        curves: {texture or "mean": {x: (k,) R_x@k' for k' = 1..k}}; source: the file.
    """

    label: str
    report: dict
    curves: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    source: Path | None = None
    meta: dict = field(default_factory=dict)


def _warn(message: str) -> None:
    print(f"groundret: warning: {message}", file=sys.stderr)


class OverlapCache:
    """Ground-truth overlaps per (texture, sequence), computed once per run."""

    def __init__(self) -> None:
        self._store: dict[tuple[str, str], object] = {}

    def get(self, texture: Texture, sequence: str) -> csr_matrix:
        from groundret.geometry.overlap import overlap_matrix

        key = (texture.name, sequence)
        if key not in self._store:
            seq = texture.sequences[sequence]
            self._store[key] = overlap_matrix(seq.poses, texture.database.poses, texture.image_size)
        return self._store[key]


def texture_indices(retrievals: Retrievals, texture: Texture, sequences: list[str], k: int) -> tuple[np.ndarray, int]:
    """(Q, k) reference indices (-1 padded) of every query of ``sequences`` in file order of the
    sequence lists, and the number of listed queries missing from the file."""
    lookup = {p: i for i, p in enumerate(texture.database.paths)}
    rows, missing = [], 0
    for name in sequences:
        block = retrievals.blocks.get((texture.name, name), {})
        for query in texture.sequences[name].paths:
            row = np.full(k, -1, np.int64)
            result = block.get(query)
            if result is None:
                missing += 1
            else:
                refs = [lookup[r] for r in result.references[:k]]
                row[: len(refs)] = refs
            rows.append(row)
    return (np.stack(rows) if rows else np.zeros((0, k), np.int64)), missing


def evaluate_retrievals(retrievals: Retrievals, dataset: Dataset, k: int | None = None,
                        overlaps: OverlapCache | None = None, curves: bool = True) -> tuple[dict, dict]:
    """Score one parsed RETRIEVALS file (already checked against ``dataset``).

    Returns:
        (report, curves): the SPEC report.json object and {texture|"mean": {x: (k,) array}}.
    """
    overlaps = overlaps or OverlapCache()
    k = int(k or retrievals.k)
    if k <= 0:
        raise InputError(retrievals.path, "has no retrieved references (k = 0)")
    per_texture: dict[str, dict] = {}
    per_curves: dict[str, dict[int, np.ndarray]] = {}
    for tname in retrievals.textures():
        texture = dataset.textures[tname]
        names = retrievals.sequences(tname)
        scorable = [n for n in names if texture.sequences[n].has_poses]
        for n in names:
            if n not in scorable:
                _warn(f"{tname}/{n} has no pose file ({n}.txt); its retrievals are not scored")
        if not scorable:
            continue
        indices, missing = texture_indices(retrievals, texture, scorable, k)
        if missing:
            _warn(f"{retrievals.path}: {missing} queries of {tname} ({', '.join(scorable)}) have no retrievals; they count as misses")
        from scipy import sparse

        truth = sparse.vstack([overlaps.get(texture, n) for n in scorable]).tocsr()
        per_texture[tname] = score_texture(truth, indices, k)
        if curves:
            per_curves[tname] = recall_curve(truth, indices, np.arange(1, k + 1))
    if not per_texture:
        raise InputError(retrievals.path, "nothing to score: no retrieved sequence has ground-truth poses")
    report = {"method": retrievals.method, "k": k, "thresholds": list(THRESHOLDS),
              "textures": per_texture, "mean": mean_scores(per_texture)}
    if curves:
        per_curves["mean"] = {x: np.nanmean(np.stack([c[x] for c in per_curves.values()]), axis=0)
                              if any(np.isfinite(c[x]).any() for c in per_curves.values()) else np.full(k, np.nan)
                              for x in THRESHOLDS}
    return report, per_curves


def unique_labels(items: list[tuple[str, Path | None]]) -> list[str]:
    """Method names, disambiguated by file stem (then by position) where they repeat."""
    names = [m for m, _ in items]
    out = []
    for i, (method, path) in enumerate(items):
        label = method
        if names.count(method) > 1:
            label = f"{method} ({path.stem})" if path is not None else f"{method} #{i + 1}"
        out.append(label)
    for i, label in enumerate(out):
        if out.count(label) > 1:
            out[i] = f"{label} #{i + 1}"
    return out


def score_files(data: Dataset, files: list[Path], k: int | None = None, curves: bool = True) -> list[MethodReport]:
    """Read, check and score every file; every input problem is raised before anything is written."""
    parsed = []
    for path in files:
        r = read_retrievals(path)
        check_against_dataset(r, data)
        parsed.append(r)
    if k is None:
        k = min(r.k for r in parsed)  # compare methods at one k
    for r in parsed:
        if r.k < k:
            _warn(f"{r.path} holds only {r.k} ranks; ranks {r.k + 1}..{k} count as misses")
    overlaps = OverlapCache()
    # A sidecar "label" (e.g. "imagenet (untrained resnet18)") names the method in tables and plots.
    labels = unique_labels([(str(r.meta.get("label") or r.method), r.path) for r in parsed])
    out = []
    for label, r in zip(labels, parsed):
        report, cv = evaluate_retrievals(r, data, k, overlaps, curves)
        out.append(MethodReport(label, report, cv, r.path, r.meta))
    return out


# ----------------------------------------------------------------------------- markdown
def texture_table(report: dict) -> str:
    """Per-texture table of one report (recall in %)."""
    k, thresholds = report["k"], report["thresholds"]
    head = ["texture", "queries"] + [f"R_{x}@{k}" for x in thresholds] + [
        "failures", "correct/available < 40 %", "correct/available >= 40 %"]
    rows = [[name, str(t["queries"])] + [percent(t["recall"][str(x)]) for x in thresholds] + [
        str(t["failures"]), f"{t['correct_below_40']} / {t['available_below_40']}",
        f"{t['correct_at_least_40']} / {t['available_at_least_40']}"] for name, t in report["textures"].items()]
    m = report["mean"]
    queries = sum(t["queries"] for t in report["textures"].values())
    rows.append(["**mean**", str(queries)] + [percent(m["recall"][str(x)]) for x in thresholds] + [
        f"{m['failures']} (total)", "", ""])
    return table(head, rows)


def comparison_table(reports: list[MethodReport]) -> str:
    """One row a method: mean R_x@k over textures and total failures (like the paper's Table 3)."""
    if not reports:
        return ""
    k = reports[0].report["k"]
    thresholds = reports[0].report["thresholds"]
    queries = sum(t["queries"] for t in reports[0].report["textures"].values())
    head = ["method"] + [f"R_{x}@{k}" for x in thresholds] + [f"failures (of {queries})"]
    return table(head, ([mr.label] + [percent(mr.report["mean"]["recall"][str(x)]) for x in thresholds]
                        + [str(mr.report["mean"]["failures"])] for mr in reports))


def per_texture_comparison(reports: list[MethodReport]) -> str:
    """Rows texture x method, as the paper's Table 3."""
    if not reports:
        return ""
    k = reports[0].report["k"]
    thresholds = reports[0].report["thresholds"]
    head = ["texture", "method"] + [f"R_{x}@{k}" for x in thresholds] + ["failures"]
    textures = list(dict.fromkeys(t for mr in reports for t in mr.report["textures"]))
    rows = ([tname, mr.label] + [percent(t["recall"][str(x)]) for x in thresholds] + [str(t["failures"])]
            for tname in textures for mr in reports if (t := mr.report["textures"].get(tname)) is not None)
    return table(head, rows)


DEFINITIONS = (
    "R_x@k = sum_q |top_k(q) ∩ G_x(q)| / sum_q min(k, |G_x(q)|), G_0 = overlap > 0, G_x = overlap >= x % "
    "(SPEC section 2), in %; textures averaged plainly. A failure is a query whose top k holds no "
    "overlapping reference; the mean row gives the total. \"available\" = sum_q min(k, number of "
    "references in that overlap band)."
)


def method_markdown(mr: MethodReport, plots: list[str]) -> str:
    r = mr.report
    parts = [f"# Retrieval evaluation: {mr.label}", "",
             f"k = {r['k']}; source: `{mr.source}`" if mr.source else f"k = {r['k']}", "",
             texture_table(r), "", DEFINITIONS, ""]
    parts += [f"![{p}]({p})" for p in plots]
    return "\n".join(parts) + "\n"


def comparison_markdown(reports: list[MethodReport], plots: list[str], title: str = "Retrieval comparison") -> str:
    k = reports[0].report["k"]
    parts = [f"# {title}", "", f"k = {k}", "", comparison_table(reports), "", "## Per texture", "",
             per_texture_comparison(reports), "", DEFINITIONS, ""]
    for mr in reports:
        parts += [f"## {mr.label}", "", texture_table(mr.report), ""]
    parts += [f"![{p}]({p})" for p in plots]
    return "\n".join(parts) + "\n"


# ----------------------------------------------------------------------------- plots
def _save(fig, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return atomic_write_bytes(path, buf.getvalue())


def plot_recall_at_k(reports: list[MethodReport], x: int, path: Path) -> Path:
    """R_x@k over k: one panel per texture plus the mean, one line per method."""
    from matplotlib.figure import Figure

    panels = list(dict.fromkeys(t for mr in reports for t in mr.curves if t != "mean")) + ["mean"]
    cols = min(4, len(panels))
    rows = (len(panels) + cols - 1) // cols
    ncol, legend_rows = _legend_columns([mr.label for mr in reports], 3.4 * cols)
    # the legend's extra rows make the figure taller rather than the panels smaller
    fig = Figure(figsize=(3.4 * cols, 2.8 * rows + 0.2 * max(0, legend_rows - 1)))
    axes = fig.subplots(rows, cols, squeeze=False, sharey=True)
    colors = _colors(len(reports))
    for i, name in enumerate(panels):
        ax = axes[i // cols][i % cols]
        for mr, color in zip(reports, colors):
            curve = mr.curves.get(name, {}).get(x)
            if curve is None:
                continue
            ax.plot(np.arange(1, len(curve) + 1), 100 * curve, color=color, label=mr.label, lw=1.6,
                    marker="o" if len(curve) <= 30 else None, ms=3)
        ax.set_title(name, fontsize=10, fontweight="bold" if name == "mean" else None)
        ax.set_ylim(0, 104)  # a line at 100 % stays visible above the frame
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.grid(alpha=0.3)
        if i % cols == 0:
            ax.set_ylabel(f"R_{x}@k (%)")
        if i // cols == rows - 1 or i + cols >= len(panels):
            ax.set_xlabel("k")
    for j in range(len(panels), rows * cols):
        axes[j // cols][j % cols].set_visible(False)
    handles, labels = axes[0][0].get_legend_handles_labels()
    top = 1.0 - (0.42 + 0.2 * legend_rows) / fig.get_figheight()  # room for the title and the legend
    fig.suptitle(f"R_{x}@k: share of the references with overlap {'> 0' if x == 0 else f'>= {x} %'} retrieved in the top k",
                 y=0.995, fontsize=11)
    fig.legend(handles, labels, loc="upper center", ncol=ncol, bbox_to_anchor=(0.5, 1.0 - 0.26 / fig.get_figheight()),
               frameon=False)
    fig.tight_layout(rect=(0, 0, 1, top))
    return _save(fig, path)


def plot_below_above(reports: list[MethodReport], path: Path) -> Path:
    """Correct vs available retrievals below / at least 40 % overlap per texture (Figures 5/6)."""
    from matplotlib.figure import Figure

    textures = list(dict.fromkeys(t for mr in reports for t in mr.report["textures"]))
    width_in = max(6.0, 1.3 * len(textures) * (1 + 0.25 * len(reports)))
    ncol, legend_rows = _legend_columns(["available"] + [mr.label for mr in reports], width_in, fontsize=9)
    fig = Figure(figsize=(width_in, 5.6 + 0.2 * legend_rows))
    axes = fig.subplots(2, 1, sharex=True)
    colors = _colors(len(reports))
    n = len(reports) + 1
    width = 0.8 / n
    xs = np.arange(len(textures))
    for ax, band, title in ((axes[0], "below_40", "overlap below 40 %"), (axes[1], "at_least_40", "overlap at least 40 %")):
        avail = [max((mr.report["textures"].get(t, {}).get(f"available_{band}", 0) for mr in reports), default=0) for t in textures]
        ax.bar(xs - 0.4 + width / 2, avail, width, color="0.8", edgecolor="0.5", label="available")
        for j, (mr, color) in enumerate(zip(reports, colors), start=1):
            vals = [mr.report["textures"].get(t, {}).get(f"correct_{band}", 0) for t in textures]
            ax.bar(xs - 0.4 + width / 2 + j * width, vals, width, color=color, label=mr.label)
        ax.set_title(f"correct retrievals with {title} (top {reports[0].report['k']})", fontsize=10)
        ax.set_ylabel("query-reference pairs")
        ax.grid(axis="y", alpha=0.3)
    axes[1].set_xticks(xs, textures, rotation=20)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=ncol, fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1.0 - (0.12 + 0.2 * legend_rows) / fig.get_figheight()))
    return _save(fig, path)


def _legend_columns(labels: list[str], fig_width_in: float, fontsize: float = 10) -> tuple[int, int]:
    """(columns, rows) of a figure legend whose entries fit the figure's width: each entry is
    its marker (~0.5 in) and its text at ~0.55 em a character."""
    if not labels:
        return 1, 0
    entry = 0.5 + 0.55 * fontsize / 72 * max(len(label) for label in labels)
    ncol = max(1, min(len(labels), 6, int(0.95 * fig_width_in // entry)))
    return ncol, -(-len(labels) // ncol)


def _colors(n: int) -> list:
    palette = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#7f7f7f", "#bcbd22"]
    return [palette[i % len(palette)] for i in range(n)]


def write_plots(reports: list[MethodReport], out_dir: Path) -> list[str]:
    """Write every plot into ``out_dir``; returns their file names (R_0 first)."""
    names = []
    if any(mr.curves for mr in reports):
        for x in THRESHOLDS:
            name = "recall_at_k.png" if x == 0 else f"recall_at_k_{x}.png"
            plot_recall_at_k(reports, x, out_dir / name)
            names.append(name)
    plot_below_above(reports, out_dir / "below_above_40.png")
    names.append("below_above_40.png")
    return names


# ----------------------------------------------------------------------------- stage
def main(conf: dict, data: Path, out_dir: Path, retrievals: list[Path]) -> Path:
    """Evaluate ``retrievals`` against ``data`` and write the reports into ``out_dir``.

    conf keys: ``k`` (int or None: the files' k, the smallest where several), ``plots`` (bool).
    Returns ``out_dir``.
    """
    if not retrievals:
        raise InputError(None, "no RETRIEVALS.tsv given")
    k = conf.get("k")
    if k is not None and int(k) <= 0:
        raise InputError(None, f"--k must be a positive integer, got {k}")
    dataset = load_dataset(data)
    reports = score_files(dataset, [Path(p) for p in retrievals], k, curves=conf.get("plots", True))
    out_dir = Path(out_dir)
    plots = write_plots(reports, out_dir) if conf.get("plots", True) else []
    if len(reports) == 1:
        mr = reports[0]
        atomic_write_json(out_dir / "report.json", mr.report)
        atomic_write_text(out_dir / "report.md", method_markdown(mr, plots))
        return out_dir
    for mr in reports:
        sub = out_dir / _safe_name(mr.label)
        atomic_write_json(sub / "report.json", mr.report)
        atomic_write_text(sub / "report.md", method_markdown(mr, []))
    atomic_write_json(out_dir / "comparison.json", {
        "k": reports[0].report["k"], "methods": [mr.label for mr in reports],
        "files": {mr.label: str(mr.source) for mr in reports},
        "reports": {mr.label: mr.report for mr in reports}})
    atomic_write_text(out_dir / "report.md", comparison_markdown(reports, plots))
    return out_dir


def _safe_name(label: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_") or "method"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout) with ground-truth poses")
    parser.add_argument("retrievals", type=Path, nargs="+", metavar="RETRIEVALS.tsv",
                        help="one or more retrieval files; several give a comparison table")
    parser.add_argument("--out", type=Path, required=True, help="output folder: report.json (one file) or "
                        "<method>/report.json + comparison.json (several), report.md, PNG plots")
    parser.add_argument("--k", type=int, default=None, help="evaluate the first k ranks (default: the files' k, the smallest where several)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def run(args: argparse.Namespace) -> int:
    out = main({"k": args.k, "plots": not args.no_plots}, args.data, args.out, args.retrievals)
    print(out / "report.md")
    return 0
