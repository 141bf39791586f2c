"""The feature matches behind a query's pose, recomputed in-process (``groundret.localization.query_tries.Inspector``).

One ``Inspector`` (the texture's map of reference keypoints) is built per texture and
localization configuration on first use and kept; the configuration is the one the
localization folder's localization.json records (``conf``), so the explanation is made
with the parameters the stage ran with. A method's candidates are its retrieved top k, cut to the ``k`` its
localization folder was run with (localization.json); a folder of mode ``all`` matched
every reference. The explanation repeats the stage's tries, so its pose is the one in
details.tsv.
"""
from __future__ import annotations

import json
import threading
from typing import Iterator

import numpy as np

from groundret.localization.pose_estimation import MatchExplanation
from groundret.models.local_features import FeatureConf
from groundret.localization.query_tries import Inspector
from groundret.localization.localize import deeper_ranking

from groundviz.data import QueryView, TextureView, ViewData

MODES = ("none", "failures", "all")  # which queries `groundviz log` explains


class MatchCache:
    """Inspectors per texture and explanations per (method, texture, query index, feature type)."""

    def __init__(self, keep: int = 256) -> None:
        self.inspectors: dict[tuple[str, str], Inspector] = {}
        self.explained: dict[tuple, MatchExplanation] = {}  # (method, texture, index[, feature])
        self.keep = keep
        self.lock = threading.Lock()
        self.stop = threading.Event()          # ends the background warm-ups
        self.warming: list[threading.Thread] = []
        self.warmed: set[tuple[str, str]] = set()  # inspector keys a warm-up was started for

    @staticmethod
    def key(tv: TextureView, conf: dict | None) -> tuple[str, str]:
        return tv.name, json.dumps(conf or {}, sort_keys=True)

    def inspector(self, tv: TextureView, conf: dict | None = None) -> Inspector:
        """The texture's inspector for a localization conf (localization.json's ``conf``; None: the defaults)."""
        key = self.key(tv, conf)
        with self.lock:
            if key not in self.inspectors:
                self.inspectors[key] = Inspector(tv.texture, conf or {})
            return self.inspectors[key]

    @staticmethod
    def _key(method: str, texture: str, index: int, feature: str | None) -> tuple:
        return (method, texture, index) if feature is None else (method, texture, index, feature)

    def remember(self, method: str, texture: str, index: int, expl: MatchExplanation) -> None:
        """Keep an explanation made elsewhere (a live query's, with the stage's feature type)."""
        with self.lock:
            self.forget_locked(method, texture, index)
            self.explained[self._key(method, texture, index, None)] = expl

    def forget(self, method: str, texture: str, index: int) -> None:
        """Drop the explanations of one query index (every feature type's): its image changed."""
        with self.lock:
            self.forget_locked(method, texture, index)

    def forget_locked(self, method: str, texture: str, index: int) -> None:
        for key in [k for k in self.explained if k[:3] == (method, texture, index)]:
            del self.explained[key]

    def explain(self, view: ViewData, method: str, qv: QueryView, feature: str | None = None,
                image: np.ndarray | None = None) -> MatchExplanation:
        """The explanation of ``qv`` (computed once; threads may explain different queries at once).
        ``feature``: with that local feature type instead of the stage's (the stage's other
        settings kept), to see what another feature would have matched. ``image``: the query's
        (H, W) uint8 image where it is not a file of the texture (a live query)."""
        key = self._key(method, qv.texture, qv.index, feature)
        with self.lock:
            hit = self.explained.get(key)
        if hit is not None:
            return hit
        tv = view.texture(qv.texture)
        loc = view.methods[method].localization
        summary = loc.summary if loc is not None else {}
        conf = summary.get("conf")
        if feature is not None:
            conf = {**(conf or {}), "feature": feature}
        ins = self.inspector(tv, conf)
        expl = ins.explain(tv.texture.load_image(qv.query) if image is None else image, candidates_of(summary, qv.ranked),
                           qv.query, deeper_of(summary, qv.ranked, ins.conf.retrieval_depth))
        with self.lock:
            if len(self.explained) >= self.keep:
                self.explained.pop(next(iter(self.explained)))
            self.explained[key] = expl
        return expl

    def warm_in_background(self, tv: TextureView, conf: dict | None = None) -> threading.Thread | None:
        """Bring the texture's reference keypoints into memory in a daemon thread at the lowest
        CPU priority (Linux), so that live queries do not wait for their candidates' features;
        once per texture and conf (None when already started). ``stop_warming()`` ends it at its
        next chunk."""
        key = self.key(tv, conf)
        if key in self.warmed:
            return None
        self.warmed.add(key)

        def run() -> None:
            import os

            try:
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)  # this thread only
            except (AttributeError, OSError):
                pass
            self.inspector(tv, conf).warm(self.stop)

        thread = threading.Thread(target=run, name=f"warm {tv.name}", daemon=True)
        thread.start()
        self.warming.append(thread)
        return thread

    def stop_warming(self) -> None:
        self.stop.set()
        for thread in self.warming:
            thread.join()
        self.warming.clear()
        self.stop.clear()

    def prefetch(self, view: ViewData, wanted: list[tuple[str, QueryView]], threads: int) -> Iterator[None]:
        """Explain ``wanted`` (method, query) in ``threads`` threads, at most 2 x threads ahead of the
        consumer; yields once per item, in order, when that item's explanation is cached."""
        from concurrent.futures import ThreadPoolExecutor

        ahead = max(1, 2 * threads)
        with ThreadPoolExecutor(max(1, threads)) as pool:
            futures = [pool.submit(self.explain, view, m, qv) for m, qv in wanted[:ahead]]
            for i in range(len(wanted)):
                futures[i].result()
                futures[i] = None
                if i + ahead < len(wanted):
                    futures.append(pool.submit(self.explain, view, *wanted[i + ahead]))
                yield


