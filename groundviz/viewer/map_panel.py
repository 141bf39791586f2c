"""The map and the control panel: mosaic, coverage and reference footprints; the current query's
footprint, its candidates shaded by true overlap, the missed references, the estimated and true
pose, the candidate labels; the panel's choices, its query text and the contact sheet of the query
and its top candidates with the shared region outlined.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from groundret.geometry.overlap import footprints

from groundviz.data import QueryView, region_in_image
from groundviz.drawing import contact_sheet, display_levels, draw_region, gray_to_rgb
from groundviz.mosaic import MosaicConf, build_coverage, build_mosaic, level_sides, mosaic_levels
from groundviz.palette import ESTIMATE_COLOR, MISSED_COLOR, QUERY_COLOR, overlap_colors, overlap_text
from groundviz.viewer.scene import add_map_image
from groundviz.viewer.state import MODES, Context
from groundviz.viewer.tiles import DetailTiles, ViewFootprints

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import ClientHandle, GuiApi, SceneNodePointerEvent

# Scene nodes of one query, hidden while there is none.
QUERY_NODES = ("/map/query", "/map/candidates", "/map/missed", "/map/estimate", "/map/truth", "/map/selected", "/map/intersection")
SORTS = {"file order": "file", "recall (worst first)": "recall", "localization error (worst first)": "error",
         "recall difference (B better first)": "recall_diff"}

LEGEND = ("<small>map: <b style='color:#00c8ff'>query</b> · candidates by true overlap "
          "<b style='color:#ff2626'>0</b>→<b style='color:#e6e626'>0.5</b>→<b style='color:#26ff26'>1</b> · "
          "<b style='color:#e600e6'>missed</b> · <b style='color:#ff8c00'>estimate</b> · "
          "<b style='color:#aaaaaa'>selected</b>; click a footprint to select it</small>")


REFERENCE_LINES = ((175, 200, 230), 0.001, 1.0)  # the reference footprints' colour, height and width


def _blank() -> np.ndarray:
    return np.zeros((8, 8, 3), np.uint8)


class MapPanel:
    """The map's layers and the panel's choices (texture, method, view, sort, failures, query),
    query text and contact sheet. ``on_click`` is called with every click on the map."""

    def __init__(self, ctx: Context, gui: GuiApi, textures: Sequence[str], methods: Sequence[str]) -> None:
        self.ctx = ctx
        self.on_click: Callable[[SceneNodePointerEvent], None] = lambda event: None
        self.texture = gui.add_dropdown("Texture", textures, initial_value=textures[0])
        self.method = gui.add_dropdown("Method", list(methods), initial_value=next(iter(methods)))
        self.mode = gui.add_dropdown("View", list(MODES), initial_value=MODES[0])
        self.sort = gui.add_dropdown("Sort", list(SORTS), initial_value="file order")
        self.failures = gui.add_checkbox("Failures only", False)
        self.query = gui.add_slider("Query", min=0, max=1, step=1, initial_value=0)
        self.info = gui.add_markdown("")
        self.legend = gui.add_markdown(LEGEND)
        with gui.add_folder("Query and candidates"):
            # One contact sheet: the query, then its top candidates, each with the shared region outlined.
            self.sheet = gui.add_image(_blank(), label="query and top candidates (shared region in green)", format="jpeg", jpeg_quality=90)
        self.coverage_info = gui.add_markdown("", visible=False)
        self.coverage_stats: dict = {}
        self.detail: DetailTiles | None = None
        self.in_view: ViewFootprints | None = None

    def draw_map(self) -> None:
        """The texture's static layers: mosaic, coverage and the reference footprints. On a map
        larger than the mosaic, its finer levels wait to be sent where a browser zooms in; on a map
        with more than ``footprint_budget`` references, so do the footprints (``ViewFootprints``)."""
        ctx = self.ctx
        tv, frame, scene = ctx.texture_view, ctx.state.frame, ctx.server.scene
        mconf = MosaicConf(max_side=ctx.conf.map_side, tile=8192, detail_tile=ctx.conf.detail_tile)
        mosaic = build_mosaic(tv.texture, mconf)
        if self.detail is not None:
            self.detail.clear()
        self.detail = (DetailTiles(mosaic, lambda: mosaic_levels(tv.texture, mconf), frame, lambda event: self.on_click(event),
                                   ctx.conf.detail_budget) if len(level_sides(tv.texture, mconf)) > 1 else None)
        self.mosaic_layer = add_map_image(scene, frame, "/map/mosaic", gray_to_rgb(display_levels(mosaic.image)[::-1]), mosaic.scale,
                                          mosaic.origin, -0.01, format="jpeg", jpeg_quality=85)
        self.mosaic_layer.on_click(lambda event: self.on_click(event))
        cov = build_coverage(tv.texture, MosaicConf())
        self.coverage_layer = add_map_image(scene, frame, "/map/coverage", cov.colors()[::-1], cov.scale, cov.origin, 0.0,
                                            format="png", visible=ctx.state.mode == "coverage")
        self.coverage_layer.on_click(lambda event: self.on_click(event))
        self.coverage_stats = cov.stats()
        self.coverage_info.content = coverage_text(ctx.state.texture, len(tv.texture.database), self.coverage_stats)
        if self.in_view is not None:
            self.in_view.clear()
        many = len(tv.ref_footprints) > ctx.conf.footprint_budget
        self.in_view = ViewFootprints(tv.ref_footprints, frame, ctx.conf.footprint_budget, *REFERENCE_LINES) if many else None
        ctx.lines("/map/references", tv.ref_footprints[:0] if many else tv.ref_footprints, *REFERENCE_LINES)
        self.legend.content = LEGEND + (f"<small> · {len(tv.ref_footprints):,} references: their footprints appear where "
                                        "you zoom in</small>" if many else "")

    def on_camera(self, client: ClientHandle) -> None:
        """A browser's camera moved: its detail tiles and footprints follow (``groundviz.viewer.tiles``)."""
        if self.detail is not None:
            self.detail.update(client)
        if self.in_view is not None:
            self.in_view.update(client)

    def forget(self, client_id: int) -> None:
        """A browser left: forget what it was sent."""
        for layer in (self.detail, self.in_view):
            if layer is not None:
                layer.forget(client_id)

    def render_empty(self) -> None:
        """No query to show: its layers, labels and thumbnails hidden."""
        ctx, s = self.ctx, self.ctx.state
        self.info.content = no_query_text(s.texture, s.method, s.failures_only)
        ctx.hide(QUERY_NODES)
        for j in range(ctx.conf.labels):
            ctx.server.scene.add_label(f"/map/labels/rank_{j + 1}", "", visible=False)
        self.sheet.visible = False
        s.shown["thumbnails"] = 0

    def render(self, qv: QueryView) -> np.ndarray:
        """Query ``qv``'s layers (candidates worst first, so the best lie on top), labels, text and
        contact sheet; returns the query's image."""
        ctx, s = self.ctx, self.ctx.state
        tv = ctx.texture_view
        scene, size = ctx.server.scene, tv.texture.image_size
        self.sheet.visible = True
        retrieval = s.mode in ("retrieval", "compare")
        k = len(qv.ranked)
        order = np.argsort(np.nan_to_num(qv.overlaps, nan=0.0), kind="stable")
        ctx.lines("/map/candidates", tv.ref_footprints[qv.ranked[order]], overlap_colors(qv.overlaps[order]), 0.002, 2.5, retrieval)
        ctx.lines("/map/missed", tv.ref_footprints[qv.missed], MISSED_COLOR, 0.0015, 1.5, retrieval)
        qfp = footprints(qv.true_pose, size) if qv.true_pose is not None else np.zeros((0, 4, 2))
        ctx.lines("/map/query", qfp, QUERY_COLOR, 0.004, 4.0, s.mode != "coverage")
        efp = footprints(qv.estimated_pose, size) if qv.estimated_pose is not None else np.zeros((0, 4, 2))
        ctx.lines("/map/estimate", efp, ESTIMATE_COLOR, 0.003, 2.5, retrieval)
        for j in range(ctx.conf.labels):
            name = f"/map/labels/rank_{j + 1}"
            if retrieval and j < k:
                c = tv.ref_centres[qv.ranked[j]]
                scene.add_label(name, f"#{j + 1} {overlap_text(qv.overlaps[j])}", position=tuple(ctx.world(c, 0.01)),
                                font_screen_scale=0.8, anchor="center-center")
            else:
                scene.add_label(name, "", visible=False)
        self.info.content = query_text(qv, s.position, len(s.order)) if s.override is None else query_text(qv, 0, 1)
        w = ctx.conf.thumb_width
        qimg = ctx.query_image(qv)
        thumbs = [draw_region(qimg, np.zeros((0, 2)), w, "query", color=(0, 200, 255))]
        for j in range(min(ctx.conf.thumbnails - 1, k)):
            r = int(qv.ranked[j])
            region = region_in_image(tv.texture.database.poses[r], qv.true_pose, size) if qv.true_pose is not None else np.zeros((0, 2))
            thumbs.append(draw_region(tv.texture.load_image(tv.texture.database.paths[r]), region, w,
                                      f"#{j + 1} o={overlap_text(qv.overlaps[j])} d={qv.distances[j]:.3g}"))
        self.sheet.image = contact_sheet(thumbs, columns=2)
        s.shown["thumbnails"] = len(thumbs) - 1
        return qimg

    def show_coverage(self, on: bool) -> None:
        self.coverage_layer.visible = on
        self.coverage_info.visible = on


