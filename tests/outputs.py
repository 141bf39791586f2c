"""The outputs of a run folder, normalised so that two runs of the same work compare equal.

Files as ``tests/golden.py`` normalises them (images by digest, JSON without timing fields,
TSV without timing columns), except the .rrd recording, which is compared row by row: every
logged row (entity path, timeline values, components) as a sorted multiset, without the
recording's start time and the log clocks (chunk batching differs from run to run).
"""
from __future__ import annotations

from pathlib import Path

from golden import TIMING, _normalise


def recording_rows(path: Path) -> list[str]:
    from rerun.chunk import RrdReader

    rows = []
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if not n.startswith("rerun.") and n not in ("log_time", "log_tick")
                 and not TIMING.search(n.split(":")[-1])]
        columns = {n: batch.column(n).to_pylist() for n in names}
        for i in range(batch.num_rows):
            rows.append(repr((str(chunk.entity_path), [(n, columns[n][i]) for n in sorted(names) if columns[n][i] is not None])))
    return sorted(rows)


def outputs(folder: Path, skip: tuple[str, ...] = ()) -> dict[str, object]:
    """``{relative path: normalised content}`` of every file under ``folder`` but those under ``skip``."""
    folder = Path(folder)
    out: dict[str, object] = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = path.relative_to(folder).as_posix()
        if any(rel == s or rel.startswith(s.rstrip("/") + "/") for s in skip):
            continue
        out[rel] = recording_rows(path) if path.suffix == ".rrd" else _normalise(path, folder)
    return out


def assert_same_outputs(got: Path, want: Path, skip: tuple[str, ...] = ()) -> None:
    a, b = outputs(got, skip), outputs(want, skip)
    assert sorted(a) == sorted(b), (sorted(set(a) ^ set(b)))
    differ = [rel for rel in b if a[rel] != b[rel]]
    assert not differ, f"outputs differ from the uninterrupted run: {differ[:5]}"
