"""The localization.json summary: success and errors per texture and per query sequence, and
stage times with the warm-up apart.

The first query of each texture pays for one-time work (OpenCV and torch kernels, caches,
page faults): its times are reported on their own (``time_ms_warmup``) and left out of the
means (``time_ms``) and medians (``time_ms_median``) of every step.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from groundret.formats import LOCALIZE_STEPS


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


@dataclass
class TextureTally:
    """What the queries of one texture gave, query by query (in processing order)."""

    index_build_ms: float | None = None
    queries: int = 0
    scored: int = 0
    localized: int = 0
    successes: int = 0
    translation_mm: list[float] = field(default_factory=list)
    rotation_deg: list[float] = field(default_factory=list)
    times: list[dict[str, float]] = field(default_factory=list)
    failures: dict[str, int] = field(default_factory=dict)
    candidates: list[int] = field(default_factory=list)
    sequences: dict[str, dict[str, Any]] = field(default_factory=dict)
    whole_map_queries: int = 0                 # a top k's queries that fell back to the whole map
    deeper_queries: int = 0                    # a top k's queries tried against the retrieval's deeper ranking
    deeper_localized: int = 0                  # ... and localized there
    whole_map_index_build_ms: float | None = None  # that fallback's index, built on first need

    def add(self, sequence: str, condition: str | None, success: bool, localized: bool, scored: bool,
            errors: tuple[float, float] | None, reason: str, candidates: int, times: dict[str, float],
            whole_map: bool = False, deeper: bool = False) -> None:
        self.queries += 1
        self.whole_map_queries += whole_map
        self.deeper_queries += deeper
        self.deeper_localized += deeper and localized and not whole_map
        self.scored += scored
        self.localized += localized
        self.successes += success
        if errors is not None:
            self.translation_mm.append(errors[0])
            self.rotation_deg.append(errors[1])
        if reason:
            kind = reason.split(" (")[0]  # the reason without its numbers
            self.failures[kind] = self.failures.get(kind, 0) + 1
        self.candidates.append(candidates)
        self.times.append(times)
        seq = self.sequences.setdefault(sequence, {"condition": condition, "queries": 0, "successes": 0})
        seq["queries"] += 1
        seq["successes"] += success

    def report(self, mode: str) -> dict[str, Any]:
        n = self.queries
        timed = self.times[1:]  # warm-up excluded
        steps = {s: [t[s] for t in timed] for s in LOCALIZE_STEPS}
        return {
            "queries": n,
            "success_rate": self.successes / n if n else None,
            "median_translation_mm": _median(self.translation_mm),
            "median_rotation_deg": _median(self.rotation_deg),
            "time_ms": {s: float(np.mean(v)) if v else None for s, v in steps.items()},
            "time_ms_median": {s: _median(v) for s, v in steps.items()},
            "time_ms_warmup": dict(self.times[0]) if self.times else None,
            "scored": self.scored,
            "localized": self.localized,
            "successes": self.successes,
            "wrong_poses": self.failures.get("pose disagrees with the truth", 0),
            "failures": self.failures,
            "candidates_mean": float(np.mean(self.candidates)) if self.candidates else 0.0,
            "index_build_ms": self.index_build_ms if mode == "all" else None,
            **({"whole_map_queries": self.whole_map_queries, "whole_map_index_build_ms": self.whole_map_index_build_ms,
                "deeper_queries": self.deeper_queries, "deeper_localized": self.deeper_localized}
               if mode != "all" else {}),
            "sequences": {name: {**s, "success_rate": s["successes"] / s["queries"] if s["queries"] else None}
                          for name, s in self.sequences.items()},
        }


def top_k_count(report: dict[str, Any], key: str) -> int | None:
    """A top k's per-texture count ``key`` (``whole_map_queries``, ``deeper_queries``, ...)
    summed over a localization.json's textures; None against all references, or for a file
    written before the count."""
    counts = [t.get(key) for t in report["textures"].values()]
    return None if report.get("mode") == "all" or not counts or None in counts else int(sum(counts))


def whole_map_queries(report: dict[str, Any]) -> int | None:
    """A top k's queries that fell back to the whole map (``top_k_count``)."""
    return top_k_count(report, "whole_map_queries")


def mean_report(textures: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The SPEC "mean" entry: plain average of the per-texture success rates and step times."""
    reports = list(textures.values())
    rates = [t["success_rate"] for t in reports if t["success_rate"] is not None]

    def mean_of(key: str, step: str) -> float | None:
        vals = [t[key][step] for t in reports if t[key][step] is not None]
        return float(np.mean(vals)) if vals else None

    return {"success_rate": float(np.mean(rates)) if rates else None,
            "time_ms": {s: mean_of("time_ms", s) for s in LOCALIZE_STEPS},
            "time_ms_median": {s: mean_of("time_ms_median", s) for s in LOCALIZE_STEPS}}
