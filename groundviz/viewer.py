"""The web viewer's state (Viser): pick texture, method and query; see the map, the candidates and the truth.

All state lives in one ``Viewer`` object; its ``shown`` dict says what the server shows now
(texture, method, query, candidates, selected reference), for tests and scripts. The
viewer only reads what the core wrote (``groundviz.data``) and never recomputes
retrievals. The GUI handles are in ``groundviz.panels``, the map's scene nodes and world
frame in ``groundviz.map_scene``, the panel images in ``groundviz.drawing``.

Modes: ``retrieval`` (query footprint, top-k shaded by true overlap, missed references,
estimated/true pose, thumbnails with the shared region outlined in green), ``overlap debug``
(any query and reference: both footprints, their intersection polygon, the overlap, the two
images with the shared region marked), ``coverage`` (references per floor point, gaps red) and
``distance vs overlap`` (``groundviz.viewer_live``: a click on a point opens its pair in overlap
debug). A live query (an uploaded, picked or drawn image, retrieved and localized in-process) or a
reference pair is shown through ``override`` as a logged query is.
Clicking the map selects the reference under the pointer (nearest centre among those covering it);
with *Draw on the map* on, two clicks draw a query instead (``viewer_live.draw_click``). The
texture's reference keypoints load in a background thread (``MatchCache.warm_in_background``).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from groundret.errors import InputError
from groundret.geometry.overlap import footprints

from groundviz.compare import ALL, COMPARE_FILTERS, filter_values, inspect_table, order_inspect
from groundviz.data import QueryView, ViewData, region_in_image
from groundviz.live import Retrievers
from groundviz.drawing import contact_sheet, display_levels, draw_region, gray_to_rgb
from groundviz.map_scene import MapFrame, add_footprint_lines, add_map_image, place_focus, place_overview, reference_at
from groundviz.mosaic import MosaicConf, build_coverage, build_mosaic
from groundviz.palette import ESTIMATE_COLOR, MISSED_COLOR, QUERY_COLOR, overlap_colors, overlap_text
from groundviz.matches import MatchCache
from groundviz.panels_inspect import InspectPanel
from groundviz.panels_live import LivePanel
from groundviz.viewer_debug import render_selection
from groundviz.viewer_live import draw_click, render_scatter, run_dataset_image, run_upload, scatter_overview, warm_keypoints
from groundviz.viewer_inspect import Player, hide, render_inspect
from groundviz.panels import MODES, SORTS, ControlPanel, coverage_text, no_query_text, query_text, sort_label

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import ClientHandle, LineSegmentsHandle, SceneNodePointerEvent

# Scene nodes of one query, hidden while there is none.
QUERY_NODES = ("/map/query", "/map/candidates", "/map/missed", "/map/estimate", "/map/truth", "/map/selected", "/map/intersection")


@dataclass(frozen=True)
class ViewerConf:
    thumbnails: int = 6          # candidate thumbnails in the panel
    thumb_width: int = 200       # px, one thumbnail of the contact sheet
    labels: int = 5              # candidates labelled on the map
    map_side: int = 2048         # px, longest side of the mosaic sent to the browser
    world_size: float = 10.0     # the map's longest side in world units
    warm_keypoints: bool = True  # extract the reference keypoints in the background (live queries)


class Viewer:
    """The app: server, control panel and every piece of state (texture, method, order, query, mode, reference)."""

    def __init__(self, view: ViewData, host: str = "127.0.0.1", port: int = 8080, conf: ViewerConf = ViewerConf()) -> None:
        import viser

        self.view, self.conf = view, conf
        self.textures = view.texture_names()
        if not self.textures:
            raise InputError(None, "no texture has retrievals")
        self.lock = threading.RLock()
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+y")
        self.texture = self.textures[0]
        self.method = next(iter(view.methods))
        self.mode = MODES[0]
        self.sort = "file"
        self.failures_only = False
        self.order: list[int] = []
        self.position = 0
        self.reference: int | None = None  # the selected reference (overlap debug / click)
        self.shown: dict = {}
        self.last_update_ms = math.nan
        self.frame = MapFrame()
        self.coverage_stats: dict = {}
        self._tables: dict[tuple, list[dict]] = {}
        names = list(view.methods)
        self.method_b = names[1] if len(names) > 1 else names[0]  # compare: method B
        self.compare_filter, self.sequence_filter, self.reason_filter = "all", ALL, ALL
        self.matches = MatchCache()  # the texture's reference keypoints, warmed in the background
        self.trajectories, self.trajectory_key = [], None
        self.player = Player(self)
        # Live queries and scatter clicks: (QueryView, image or None) shown instead of the order's query.
        self.override: tuple[QueryView, np.ndarray | None] | None = None
        self.retrievers = Retrievers()  # one-image retrieval per (method, texture), models loaded once
        self.scatter_cache: dict[tuple, tuple] = {}
        self.scatter_notes: dict[tuple, str] = {}
        self.opened: dict | None = None  # the scatter point last opened in overlap debug
        self.draw_centre: np.ndarray | None = None  # map px of a drawn query's first click
        self.panel = ControlPanel(self.server.gui, self.textures, self.view.methods)
        self.inspect = InspectPanel(self.server.gui, names)
        self.live = LivePanel(self.server.gui, ["database"])
        self._connect_panel()
        self.server.on_client_connect(self.on_connect)
        self.set_texture(self.texture)

    def _connect_panel(self) -> None:
        p = self.panel
        p.texture.on_update(lambda _: self.set_texture(p.texture.value))
        p.method.on_update(lambda _: self.set_method(p.method.value))
        p.mode.on_update(lambda _: self.set_mode(p.mode.value))
        p.sort.on_update(lambda _: self.set_order(sort=SORTS[p.sort.value]))
        p.failures.on_update(lambda _: self.set_order(failures_only=bool(p.failures.value)))
        p.query.on_update(lambda _: self.set_position(int(p.query.value)))
        p.reference.on_update(lambda _: self.select_reference(int(p.reference.value), from_gui=True))
        i = self.inspect
        i.method_b.on_update(lambda _: self.set_method_b(i.method_b.value))
        i.compare.on_update(lambda _: self.set_order(compare=COMPARE_FILTERS[i.compare.value]))
        i.sequence.on_update(lambda _: self.set_order(sequence=i.sequence.value))
        i.reason.on_update(lambda _: self.set_order(reason=i.reason.value))
        i.play.on_click(lambda _: self.play())
        i.pause.on_click(lambda _: self.pause())
        i.speed.on_update(lambda _: self.set_speed(float(i.speed.value)))
        lv = self.live
        lv.upload.on_upload(lambda _: run_upload(self, lv.upload.value.name, lv.upload.value.content))
        lv.run.on_click(lambda _: run_dataset_image(self, lv.source.value, int(lv.image_index.value)))

    # ------------------------------------------------------------------ geometry and cameras
    def world(self, xy: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Map px (..., 2) -> world (..., 3)."""
        return self.frame.world(xy, z)

    def map_point(self, origin: Sequence[float], direction: Sequence[float]) -> np.ndarray | None:
        """Map px where a click ray meets the map plane z = 0."""
        return self.frame.map_point(origin, direction)

    def reference_at(self, xy: np.ndarray) -> int | None:
        """The reference of the current texture whose footprint holds map point ``xy`` and whose centre is nearest."""
        return reference_at(self.view.texture(self.texture), xy)

    def _lines(self, name: str, quads: np.ndarray, colors: Sequence[int] | np.ndarray, z: float, width: float = 2.0,
               visible: bool = True) -> LineSegmentsHandle:
        return add_footprint_lines(self.server.scene, self.frame, name, quads, colors, z, width, visible)

    def on_connect(self, client: ClientHandle) -> None:
        """A new browser page: its camera over the whole map."""
        place_overview(client.camera, self.frame, self.view.texture(self.texture).ref_footprints)

    def _overview_all(self) -> None:
        for client in self.server.get_clients().values():
            self.on_connect(client)

    def _focus(self, xy: np.ndarray, span_px: float) -> None:
        """Every client's camera over map point ``xy``, ``span_px`` map px seen top to bottom."""
        for client in self.server.get_clients().values():
            place_focus(client.camera, self.frame, xy, span_px)

    # ------------------------------------------------------------------ state changes
    def set_texture(self, name: str) -> None:
        with self.lock:
            if name not in self.textures:
                raise ValueError(f"unknown texture {name!r}")
            self.texture = name
            tv = self.view.texture(name)
            self.frame = MapFrame.around(tv.ref_footprints, self.conf.world_size)
            self.reference = None
            self.draw_centre = None
            self.sequence_filter = self.reason_filter = ALL
            seqs, reasons = filter_values(self.table())
            self.inspect.sequence.options, self.inspect.reason.options = seqs, reasons
            self.inspect.sequence.value = self.inspect.reason.value = ALL
            self.panel.reference.max = len(tv.texture.database) - 1
            self.live.source.options = ["database", *dict.fromkeys(s for s, _ in tv.queries)]
            self._draw_map()
            warm_keypoints(self)
            self._overview_all()
            if self.panel.texture.value != name:
                self.panel.texture.value = name
            self.set_order()

    def set_method(self, name: str) -> None:
        with self.lock:
            if name not in self.view.methods:
                raise ValueError(f"unknown method {name!r}")
            self.method = name
            if self.panel.method.value != name:  # called from code: the control follows
                self.panel.method.value = name
            warm_keypoints(self)
            self.set_order()

    def set_mode(self, mode: str) -> None:
        with self.lock:
            if mode not in MODES:
                raise ValueError(f"unknown mode {mode!r}")
            self.mode = mode
            if self.panel.mode.value != mode:
                self.panel.mode.value = mode
            if mode == "distance vs overlap":
                scatter_overview(self)
            elif mode != "overlap debug":
                self._overview_all()
            self._render()

    def set_method_b(self, name: str) -> None:
        """Method B of the compare view (its filter and the recall difference follow it)."""
        with self.lock:
            if name not in self.view.methods:
                raise ValueError(f"unknown method {name!r}")
            self.method_b = name
            if self.inspect.method_b.value != name:
                self.inspect.method_b.value = name
            self.set_order()

    def play(self) -> None:
        self.player.start()

    def pause(self) -> None:
        self.player.stop()
        self._render()

    def set_speed(self, speed: float) -> None:
        self.player.speed = max(0.1, float(speed))

    def table(self) -> list[dict]:
        """The current texture's queries under method A with B's figures, condition and failure reason (cached)."""
        key = (self.method, self.method_b, self.texture)
        if key not in self._tables:
            self._tables[key] = inspect_table(self.view, self.texture, self.method, self.method_b)
        return self._tables[key]

    def set_order(self, sort: str | None = None, failures_only: bool | None = None, compare: str | None = None,
                  sequence: str | None = None, reason: str | None = None) -> None:
        """Re-filter and re-sort the queries of the current texture and method; show the first."""
        with self.lock:
            if sort is not None:
                self.sort = sort
            if failures_only is not None:
                self.failures_only = failures_only
            for name, value in (("compare_filter", compare), ("sequence_filter", sequence), ("reason_filter", reason)):
                if value is not None:
                    setattr(self, name, value)
            # Keep the controls in step when called from code (their on_update re-enters harmlessly).
            label = sort_label(self.sort)
            if self.panel.sort.value != label:
                self.panel.sort.value = label
            if bool(self.panel.failures.value) != self.failures_only:
                self.panel.failures.value = self.failures_only
            for handle, value in ((self.inspect.sequence, self.sequence_filter), (self.inspect.reason, self.reason_filter)):
                if handle.value != value and value in handle.options:
                    handle.value = value
            self.order = order_inspect(self.table(), self.sort, self.failures_only, self.compare_filter, self.sequence_filter,
                                       self.reason_filter)
            self.panel.query.max = max(len(self.order) - 1, 1)
            self.panel.query.disabled = len(self.order) <= 1
            self.position, self.override = 0, None
            if self.panel.query.value != 0:
                self.panel.query.value = 0  # fires set_position
            self._render()

    def set_position(self, position: int) -> None:
        """Show the query at ``position`` of the current order."""
        with self.lock:
            self.position = int(np.clip(position, 0, max(len(self.order) - 1, 0)))
            if int(self.panel.query.value) != self.position:  # called from code: the slider follows
                self.panel.query.value = self.position
            self.override = None
            if self.mode == "overlap debug":
                self.reference = None  # follow the new query's top candidate
            self._render()

    def select_reference(self, index: int, from_gui: bool = False) -> None:
        """Select a reference (click or number box): in retrieval mode it is outlined; the
        overlap-debug view compares it with the current query."""
        with self.lock:
            n = len(self.view.texture(self.texture).texture.database)
            if not 0 <= index < n:
                return
            if index == self.reference:
                return
            self.reference = index
            if not from_gui and int(self.panel.reference.value) != index:
                self.panel.reference.value = index
            self._render()

    def on_map_click(self, event: SceneNodePointerEvent) -> None:
        """A click on the map (ray in world units): select the reference under it, if any; with
        *Draw on the map* on, a corner of the drawn query instead (``viewer_live.draw_click``)."""
        xy = self.map_point(event.ray_origin, event.ray_direction)
        if xy is None:
            return
        if bool(self.live.draw.value):
            draw_click(self, xy)
            return
        ref = self.reference_at(xy)
        if ref is not None:
            self.select_reference(ref)

    def current_query(self) -> int | None:
        return self.order[self.position] if self.order else None

    def query_image(self, qv: QueryView) -> np.ndarray:
        """The shown query's image: a live query's own pixels, else the dataset's file."""
        if self.override is not None and self.override[0] is qv and self.override[1] is not None:
            return self.override[1]
        return self.view.texture(self.texture).texture.load_image(qv.query)

    # ------------------------------------------------------------------ drawing
    def _draw_map(self) -> None:
        """The texture's static layers: mosaic, coverage and every reference footprint."""
        tv = self.view.texture(self.texture)
        mosaic = build_mosaic(tv.texture, MosaicConf(max_side=self.conf.map_side, tile=8192))
        scene = self.server.scene
        self.mosaic_layer = add_map_image(scene, self.frame, "/map/mosaic", gray_to_rgb(display_levels(mosaic.image)[::-1]), mosaic.scale,
                                      mosaic.origin, -0.01, format="jpeg", jpeg_quality=85)
        self.mosaic_layer.on_click(self.on_map_click)
        cov = build_coverage(tv.texture, MosaicConf())
        self.coverage_layer = add_map_image(scene, self.frame, "/map/coverage", cov.colors()[::-1], cov.scale, cov.origin, 0.0,
                                        format="png", visible=self.mode == "coverage")
        self.coverage_layer.on_click(self.on_map_click)
        stats = cov.stats()
        self.panel.coverage_info.content = coverage_text(self.texture, len(tv.texture.database), stats)
        self.coverage_stats = stats
        self._lines("/map/references", tv.ref_footprints, (175, 200, 230), 0.001, 1.0)

    def _render(self) -> None:
        t0 = time.perf_counter()
        with self.lock, self.server.atomic():
            self._render_query()
        self.last_update_ms = 1000 * (time.perf_counter() - t0)

    def _render_query(self) -> None:
        """The current query: map layers, labels, info text and the contact sheet, then the selection."""
        tv = self.view.texture(self.texture)
        scene, size = self.server.scene, tv.texture.image_size
        qi = self.current_query()
        self.coverage_layer.visible = self.mode == "coverage"
        self.panel.coverage_info.visible = self.mode == "coverage"
        self.shown = {"texture": self.texture, "method": self.method, "mode": self.mode, "query": None, "position": self.position,
                      "queries": len(self.order), "candidates": [], "reference": self.reference}
        scatter = self.mode == "distance vs overlap"
        if not scatter:
            scene.add_frame("/map/scatter", show_axes=False, visible=False)
        if qi is None and self.override is None:
            if scatter:
                render_scatter(self, None)
            self.panel.info.content = no_query_text(self.texture, self.method, self.failures_only)
            for name in QUERY_NODES:
                scene.add_frame(name, show_axes=False, visible=False)
            for j in range(self.conf.labels):  # no query: no candidate labels, no thumbnails
                scene.add_label(f"/map/labels/rank_{j + 1}", "", visible=False)
            self.panel.sheet.visible = False
            self.shown["thumbnails"] = 0
            hide(self)
            return
        self.panel.sheet.visible = True
        qv = self.override[0] if self.override is not None else self.view.query_view(self.method, self.texture, qi)
        self.shown.update(query=qv.query, sequence=qv.sequence, index=qv.index, override=self.override is not None,
                          estimate=None if qv.estimated_pose is None else qv.estimated_pose.tolist(), candidates=[tv.texture.database.paths[int(r)] for r in qv.ranked],
                          overlaps=[float(o) for o in qv.overlaps], recall=qv.recall, failure=qv.failure)
        retrieval = self.mode in ("retrieval", "compare")
        k = len(qv.ranked)
        # Map layers: candidates (worst drawn first so the best lie on top), missed, query, poses.
        order = np.argsort(np.nan_to_num(qv.overlaps, nan=0.0), kind="stable")
        self._lines("/map/candidates", tv.ref_footprints[qv.ranked[order]], overlap_colors(qv.overlaps[order]), 0.002, 2.5, retrieval)
        self._lines("/map/missed", tv.ref_footprints[qv.missed], MISSED_COLOR, 0.0015, 1.5, retrieval)
        qfp = footprints(qv.true_pose, size) if qv.true_pose is not None else np.zeros((0, 4, 2))
        self._lines("/map/query", qfp, QUERY_COLOR, 0.004, 4.0, self.mode != "coverage")
        efp = footprints(qv.estimated_pose, size) if qv.estimated_pose is not None else np.zeros((0, 4, 2))
        self._lines("/map/estimate", efp, ESTIMATE_COLOR, 0.003, 2.5, retrieval)
        for j in range(self.conf.labels):
            name = f"/map/labels/rank_{j + 1}"
            if retrieval and j < k:
                c = tv.ref_centres[qv.ranked[j]]
                scene.add_label(name, f"#{j + 1} {overlap_text(qv.overlaps[j])}", position=tuple(self.world(c, 0.01)), font_screen_scale=0.8, anchor="center-center")
            else:
                scene.add_label(name, "", visible=False)
        self.panel.info.content = query_text(qv, self.position, len(self.order)) if self.override is None else query_text(qv, 0, 1)
        # Panel: query image and thumbnails with the shared region outlined (green).
        w = self.conf.thumb_width
        qimg = self.query_image(qv)
        thumbs = [draw_region(qimg, np.zeros((0, 2)), w, "query", color=(0, 200, 255))]
        for j in range(min(self.conf.thumbnails - 1, k)):
            r = int(qv.ranked[j])
            region = region_in_image(tv.texture.database.poses[r], qv.true_pose, size) if qv.true_pose is not None else np.zeros((0, 2))
            thumbs.append(draw_region(tv.texture.load_image(tv.texture.database.paths[r]), region, w,
                                      f"#{j + 1} o={overlap_text(qv.overlaps[j])} d={qv.distances[j]:.3g}"))
        self.panel.sheet.image = contact_sheet(thumbs, columns=2)
        self.shown["thumbnails"] = len(thumbs) - 1
        render_selection(self, qv, qimg)
        render_inspect(self, qv)
        if scatter:
            render_scatter(self, qv)

    # ------------------------------------------------------------------ lifetime
    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    def stop(self) -> None:
        self.player.stop()
        self.matches.stop_warming()
        self.server.stop()

