"""``results.paper.md`` and ``paper.json`` of ``groundret paper``: the project's numbers beside
the paper's (Radhakrishnan et al., Table 3 and Section 5), and what the run cut from its scale."""
from __future__ import annotations

import json
import os
import shlex
import time
from pathlib import Path
from typing import Any

from groundret.io import atomic_write_json, atomic_write_text
from groundret.markdown import MISSING, percent, table
from groundret.metrics import THRESHOLDS
from groundret.localization.summary import whole_map_queries
from groundret.retrieval.map_rerank import SUFFIX as MAP_SUFFIX

# The paper's figures (Micro-GPS, k = 100): only those it states are given, the rest is MISSING.
PAPER_RETRIEVAL = {"dml": {"0": 0.557, "failures": 18}, "bow": {"0": 0.227, "failures": 201}}
PAPER_LOCALIZATION_MS = {"all": (286.47, "against all 2,014 references"), "dml": (15.25, "against the top 100")}
PAPER_SCALE = {"textures": 6, "references": (2014, 4043), "resolution": (640, 480), "k": 100}
LABELS = {"bow": "BoW (tuned per texture)",
          "bow-geo": "improved BoW (soft assignment + angle vote, tuned)", "random": "random"}


def _read(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _label(name: str, compact: Any = (), given: dict | None = None) -> str:
    """A method's row label; ``compact``: the retrievals that searched their model's compact form;
    ``given``: retrieval name -> model file, of the models trained elsewhere (``--models``)."""
    if name.endswith(MAP_SUFFIX):
        return f"{_label(name[: -len(MAP_SUFFIX)], compact, given)}, re-ranked on the map"
    if not name.startswith("dml"):
        return LABELS.get(name, name)
    if given and name in given:
        return f"DML ({name[4:]}: `{Path(given[name]).name}`, not trained here)"
    family = "NetVLAD over SIFT" if name == "dml" else name[4:]
    return f"DML ({family}, trained here{', compact' if name in compact else ''})"


def _compact_note(forms: dict) -> list[str]:
    """Markdown lines that say which retrievals searched a compact form, and which one."""
    if not forms:
        return []
    said = [f"`{name}` searched the output of `groundret project {c['model']} DATA --dims {c['dims']} --pq {c['pq']} "
            f"--power {c['power']:g}` (its `project-` stage; `{Path(c['model']).stem}_compact.pt` beside the model), "
            f"not the full embedding" for name, c in forms.items()]
    return ["Compact rows: " + "; ".join(said) + ". The shipped default of `groundret retrieve` is of this kind "
            "(`groundret project`).", ""]


def _given_note(given: dict) -> list[str]:
    """Markdown lines that name the models this run did not train (``--models``) and their cards."""
    if not given:
        return []
    said = [f"`{name}` is `{path}` (its card: `{Path(path).with_suffix('.json').name}` beside it)" for name, path in given.items()]
    return ["Models trained elsewhere, retrieved with as they are: " + "; ".join(said) + ".", ""]


def cuts(conf: dict, k: int, textures: list) -> list[str]:
    """What this run left out of the paper's scale, in words (empty: nothing)."""
    out = []
    if len(textures) < PAPER_SCALE["textures"]:
        out.append(f"{len(textures)} of the paper's {PAPER_SCALE['textures']} textures ({', '.join(t.name for t in textures)})")
    refs = [len(t.database) for t in textures]
    lo, hi = PAPER_SCALE["references"]
    if refs and min(refs) < lo:
        got = f"{min(refs):,}" if min(refs) == max(refs) else f"{min(refs):,}-{max(refs):,}"
        out.append(f"{got} references per texture (the paper: {lo:,}-{hi:,})")
    w, h = textures[0].image_size if textures else (0, 0)
    if textures and w * h < PAPER_SCALE["resolution"][0] * PAPER_SCALE["resolution"][1]:
        out.append(f"images of {w}x{h} (the microgps preset: 640x480)")
    if k != PAPER_SCALE["k"]:
        out.append(f"k = {k} (the paper: 100)")
    if conf.get("loc_queries"):
        out.append(f"localization of the first {conf['loc_queries']} queries of each sequence only")
    if conf.get("family_steps"):
        out.append(f"training for {conf['family_steps']} steps per family")
    elif conf.get("families"):
        budgets = ", ".join(f"{f} {m:g}" for f, m in (conf.get("family_budgets") or {}).items())
        out.append(f"training for at most these minutes per family, all textures together: {budgets} "
                   f"(the paper trains for epochs on a GPU)")
    return out


def _retrieval_rows(reports: dict[str, dict], k: int, compact: Any = (), given: dict | None = None) -> list[list[str]]:
    """One row per retrieval, each paper figure after the row it compares with: the paper's DML
    after the first of this run's DML retrievals (not re-ranked), its BoW after the plain BoW's."""
    first_dml = next((n for n in reports if n.startswith("dml") and not n.endswith(MAP_SUFFIX)), None)
    rows = []
    for name, rep in reports.items():
        m = rep["mean"]
        rows.append([_label(name, compact, given)] + [percent(m["recall"].get(str(x))) for x in THRESHOLDS] + [str(m["failures"])])
        which = "dml" if name == first_dml else name if name != "dml" else None
        paper = PAPER_RETRIEVAL.get(which) if which else None
        if paper is not None:
            rows.append([f"*paper, Micro-GPS, k = 100: {which.upper()}*"] + [percent(paper.get(str(x))) if str(x) in paper else MISSING for x in THRESHOLDS]
                        + [str(paper["failures"])])
    return rows


def _texture_rows(reports: dict[str, dict]) -> list[list[str]]:
    rows = []
    names = sorted({t for rep in reports.values() for t in rep["textures"]})
    for tex in names:
        for name, rep in reports.items():
            t = rep["textures"].get(tex)
            if t is None:
                continue
            rows.append([tex, name] + [percent(t["recall"].get(str(x))) for x in THRESHOLDS] + [str(t["failures"]), str(t["queries"])])
    return rows


def _loc_rows(loc: dict[str, Path], k: int, n_refs: str, compact: Any = (), given: dict | None = None) -> tuple[list[list[str]], dict]:
    rows, summary = [], {}
    for mode, folder in loc.items():
        rep = _read(folder / "localization.json")
        if rep is None:
            continue
        mean = rep["mean"]
        queries = sum(int(t.get("queries", 0)) for t in rep["textures"].values())
        fallbacks = whole_map_queries(rep)
        summary[mode] = {"success_rate": mean["success_rate"], "matching_ms_mean": mean["time_ms"]["matching"],
                         "matching_ms_median": mean["time_ms_median"]["matching"], "total_ms_mean": mean["time_ms"]["total"],
                         "queries": queries, "whole_map_queries": fallbacks}
        paper = PAPER_LOCALIZATION_MS.get("dml" if mode.startswith("dml") else mode)  # the paper's DML: any of ours
        candidates = f"all ({n_refs})" if mode == "all" else f"{_label(mode, compact, given)}: top {k}"
        rows.append([candidates, percent(mean["success_rate"]), f"{mean['time_ms']['matching']:.1f}",
                     f"{mean['time_ms_median']['matching']:.1f}", f"{mean['time_ms']['total']:.1f}", str(queries),
                     MISSING if fallbacks is None else str(fallbacks), f"{paper[0]} ({paper[1]})" if paper else MISSING])
    return rows, summary


def write_results(out: Path, data: Path, conf: dict, k: int, textures: list, files: dict[str, Path],
                  loc: dict[str, Path], runner: Any, memory: dict) -> Path:
    """Write ``out``/results.paper.md and ``out``/paper.json; returns the markdown path."""
    reports = {name: rep for name in files if (rep := _read(out / "retrieval" / name / "report.json")) is not None}
    refs = [len(t.database) for t in textures]
    n_refs = (f"{min(refs):,}" if min(refs) == max(refs) else f"{min(refs):,}-{max(refs):,}") + " references" if refs else "?"
    forms = conf.get("compact_forms") or {}
    given = conf.get("given_models") or {}
    loc_rows, loc_summary = _loc_rows(loc, k, n_refs, forms, given)
    wall_s = float(sum(runner.times.values()))
    peak_mb = max(memory.values()) if memory else None
    cut = cuts(conf, k, textures)
    command = "groundret paper " + " ".join(shlex.quote(str(a)) for a in conf.get("argv") or [str(data), "--out", str(out)])
    thr = [f"R_{x}@{k}" for x in THRESHOLDS]
    lines = ["# The paper's table at the project's scale", "",
             f"Made by `{command}` (resumable: a rerun reuses every finished stage).", "",
             f"Data: `{data}`, {len(textures)} texture(s), {n_refs} per texture, images "
             f"{'x'.join(map(str, textures[0].image_size)) if textures else '?'}; k = {k}.", ""]
    lines += ["**Cut from the paper's scale:** " + "; ".join(cut) + "." if cut else "Nothing was cut from the paper's scale.", ""]
    lines += ["## Retrieval (as the paper's Table 3), mean over textures", "",
              table(["method"] + thr + ["failures"], _retrieval_rows(reports, k, forms, given)), "", *_compact_note(forms), *_given_note(given),
              f"The rows in italics are the paper's Micro-GPS figures at k = 100 (R_0@100 and failures only; the other "
              f"thresholds are not quoted here: {MISSING}). They are not measured on the same floors.", "",
              "Per texture:", "", table(["texture", "method"] + thr + ["failures", "queries"], _texture_rows(reports)), "",
              "Plots (`evaluation/`): R_0@k over k (the paper's Fig. 5) and correct against available below / at least "
              "40 % overlap (Fig. 6):", "", "![R_0@k over k](evaluation/recall_at_k.png)", "",
              "![correct vs available](evaluation/below_above_40.png)", ""]
    if loc_rows:
        lines += ["## Localization", "", table(["candidates", "success", "matching mean (ms)", "matching median (ms)",
                                                 "total mean (ms)", "queries", "to the whole map",
                                                 "paper: matching (ms)"], loc_rows),
                  "", "*To the whole map*: a top k's queries with no pose among their candidates (and the rings of "
                      "references around them), then tried against every reference (`--whole-map-fallback`, the default); "
                      "their time is in the means.", ""]
    stage_rows = [[name, f"{seconds:.1f}", "reused" if name in runner.reused else "ran",
                   f"{memory[name]:.0f}" if name in memory else MISSING] for name, seconds in runner.times.items()]
    lines += ["## Cost", "",
              f"Wall time (sum of the recorded stage times, over every invocation): {wall_s / 60:.1f} min. "
              f"Peak memory (largest resident size of the process after any stage): "
              f"{f'{peak_mb / 1024:.2f} GB' if peak_mb is not None else MISSING}.", "",
              table(["stage", "seconds", "this invocation", "peak RSS after it (MB)"], stage_rows), "",
              f"Machine: {os.cpu_count()} CPU cores shared with other work; load average when this report was "
              f"written: {', '.join(f'{v:.1f}' for v in os.getloadavg())} (1, 5, 15 min). Times are wall-clock.", ""]
    md = out / "results.paper.md"
    atomic_write_text(md, "\n".join(lines))
    atomic_write_json(out / "paper.json", {
        "command": command, "k": k, "textures": [t.name for t in textures], "references": refs,
        "image_size": list(textures[0].image_size) if textures else None, "cut": cut,
        "retrieval": {n: {"recall": r["mean"]["recall"], "failures": r["mean"]["failures"]} for n, r in reports.items()},
        "localization": loc_summary,
        "compact": {n: {o: str(v) for o, v in c.items()} for n, c in forms.items()},
        "given_models": {n: str(p) for n, p in given.items()}, "paper": {"retrieval": PAPER_RETRIEVAL,
                                               "localization_matching_ms": {m: v[0] for m, v in PAPER_LOCALIZATION_MS.items()}},
        "wall_s": wall_s, "peak_rss_mb": peak_mb, "stages": runner.times, "written": time.strftime("%Y-%m-%d %H:%M:%S")})
    return md