def sort_label(sort: str) -> str:
    """The dropdown label of a sort key (``file``, ``recall``, ``error``)."""
    return next(k for k, v in SORTS.items() if v == sort)


def coverage_text(texture: str, references: int, stats: dict) -> str:
    """The coverage mode's panel text: references per floor point and the gaps."""
    return (f"**Coverage of {texture}**: {references} references, mean "
            f"{stats['mean_coverage']:.2f} per floor point (max {stats['max_coverage']}); "
            f"gaps (red) {100 * stats['gap_fraction']:.1f}% of the map's hull.  \n"
            "<small>references per point: <b style='color:#440154'>1</b> → "
            "<b style='color:#21918c'>half</b> → <b style='color:#c8b400'>max</b>; "
            "<b style='color:#e61e1e'>red: no reference</b></small>")


def no_query_text(texture: str, method: str, failures_only: bool) -> str:
    return f"**{texture}** / {method}: no query to show" + (" (no failures)" if failures_only else "")


def query_text(qv: QueryView, position: int, count: int) -> str:
    """The query's line in the panel: name, place in the order, recall, failure and localization."""
    k = len(qv.ranked)
    loc = qv.localization
    if loc is None:
        loc_text = "no localization"
    elif math.isfinite(loc.translation_error_mm):
        loc_text = f"localization {'ok' if loc.success else 'FAILED'}: {loc.translation_error_mm:.2f} mm, {loc.rotation_error_deg:.2f} deg"
    elif loc.has_pose:  # an uploaded image: a pose, but no true one to check it against
        loc_text = f"localization: pose at ({loc.x_px:.1f}, {loc.y_px:.1f}) px, {loc.theta_deg:.1f} deg (no true pose to check it)"
    else:
        loc_text = "localization: no pose found"
    recall = "n/a" if not math.isfinite(qv.recall) else f"{qv.recall:.2f}"
    known = len(qv.overlaps) == 0 or bool(np.isfinite(qv.overlaps).any())
    overlap_text = (f"{int(np.sum(qv.overlaps > 0))} of top-{k} overlap, {len(qv.missed)} missed" if known
                    else f"overlap of the top-{k} unknown (no true pose)")
    return (f"**{qv.query}** ({qv.sequence}), {position + 1} of {count}  \n"
            f"recall@{k} {recall}{'  **RETRIEVAL FAILURE**' if qv.failure else ''}; {overlap_text}  \n{loc_text}")
