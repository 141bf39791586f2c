"""Live queries: one image retrieved (``groundret.retrieval.methods.registry.TextureRetriever``) and localized
(``groundret.localization.query_tries.Inspector``, the stage's own steps) in-process, as a ``QueryView`` the
viewer shows as it shows a logged query; and reference pairs shown as a query (a reference as
the query), for the scatter's clicks.

A method's retriever is built once per (method, texture) from the options its RETRIEVALS sidecar
records (model file, BoW settings); the map of reference keypoints is the ``MatchCache``'s.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from groundret.errors import InputError
from groundret.formats import PoseRow
from groundret.geometry import rigid as g2
from groundret.geometry.overlap import overlap_matrix
from groundret.localization.pose_estimation import MatchExplanation
from groundret.localization.localize import SUCCESS_DEG, SUCCESS_MM
from groundret.retrieval.methods.registry import for_retrievals

from groundviz.data import QueryView, TextureView, ViewData
from groundviz.matches import MatchCache, candidates_of, deeper_of

LIVE_INDEX = -1      # QueryView.index of a live query (matches are cached under it)
PAIR_INDEX = -2      # QueryView.index of a reference shown as the query


@dataclass
class LiveResult:
    view: QueryView
    explanation: MatchExplanation
    image: np.ndarray                 # (H, W) uint8 as queried
    times_ms: dict[str, float] = field(default_factory=dict)


class Retrievers:
    """One-image retrievals per (method, texture) (``registry.for_retrievals``: a ``TextureRetriever``,
    or one re-ranked on the map), each built on first use and kept."""

    def __init__(self) -> None:
        self.built: dict[tuple[str, str], Any] = {}
        self.lock = threading.Lock()

    def get(self, view: ViewData, method: str, texture: str) -> Any:
        key = (method, texture)
        with self.lock:
            if key not in self.built:
                r = view.methods[method].retrievals
                try:
                    self.built[key] = for_retrievals(view.texture(texture).texture, r.method, r.meta)
                except InputError as e:
                    if e.path is not None:
                        raise
                    raise InputError(r.path, e.message) from None  # the file whose retrieval cannot be redone
            return self.built[key]


def fit_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 gray of the texture's image size (W, H): colour dropped, resized if it differs."""
    import cv2

    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2GRAY)
    if (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(image, np.uint8)


def decode_image(content: bytes, name: str = "the uploaded file") -> np.ndarray:
    """An uploaded file's bytes -> (H, W) uint8 gray; InputError naming the file ``name``."""
    import cv2

    try:
        image = cv2.imdecode(np.frombuffer(content, np.uint8), cv2.IMREAD_GRAYSCALE) if content else None
    except cv2.error:  # OpenCV's decoders report most damage as None, a few by raising
        image = None
    if image is None:
        raise InputError(name, "not an image OpenCV can read" if content else "empty file (0 bytes)")
    return image


def truth_of(tv: TextureView, pose: np.ndarray | None, ranked: np.ndarray) -> dict:
    """The overlap truth of an image of true pose ``pose`` (None: unknown) for candidates ``ranked``."""
    k = len(ranked)
    if pose is None:
        return {"overlaps": np.full(k, np.nan), "missed": np.zeros(0, np.int64), "missed_overlaps": np.zeros(0),
                "recall": math.nan, "failure": False}
    row = overlap_matrix(pose[None], tv.texture.database.poses, tv.texture.image_size).tocsr().getrow(0)
    lookup = dict(zip(row.indices.tolist(), row.data.tolist()))
    overlaps = np.array([lookup.get(int(r), 0.0) for r in ranked])
    retrieved = set(ranked.tolist())
    miss = np.array([i for i in row.indices.tolist() if i not in retrieved], np.int64)
    recall = float(np.sum(overlaps > 0) / min(k, len(row.indices))) if len(row.indices) else math.nan
    return {"overlaps": overlaps, "missed": miss, "missed_overlaps": np.array([lookup[int(i)] for i in miss]),
            "recall": recall, "failure": not bool(np.any(overlaps > 0))}


def pose_row(tv: TextureView, pose: np.ndarray | None, truth: np.ndarray | None) -> PoseRow:
    """The poses.tsv row the localize stage would write for this estimate."""
    if pose is None:
        return PoseRow(False)
    size = tv.texture.image_size
    cx, cy = g2.apply(pose, np.array([[size[0] / 2.0, size[1] / 2.0]]))[0]
    if truth is None:
        return PoseRow(True, float(cx), float(cy), float(g2.angle_deg(pose)))
    mm, deg = g2.pose_errors(pose, truth, size, tv.texture.mm_per_px)[:2]
    return PoseRow(bool(mm < SUCCESS_MM and deg < SUCCESS_DEG), float(cx), float(cy), float(g2.angle_deg(pose)), float(mm), float(deg))


def live_query(view: ViewData, retrievers: Retrievers, matches: MatchCache, method: str, texture: str, image: np.ndarray,
               name: str, true_pose: np.ndarray | None = None, k: int | None = None) -> LiveResult:
    """Retrieve and localize one image as the stages would: top k of ``method`` (its file's k), then
    the localization tries against its localization folder's candidates and configuration."""
    tv = view.texture(texture)
    m = view.methods[method]
    image = fit_image(image, tv.texture.image_size)
    t0 = time.perf_counter()
    retriever = retrievers.get(view, method, texture)
    t1 = time.perf_counter()
    k = int(k or m.retrievals.k or 100)
    dist, ranked = retriever.retrieve(image, k)
    t2 = time.perf_counter()
    summary = m.localization.summary if m.localization is not None else {}
    inspector = matches.inspector(tv, summary.get("conf"))
    expl = inspector.explain(image, candidates_of(summary, ranked), name,
                             deeper_of(summary, ranked, inspector.conf.retrieval_depth))
    t3 = time.perf_counter()
    truth = truth_of(tv, true_pose, ranked)
    row = pose_row(tv, expl.pose, true_pose)
    qv = QueryView(texture, "live", name, LIVE_INDEX, ranked, dist, truth["overlaps"], truth["missed"], truth["missed_overlaps"],
                   truth["recall"], truth["failure"], true_pose, expl.pose, row)
    matches.remember(method, texture, LIVE_INDEX, expl)
    times = {"load": 1e3 * (t1 - t0), "retrieval": 1e3 * (t2 - t1), "localization": 1e3 * (t3 - t2), "total": 1e3 * (t3 - t0)}
    return LiveResult(qv, expl, image, times)


def reference_as_query(tv: TextureView, a: int, b: int, distance: float) -> QueryView:
    """Reference ``a`` shown as the query, ``b`` its one candidate (a scatter point of reference pairs)."""
    pose = tv.texture.database.poses[a]
    ranked = np.array([b], np.int64)
    truth = truth_of(tv, pose, ranked)
    return QueryView(tv.name, "database", tv.texture.database.paths[a], PAIR_INDEX, ranked, np.array([float(distance)]),
                     truth["overlaps"], np.zeros(0, np.int64), np.zeros(0), truth["recall"], truth["failure"], pose, None, None)


def live_text(result: LiveResult) -> str:
    """The live panel's line: what was queried, the pose and the time it took."""
    qv, t = result.view, result.times_ms
    loc = qv.localization
    where = ("no pose found (" + (result.explanation.reason or "?") + ")" if loc is None or not loc.has_pose else
             f"pose at ({loc.x_px:.1f}, {loc.y_px:.1f}) px, {loc.theta_deg:.1f} deg")
    err = "" if loc is None or not math.isfinite(loc.translation_error_mm) else (
        f"; error {loc.translation_error_mm:.2f} mm, {loc.rotation_error_deg:.2f} deg ({'ok' if loc.success else 'FAILED'})")
    return (f"**live query {qv.query}**: {where}{err}  \n{result.explanation.inliers} inliers; retrieval "
            f"{t['retrieval']:.0f} ms, localization {t['localization']:.0f} ms (model load {t['load']:.0f} ms)")
