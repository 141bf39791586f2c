"""Local features for localization: SIFT, the learned descriptor and both (``--feature``), per condition.

Each floor set is copied by ``groundret stress`` (its own evaluation sequences, plus its
``test`` frames under a strong motion blur and a dim light), the shipped DML retrieves each
query's top k, and ``groundret localize --retrievals`` runs once per feature type on every
sequence. Rows: success per condition, the median translation error of the poses found (as
``localization.json`` reports it) and of the successes on the queries that SIFT localizes too
(the same queries on both sides), and the
per-query time of features and of matching (median and mean, the first query of a texture
apart, as ``localization.json`` reports them; and matching's on the normal queries alone,
from ``details.tsv``), all on the same back end (matcher ``bf``).

Quick (``make bench``): the demo preset's concrete. ``--full features``: the six demo floors
(k = 11), the check photos and the held-out ground photos (k = 5); on the ground photos, which
the shipped model never saw, also the learned feature of a model adapted to them from their
maps alone (``groundret train DATA --from-map --minutes 3``: no query read), alone and after SIFT.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

from .common import Row, bench_dataset

SECTION = "features"
FEATURES = ("sift", "learned", "sift+learned")
ADAPTED = " (from-map)"  # the name suffix of a run with the adapted model
ADAPT_MINUTES = 3.0
FAMILIES = "carpet,coarse_asphalt,concrete,fine_asphalt,tiles,wood"


def photo_set(name: str) -> Path:
    """``groundret photos --set NAME``, built once under the cache."""
    from groundret.cache import cache_root
    from groundret.data import photos

    out = cache_root() / "bench-data" / f"photos-{name}"
    if not (out / "photos.json").is_file():
        photos.main(photos.PhotoSetConf(), None, out, name)
    return out


def stressed(data: Path) -> Path:
    """``groundret stress DATA``, built once next to it."""
    from groundret.data import stress

    out = data.with_name(data.name + "-stress")
    if not (out / "stress.json").is_file():
        stress.main(stress.StressConf(), data, out)
    return out


def adapted_model(data: Path, out: Path, minutes: float) -> Path:
    """``groundret train DATA --from-map --minutes M`` from the shipped model, as a user runs it."""
    import subprocess
    import sys

    subprocess.run([sys.executable, "-m", "groundret", "train", str(data), "--from-map", "--minutes", f"{minutes:g}",
                    "--threads", "2", "--out", str(out), "--card", str(out.with_suffix(".json"))],
                   check=True, stdout=subprocess.DEVNULL)
    return out


def feature_rows(label: str, data: Path, k: int, work: Path, adapt_minutes: float = 0.0) -> list[Row]:
    """Each feature type's rows (``FEATURES``); with ``adapt_minutes``, also the learned ones
    with a model adapted from the map for that long (named with ``ADAPTED``)."""
    import json
    import statistics

    from groundret.formats import read_details, read_poses
    from groundret.localization import localize
    from groundret.retrieval import retrieve

    retrievals = retrieve.main({"method": "dml", "k": k}, data, work / "dml.tsv")
    rows: list[Row] = []
    sift_successes: set = set()
    runs = [(f, {"feature": f}) for f in FEATURES]  # SIFT first
    if adapt_minutes:
        model = adapted_model(data, work / "adapted.pt", adapt_minutes)
        runs += [(f + ADAPTED, {"feature": f, "feature_model": str(model)}) for f in FEATURES if f != "sift"]
    for feature, conf in runs:
        out = localize.main({"mode": "retrievals", "k": k, **conf}, data, work / feature.replace(" ", "_"), [retrievals])
        poses = read_poses(out / "poses.tsv")
        if feature == "sift":
            sift_successes = {key for key, r in poses.items() if r.success}
        rep = json.loads((out / "localization.json").read_text(encoding="utf-8"))
        per_seq: dict[str, list[int]] = {}
        for tex in rep["textures"].values():
            for seq, s in tex["sequences"].items():
                got = per_seq.setdefault(seq, [0, 0])
                got[0] += int(s["successes"])
                got[1] += int(s["queries"])
        textures = list(rep["textures"].values())
        for seq, (ok, n) in per_seq.items():
            rows.append(Row(SECTION, f"{label}, DML top {k}, {feature}: success, {seq}", 100.0 * ok / n, "%",
                            f"{ok} of {n}", {"set": label, "feature": feature, "sequence": seq, "k": k,
                                             "successes": ok, "queries": n}))
        errors = [t["median_translation_mm"] for t in textures if t.get("median_translation_mm") is not None]
        rows.append(Row(SECTION, f"{label}, DML top {k}, {feature}: median translation error of the poses found "
                                 "(mean over floors)", sum(errors) / max(len(errors), 1), "mm", "",
                        {"set": label, "feature": feature, "k": k}))
        both: dict[str, list[float]] = {}  # texture -> errors of the queries SIFT localizes too
        for key, r in poses.items():
            if r.success and key in sift_successes:
                both.setdefault(key[0], []).append(r.translation_error_mm)
        medians = [statistics.median(e) for e in both.values()]
        rows.append(Row(SECTION, f"{label}, DML top {k}, {feature}: median translation error of the queries SIFT "
                                 "localizes too (mean over floors)", sum(medians) / max(len(medians), 1), "mm",
                        f"{sum(map(len, both.values()))} queries", {"set": label, "feature": feature, "k": k,
                                                                      "common": True}))
        normal: dict[str, list[float]] = {}  # texture -> matching ms of its normal queries, its first query apart
        seen: set[str] = set()
        for key, d in read_details(out / "details.tsv").items():  # in the order localized
            if key[1] == "test" and key[0] in seen:
                normal.setdefault(key[0], []).append(d.times_ms["matching"])
            seen.add(key[0])
        for stat, of in (("median", statistics.median), ("mean", statistics.fmean)):
            values = [of(v) for v in normal.values()]
            rows.append(Row(SECTION, f"{label}, DML top {k}, {feature}: matching on the normal queries (test), {stat} "
                                     "(mean over floors)", sum(values) / max(len(values), 1), "ms/query", "",
                            {"set": label, "feature": feature, "k": k, "step": "matching", "stat": stat,
                             "sequence_timed": "test"}))
        for step in ("features", "matching"):
            for stat, key in (("median", "time_ms_median"), ("mean", "time_ms")):
                values = [t[key][step] for t in textures]
                rows.append(Row(SECTION, f"{label}, DML top {k}, {feature}: {step}, {stat} (mean over floors)",
                                sum(values) / len(values), "ms/query", "",
                                {"set": label, "feature": feature, "k": k, "step": step, "stat": stat}))
    return rows


def run(quick: bool = True) -> list[Row]:
    sets = [("demo concrete", bench_dataset("demo", "concrete"), 11, 0.0)] if quick else [
        ("demo floors", bench_dataset("demo", FAMILIES), 11, 0.0),
        ("check photos", photo_set("check"), 5, 0.0),
        ("ground photos (held out)", photo_set("ground"), 5, ADAPT_MINUTES)]
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (label, data, k, minutes) in enumerate(sets):
            work = Path(tmp) / str(i)
            work.mkdir()
            rows += feature_rows(label, stressed(data), k, work, minutes)
    return rows
