"""Stage: a Rerun recording (.rrd) of a dataset, its retrievals and its localization.

Entity paths, per texture ``T`` and method ``M``::

    /T/map/mosaic/L{l}/tile_R_C     reference images at their poses (JPEG), static: level 0 the whole
                                    map coarse, each finer level twice as sharp (large maps only)
    /T/coverage/layer               references covering each floor point, gaps red (PNG), static
    /T/map/references               every reference footprint: ONE batch of closed line strips, static
    /T/map/query                    (query timeline) the query footprint
    /T/map/truth                    the true pose: centre and heading arrow
    /T/map/M/candidates             top-k footprints shaded by true overlap, labelled rank/overlap/distance;
                                    AnyValues rank, overlap, distance
    /T/map/M/missed                 references with overlap > 0 that were not retrieved
    /T/map/M/estimate               the estimated pose: footprint and heading arrow
    /T/query/image                  the query image (JPEG)
    /T/M/candidates/rank_J          the J-th candidate image, with /overlap: the shared region outlined
    /T/M/metrics/{recall,failure,translation_error_mm,rotation_error_deg,top1_overlap}   scalars
    /T/M/trajectory/S/...           a sequence's true path, estimates and jumps (``groundviz.recording_inspect``)
    /T/M/matches/...                the feature matches behind a pose (``--matches``: failures by default)

The ``log_*`` functions take a ``rerun.RecordingStream`` and the data and log nothing else.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Sequence as Seq

import numpy as np

from groundret.errors import InputError
from groundret.models.local_features import extraction_threads

from groundviz.data import QueryView, TextureView, ViewData, load_view_data, region_in_image, split_paths
from groundviz.matches import MODES as MATCH_MODES, MatchCache, wants_matches
from groundviz.mosaic import Coverage, Mosaic, MosaicConf, build_coverage, level_sides, mosaic_levels
from groundviz.recording_inspect import log_matches, log_trajectory, log_trajectory_step
from groundviz.trajectory import trajectories
from groundviz.palette import (ESTIMATE_COLOR, MISSED_COLOR, QUERY_COLOR, REFERENCE_COLOR, REGION_COLOR, TRUTH_COLOR,
                               overlap_colors)

DEFAULTS = {
    "candidate_images": 4,   # candidate thumbnails logged per query and method
    "image_max_side": 320,   # px, logged query/candidate images
    "jpeg_quality": 80,
    "mosaic": asdict(MosaicConf()),
    "textures": None,
    "trajectories": True,    # each sequence's true path and estimates, animated on the query timeline
    "matches": "failures",   # queries whose matches are recomputed and logged: none, failures (of localization), all
}


# ----------------------------------------------------------------------------- helpers
def closed(quads: np.ndarray) -> np.ndarray:
    """(N, 4, 2) -> (N, 5, 2): each footprint as a closed strip."""
    quads = np.asarray(quads, dtype=np.float32).reshape(-1, 4, 2)
    return np.concatenate([quads, quads[:, :1]], axis=1)


def encode_jpeg(image: np.ndarray, max_side: int, quality: int) -> tuple[bytes, float]:
    """JPEG bytes of ``image`` shrunk to at most ``max_side`` px, and the factor applied."""
    import cv2

    f = min(1.0, max_side / max(image.shape[:2]))
    if f < 1:
        image = cv2.resize(image, (max(1, round(image.shape[1] * f)), max(1, round(image.shape[0] * f))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    assert ok
    return buf.tobytes(), f


def _pose_marks(poses: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(m, 3, 3) poses -> their closed footprints (m, 5, 2), and heading arrows: origins at the
    image centres (m, 2) and vectors to the middle of the image's +u edge (m, 2)."""
    from groundret.geometry.overlap import footprints

    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3, 3)
    centre = poses @ np.array([size[0] / 2, size[1] / 2, 1.0])
    tip = poses @ np.array([size[0], size[1] / 2, 1.0])  # the image's +u direction
    return closed(footprints(poses, size)), centre[:, :2], tip[:, :2] - centre[:, :2]