def candidates_of(summary: dict, ranked: np.ndarray) -> np.ndarray | None:
    """The references the stage matched a query of retrieval ranking ``ranked`` against first,
    by its localization.json ``summary``: the top k (None: every reference; no k: all of ``ranked``)."""
    if summary.get("mode") == "all":
        return None
    k = summary.get("k")
    return ranked[:int(k)] if k else ranked


def deeper_of(summary: dict, ranked: np.ndarray, depth: int) -> np.ndarray | None:
    """The retrieval's ranking past the top k that the stage tried the query against next
    (``localize.deeper_ranking``: its top ``depth`` x k; None: none)."""
    if summary.get("mode") == "all" or not summary.get("k"):
        return None
    return deeper_ranking(ranked, int(summary["k"]), depth)


def wants_matches(mode: str, qv: QueryView) -> bool:
    """Whether `groundviz log --matches MODE` explains this query (``failures``: its localization failed)."""
    if mode == "all":
        return True
    if mode == "failures":
        return qv.localization is not None and not qv.localization.success
    return False


def explanation_text(expl: MatchExplanation, reason: str | None) -> str:
    """One paragraph: counts, the reason the stage gave, and what the drawing shows."""
    why = reason if reason else (expl.reason or "localized")
    return (f"**{why}**  \n{len(expl.keypoints)} query keypoints, {expl.matches} ratio-tested matches to "
            f"{len(expl.candidates)} candidates, {int(expl.voted.sum())} in the winning vote, {expl.inliers} RANSAC inliers"
            f" ({expl.tries} {'try' if expl.tries == 1 else 'tries'})  \n"
            "<small>lines: <b style='color:#28e628'>inlier</b> · <b style='color:#f0c800'>in the vote, rejected</b> · "
            "<b style='color:#f02828'>other match</b>; dots: query keypoints</small>")


def other_feature(feature: FeatureConf) -> str:
    """The feature type the matches view sets beside the stage's ``feature``: the learned one
    beside SIFT (or any OpenCV type), SIFT beside a learned or combined one."""
    return "sift" if feature.learned else "learned"
