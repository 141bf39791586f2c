"""Markdown tables of the reports (evaluate, benchmark, sweep-bow)."""
from __future__ import annotations

import math
from typing import Iterable, Sequence

MISSING = "–"


def percent(v: float | None) -> str:
    """A fraction as a percentage with one decimal; ``MISSING`` for None or NaN."""
    return MISSING if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{100 * v:.1f}"


def table(head: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A markdown table: the header row, the rule, one line per row (no trailing newline)."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)