def _entity_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


# ----------------------------------------------------------------------------- static layers
def log_mosaic(rec, texture: str, levels: Seq[Mosaic], quality: int = 80) -> int:
    """Every level's tiles as JPEGs placed in map pixels, coarsest first (a finer level is drawn
    above the coarser ones); returns the number of tiles."""
    import cv2
    import rerun as rr

    n = 0
    for level, mosaic in enumerate(levels):
        for r, c, tile in mosaic.tiles():
            if not tile.any():  # no reference there
                continue
            ok, buf = cv2.imencode(".jpg", tile, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
            path = f"{texture}/map/mosaic/L{level}/tile_{r // mosaic.tile}_{c // mosaic.tile}"
            origin = mosaic.origin + np.array([c, r]) / mosaic.scale
            rec.log(path, rr.Transform3D(translation=[origin[0], origin[1], 0.0], scale=1.0 / mosaic.scale), static=True)
            rec.log(path, rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg", draw_order=-10.0 + 0.1 * level),
                    static=True)
            n += 1
    return n


def log_coverage(rec, texture: str, coverage: Coverage) -> None:
    """The coverage layer as one PNG (RGBA) in map pixels, and its statistics as text."""
    import cv2
    import rerun as rr

    rgba = coverage.colors()
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    path = f"{texture}/coverage/layer"
    rec.log(path, rr.Transform3D(translation=[*coverage.origin, 0.0], scale=1.0 / coverage.scale), static=True)
    rec.log(path, rr.EncodedImage(contents=buf.tobytes(), media_type="image/png", draw_order=-5.0), static=True)
    s = coverage.stats()
    rec.log(f"{texture}/coverage/stats", rr.TextDocument(
        f"**{texture}** coverage: mean {s['mean_coverage']:.2f} references per floor point, "
        f"max {s['max_coverage']}, gaps {100 * s['gap_fraction']:.1f}% of the map's hull (red).", media_type="text/markdown"), static=True)


def log_references(rec, texture: str, tv: TextureView) -> None:
    """All reference footprints as one batch of closed line strips (one entity: fast)."""
    import rerun as rr

    rec.log(f"{texture}/map/references", rr.LineStrips2D(closed(tv.ref_footprints), colors=REFERENCE_COLOR, radii=rr.Radius.ui_points(0.75),
                                                          draw_order=1.0), static=True)
    rec.log(f"{texture}/coverage/references", rr.LineStrips2D(closed(tv.ref_footprints), colors=(255, 255, 255, 60),
                                                               radii=rr.Radius.ui_points(0.5)), static=True)


# ----------------------------------------------------------------------------- per query
def log_query_columns(rec, tv: TextureView) -> None:
    """Every query's footprint (labelled) and true pose on the query timeline: one column send an
    entity, not one log call a query. A query without a true pose has an empty row."""
    import rerun as rr

    tex, size, n = tv.name, tv.texture.image_size, len(tv.queries)
    if n == 0:
        return
    poses = [tv.query_pose(i) for i in range(n)]
    have = [p is not None for p in poses]
    known = np.stack([p for p in poses if p is not None]) if any(have) else np.zeros((0, 3, 3))
    lengths = np.asarray(have, np.int64)
    time = [rr.TimeColumn("query", sequence=np.arange(n))]
    strips, origins, vectors = _pose_marks(known, size)
    labels = [f"query {rel}" for (_, rel), h in zip(tv.queries, have) if h]
    rec.send_columns(f"{tex}/map/query", time, [
        *rr.LineStrips2D.columns(strips=strips, labels=labels, colors=[QUERY_COLOR] * len(known),
                                 radii=np.full(len(known), rr.Radius.ui_points(2.5))).partition(lengths),
        *rr.LineStrips2D.columns(draw_order=np.full(n, 5.0))])
    rec.send_columns(f"{tex}/map/truth", time, [
        *rr.Arrows2D.columns(origins=origins, vectors=vectors, colors=[TRUTH_COLOR] * len(known), radii=np.full(len(known), rr.Radius.ui_points(1.5))).partition(lengths),
        *rr.Arrows2D.columns(draw_order=np.full(n, 6.0))])


def log_query(rec, tv: TextureView, index: int, conf: dict) -> None:
    """The query's image (method-independent; its footprint and pose are ``log_query_columns``'s)."""
    import rerun as rr

    _, rel = tv.queries[index]
    data, _ = encode_jpeg(tv.texture.load_image(rel), conf["image_max_side"], conf["jpeg_quality"])
    rec.log(f"{tv.name}/query/image", rr.EncodedImage(contents=data, media_type="image/jpeg"))


def log_candidate_columns(rec, tv: TextureView, method: str, views: dict[int, QueryView]) -> None:
    """Each query's top-k footprints shaded by true overlap (labelled rank, overlap, distance), the
    missed references and the estimated pose, on the query timeline: one column send an entity.
    ``views``: query index -> its QueryView under ``method`` (queries it did not retrieve are left out)."""
    import rerun as rr

    if not views:
        return
    tex, m, size = tv.name, _entity_name(method), tv.texture.image_size
    order = sorted(views)
    qvs = [views[i] for i in order]
    time = [rr.TimeColumn("query", sequence=order)]
    rows = len(order)

    def strips_of(refs: list[np.ndarray]) -> np.ndarray:
        return closed(tv.ref_footprints[np.concatenate(refs).astype(np.int64)])

    k = np.array([len(qv.ranked) for qv in qvs], np.int64)
    overlaps = np.concatenate([qv.overlaps for qv in qvs]) if rows else np.zeros(0)
    labels = [f"#{j + 1} o={qv.overlaps[j]:.2f} d={qv.distances[j]:.3g}" for qv in qvs for j in range(len(qv.ranked))]
    rec.send_columns(f"{tex}/map/{m}/candidates", time, [
        *rr.LineStrips2D.columns(strips=strips_of([qv.ranked for qv in qvs]), colors=overlap_colors(overlaps), labels=labels,
                                 radii=np.full(len(labels), rr.Radius.ui_points(1.5))).partition(k),
        *rr.LineStrips2D.columns(draw_order=np.full(rows, 3.0)),
        *rr.AnyValues.columns(rank=np.concatenate([np.arange(1, n + 1) for n in k]) if rows else np.zeros(0),
                              overlap=overlaps, distance=np.concatenate([qv.distances for qv in qvs])).partition(k)])
    missed = np.array([len(qv.missed) for qv in qvs], np.int64)
    missed_overlaps = np.concatenate([qv.missed_overlaps for qv in qvs])
    rec.send_columns(f"{tex}/map/{m}/missed", time, [
        *rr.LineStrips2D.columns(strips=strips_of([qv.missed for qv in qvs]), colors=[MISSED_COLOR] * int(missed.sum()),
                                 labels=[f"missed o={o:.2f}" for o in missed_overlaps],
                                 radii=np.full(int(missed.sum()), rr.Radius.ui_points(1.0))).partition(missed),
        *rr.LineStrips2D.columns(draw_order=np.full(rows, 2.0)),
        *rr.AnyValues.columns(overlap=missed_overlaps).partition(missed)])
    posed = [qv.estimated_pose for qv in qvs if qv.estimated_pose is not None]
    if not posed and all(qv.localization is None for qv in qvs):
        return  # not localized by this method
    lengths = np.array([qv.estimated_pose is not None for qv in qvs], np.int64)  # no pose found: an empty row
    est = np.stack(posed) if posed else np.zeros((0, 3, 3))
    strips, origins, vectors = _pose_marks(est, size)
    rec.send_columns(f"{tex}/map/{m}/estimate", time, [
        *rr.LineStrips2D.columns(strips=strips, colors=[ESTIMATE_COLOR] * len(est), labels=["estimate"] * len(est),
                                 radii=np.full(len(est), rr.Radius.ui_points(1.5))).partition(lengths),
        *rr.LineStrips2D.columns(draw_order=np.full(rows, 4.0)),
        *rr.Arrows2D.columns(origins=origins, vectors=vectors, colors=[ESTIMATE_COLOR] * len(est)).partition(lengths)])


def log_candidates(rec, tv: TextureView, method: str, qv: QueryView, conf: dict) -> None:
    """Thumbnails of the top few candidates, the region they share with the query outlined (their
    footprints on the map are ``log_candidate_columns``'s)."""
    import rerun as rr

    tex, m = tv.name, _entity_name(method)
    size = tv.texture.image_size
    for j in range(min(conf["candidate_images"], len(qv.ranked))):
        rel = tv.texture.database.paths[int(qv.ranked[j])]
        data, f = encode_jpeg(tv.texture.load_image(rel), conf["image_max_side"], conf["jpeg_quality"])
        path = f"{tex}/{m}/candidates/rank_{j + 1}"
        rec.log(path, rr.EncodedImage(contents=data, media_type="image/jpeg"))
        region = region_in_image(tv.texture.database.poses[int(qv.ranked[j])], qv.true_pose, size) * f if qv.true_pose is not None else np.zeros((0, 2))
        strips = [np.concatenate([region, region[:1]])] if len(region) else []
        rec.log(f"{path}/overlap", rr.LineStrips2D(strips, colors=REGION_COLOR, radii=rr.Radius.ui_points(2.0),
                                                   labels=[f"#{j + 1} o={qv.overlaps[j]:.2f}"] if strips else None))


def log_metric_columns(rec, texture: str, method: str, views: dict[int, QueryView]) -> None:
    """Per-query recall, failure, top-1 overlap and localization errors as scalar columns on the
    query timeline (NaN left out)."""
    import rerun as rr

    m = _entity_name(method)
    series: dict[str, tuple[list[int], list[float]]] = {}
    for i in sorted(views):
        qv = views[i]
        values = {"recall": qv.recall, "failure": float(qv.failure),
                  "top1_overlap": float(qv.overlaps[0]) if len(qv.overlaps) else math.nan}
        if qv.localization is not None:
            values["translation_error_mm"] = qv.localization.translation_error_mm
            values["rotation_error_deg"] = qv.localization.rotation_error_deg
            values["localized"] = float(qv.localization.success)
        for name, v in values.items():
            if v is not None and math.isfinite(v):
                t, vs = series.setdefault(name, ([], []))
                t.append(i)
                vs.append(float(v))
    for name, (t, vs) in series.items():
        rec.send_columns(f"{texture}/{m}/metrics/{name}", [rr.TimeColumn("query", sequence=t)], rr.Scalars.columns(scalars=vs))


def blueprint(textures: Seq[str], methods: Seq[str], candidate_images: int, levels: dict[str, int] | None = None):
    """Per texture a tab: map (the coarse mosaic, footprints) | query image, candidate thumbnails,
    metrics; a matches tab, a coverage tab, and where the mosaic has ``levels[texture]`` > 1
    levels a detail tab with the finest one (a viewer decodes its tiles only when it is opened)."""
    import rerun.blueprint as rrb

    levels = levels or {}
    tabs = []
    for tex in textures:
        fine = [f"- /{tex}/map/mosaic/L{level}/**" for level in range(1, levels.get(tex, 1))]
        thumbs = [rrb.Spatial2DView(origin=f"/{tex}/{_entity_name(m)}/candidates/rank_{j + 1}", name=f"{m} #{j + 1}")
                  for m in methods for j in range(candidate_images)]
        right = [rrb.Spatial2DView(origin=f"/{tex}/query/image", name="query image")]
        if thumbs:
            right.append(rrb.Grid(*thumbs, name="candidates"))
        # Entity filters take no wildcard inside a path: one line per method.
        ms = [_entity_name(m) for m in methods]
        right.append(rrb.TimeSeriesView(origin=f"/{tex}", contents=[f"/{tex}/{m}/metrics/**" for m in ms], name="metrics"))
        on_map = [f"/{tex}/{m}/{what}" for m in ms for what in ("trajectory/**", "matches/map", "matches/keypoints")]
        map_view = rrb.Spatial2DView(origin=f"/{tex}", contents=[f"/{tex}/map/**", *fine, *on_map], name=f"{tex} map")
        tabs.append(rrb.Horizontal(map_view, rrb.Vertical(*right), column_shares=[3, 2], name=tex))
        if fine:
            last = levels[tex] - 1
            detail = [f"/{tex}/map/mosaic/L{last}/**", f"/{tex}/map/query", f"/{tex}/map/truth",
                      *[f"/{tex}/map/{m}/{what}" for m in ms for what in ("candidates", "estimate")]]
            tabs.append(rrb.Spatial2DView(origin=f"/{tex}", contents=detail, name=f"{tex} detail"))
        pairs = [rrb.Spatial2DView(origin=f"/{tex}/{_entity_name(m)}/matches/pair_{j}", name=f"{m} matches #{j}") for m in methods for j in (1, 2)]
        why = [rrb.TextDocumentView(origin=f"/{tex}/{_entity_name(m)}/matches/why", name=f"{m}: why") for m in methods]
        matches_map = [f"/{tex}/map/mosaic/L0/**", f"/{tex}/map/query", *[p for p in on_map if "/matches/" in p]]
        tabs.append(rrb.Horizontal(rrb.Spatial2DView(origin=f"/{tex}", contents=matches_map, name=f"{tex} matches on the map"),
                                   rrb.Vertical(*pairs, *why), column_shares=[3, 2], name=f"{tex} matches"))
        tabs.append(rrb.Vertical(rrb.Spatial2DView(origin=f"/{tex}/coverage", name=f"{tex} coverage"),
                                 rrb.TextDocumentView(origin=f"/{tex}/coverage/stats", name="coverage"), row_shares=[6, 1], name=f"{tex} coverage"))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)


# ----------------------------------------------------------------------------- the stage
def log_all(rec, view: ViewData, conf: dict) -> dict:
    """Log every selected texture of ``view`` into ``rec``; returns counts for the report."""
    from tqdm import tqdm

    textures = conf.get("textures") or view.texture_names()
    mconf = MosaicConf(**conf["mosaic"])
    counts = {"textures": 0, "queries": 0}
    matcher = MatchCache()
    for tex in textures:
        if tex not in view.dataset.textures:
            raise InputError(view.dataset.root, f"no retrievals for texture {tex!r}")
        tv = view.texture(tex)
        log_mosaic(rec, tex, mosaic_levels(tv.texture, mconf), conf["jpeg_quality"])
        log_coverage(rec, tex, build_coverage(tv.texture, mconf))
        log_references(rec, tex, tv)
        paths = {}
        if conf["trajectories"]:
            for name in view.methods:
                for traj in trajectories(view, name, tex):
                    log_trajectory(rec, traj)
                    paths.update({(name, int(i)): (traj, row) for row, i in enumerate(traj.indices)})
        # The explanations (features and matching) run in threads ahead of the logging, in order.
        views = {(name, i): qv for i in range(len(tv.queries)) for name in view.methods
                 if (qv := view.query_view(name, tex, i)) is not None}
        log_query_columns(rec, tv)
        for name in view.methods:
            of_method = {i: qv for (n, i), qv in views.items() if n == name}
            log_candidate_columns(rec, tv, name, of_method)
            log_metric_columns(rec, tex, name, of_method)
        wanted = [(name, qv) for (name, _), qv in views.items() if wants_matches(conf["matches"], qv)]
        ready = matcher.prefetch(view, wanted, extraction_threads(len(wanted)))
        explained = {(name, qv.index) for name, qv in wanted}
        try:
            for i in tqdm(range(len(tv.queries)), desc=f"log {tex}", disable=not sys.stderr.isatty(), leave=False):
                for name in view.methods:
                    if (name, i) in explained:
                        next(ready)
                rec.set_time("query", sequence=i)
                log_query(rec, tv, i, conf)
                for name in view.methods:
                    qv = views.get((name, i))
                    if qv is None:
                        continue
                    log_candidates(rec, tv, name, qv, conf)
                    if (name, i) in paths:
                        log_trajectory_step(rec, *paths[(name, i)])
                    if conf["matches"] != "none":
                        log_query_matches(rec, view, tv, name, qv, conf, matcher)
                counts["queries"] += 1
        finally:
            ready.close()  # the threads stop with it, also when a query's logging fails
        counts["textures"] += 1
    return counts


def log_query_matches(rec, view: ViewData, tv: TextureView, method: str, qv: QueryView, conf: dict, cache: MatchCache) -> None:
    """The matches of ``qv`` where ``conf['matches']`` asks for them (else cleared)."""
    if not wants_matches(conf["matches"], qv):
        log_matches(rec, tv, method, qv, None, None)
        return
    loc = view.methods[method].localization
    detail = loc.details.get((tv.name, qv.sequence, qv.query)) if loc is not None else None
    log_matches(rec, tv, method, qv, cache.explain(view, method, qv), detail.reason if detail else None)


def main(conf: dict, data: Path, retrievals: Seq[Path], out: Path, localization: Seq[Path] = ()) -> Path:
    """Write the recording of ``data`` and ``retrievals`` (and ``localization`` folders, paired in order) to ``out``.

    conf keys: see DEFAULTS. The .rrd is written beside ``out`` and renamed onto it when whole.
    """
    import rerun as rr

    from groundret.io import atomic_path

    conf = {**DEFAULTS, **{k: v for k, v in conf.items() if v is not None}}
    view = load_view_data(data, list(retrievals), list(localization))
    textures = conf.get("textures") or view.texture_names()
    out = Path(out)
    mconf = MosaicConf(**conf["mosaic"])
    levels = {tex: len(level_sides(view.dataset[tex], mconf)) for tex in textures if tex in view.dataset.textures}
    with atomic_path(out) as tmp:
        rec = rr.RecordingStream("groundviz")
        rec.save(tmp, default_blueprint=blueprint(textures, list(view.methods), conf["candidate_images"], levels))
        log_all(rec, view, conf)
        rec.flush()
        rec.disconnect()  # finishes the file (footer); atomic_path then fsyncs it, renames it, fsyncs the folder
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    parser.add_argument("--retrievals", action="append", required=True, help="RETRIEVALS.tsv (repeat, or comma list, for several methods)")
    parser.add_argument("--localization", action="append", default=[], help="localization folder of the i-th --retrievals file (repeatable)")
    parser.add_argument("--textures", help="comma-separated textures (default: every texture retrieved)")
    parser.add_argument("--candidate-images", type=int, default=DEFAULTS["candidate_images"], help="candidate thumbnails per query (default 4)")
    parser.add_argument("--matches", choices=MATCH_MODES, default=DEFAULTS["matches"],
                        help="queries whose feature matches are recomputed and logged (default: failed localizations)")
    parser.add_argument("--no-trajectories", action="store_true", help="leave out the sequences' paths")
    parser.add_argument("--out", type=Path, required=True, help="the .rrd file to write")


def run(args: argparse.Namespace) -> int:
    from groundret.data.dataset import parse_name_list

    if args.candidate_images < 0:
        raise InputError(None, "--candidate-images must be >= 0")
    conf = {"textures": parse_name_list(args.textures), "candidate_images": args.candidate_images, "matches": args.matches,
            "trajectories": not args.no_trajectories}
    print(main(conf, args.data, split_paths(args.retrievals), args.out, split_paths(args.localization)))
    return 0
