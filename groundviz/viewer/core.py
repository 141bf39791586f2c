"""The web viewer (Viser): pick texture, method and query; see the map, the candidates and the truth.

``Viewer`` owns the server, the state (``ViewerState``: its ``shown`` dict says what the server
shows now, for tests and scripts) and four panels, each drawing its part of the scene and panel:

- ``MapPanel``: the mosaic, coverage and footprints; the query, its candidates shaded by true
  overlap, the missed references, the estimated and true pose; the choices and the contact sheet;
- ``DebugPanel``: the selected reference, both footprints, their intersection and o(q, r);
- ``InspectPanel``: compare A / B, the matches behind the pose, the replay of a sequence;
- ``LivePanel``: distance against overlap (a click on a point opens its pair in overlap debug)
  and the live query of an uploaded, picked or drawn image.

The viewer only reads what the core wrote (``groundviz.data``) and never recomputes retrievals.
Clicking the map selects the reference under the pointer (nearest centre among those covering
it); with *Draw on the map* on, two clicks draw a query instead. The texture's reference keypoints
load in a background thread (``MatchCache.warm_in_background``).
"""
from __future__ import annotations

import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np

from groundret.errors import InputError

from groundviz.compare import ALL, COMPARE_FILTERS, filter_values, order_inspect
from groundviz.data import QueryView, ViewData
from groundviz.viewer.debug_panel import DebugPanel
from groundviz.viewer.inspect_panel import InspectPanel
from groundviz.viewer.live_panel import LivePanel
from groundviz.viewer.map_panel import SORTS, MapPanel, sort_label
from groundviz.viewer.scene import MapFrame, place_overview, reference_at
from groundviz.viewer.state import MODES, Context, ViewerConf, ViewerState

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import ClientHandle, SceneNodePointerEvent


class Viewer:
    """The app: the server, the state and the panels; every state change goes through it."""

    def __init__(self, view: ViewData, host: str = "127.0.0.1", port: int = 8080, conf: ViewerConf = ViewerConf()) -> None:
        import viser

        self.view, self.conf = view, conf
        self.textures = view.texture_names()
        if not self.textures:
            raise InputError(None, "no texture has retrievals")
        names = list(view.methods)
        self.state = ViewerState(texture=self.textures[0], method=names[0], method_b=names[1] if len(names) > 1 else names[0])
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+y")
        self.ctx = Context(view, conf, self.server, self.state)
        self.lock, self.matches = self.ctx.lock, self.ctx.matches
        self.last_update_ms = math.nan
        self._camera_worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="groundviz-detail")
        self._camera_lock, self._camera_waiting = threading.Lock(), set()
        gui = self.server.gui
        self.map = MapPanel(self.ctx, gui, self.textures, names)
        self.debug = DebugPanel(self.ctx, gui)
        self.inspect = InspectPanel(self.ctx, self, gui, names)
        self.live = LivePanel(self.ctx, self, gui)
        self.player = self.inspect.player
        self.map.on_click = self.on_map_click
        self._connect()
        self.server.on_client_connect(self.on_connect)
        self.server.on_client_disconnect(lambda client: self.map.forget(client.client_id))
        self.set_texture(self.state.texture)

    def _connect(self) -> None:
        m, i = self.map, self.inspect
        m.texture.on_update(lambda _: self.set_texture(m.texture.value))
        m.method.on_update(lambda _: self.set_method(m.method.value))
        m.mode.on_update(lambda _: self.set_mode(m.mode.value))
        m.sort.on_update(lambda _: self.set_order(sort=SORTS[m.sort.value]))
        m.failures.on_update(lambda _: self.set_order(failures_only=bool(m.failures.value)))
        m.query.on_update(lambda _: self.set_position(int(m.query.value)))
        self.debug.reference.on_update(lambda _: self.select_reference(int(self.debug.reference.value), from_gui=True))
        i.method_b.on_update(lambda _: self.set_method_b(i.method_b.value))
        i.compare.on_update(lambda _: self.set_order(compare=COMPARE_FILTERS[i.compare.value]))
        i.sequence.on_update(lambda _: self.set_order(sequence=i.sequence.value))
        i.reason.on_update(lambda _: self.set_order(reason=i.reason.value))
        i.play.on_click(lambda _: self.play())
        i.pause.on_click(lambda _: self.pause())
        i.speed.on_update(lambda _: self.set_speed(float(i.speed.value)))

    @property
    def shown(self) -> dict:
        """What the server shows now: texture, method, mode, query, candidates, selected reference, ..."""
        return self.state.shown

    def world(self, xy: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Map px (..., 2) -> world (..., 3)."""
        return self.ctx.world(xy, z)

    def on_connect(self, client: ClientHandle) -> None:
        """A new browser page: its camera over the whole map; its moves bring the map's detail
        where it looks (in a worker thread, one move after another)."""
        place_overview(client.camera, self.state.frame, self.ctx.texture_view.ref_footprints)
        client.camera.on_update(lambda _: self._camera_moved(client))

    def _camera_moved(self, client: ClientHandle) -> None:
        """Queue one detail update for ``client`` unless one is already waiting (it reads the
        camera when it runs, so a drag's many messages cost one update, or two)."""
        with self._camera_lock:
            if client.client_id in self._camera_waiting:
                return
            self._camera_waiting.add(client.client_id)
        self._camera_worker.submit(self._follow_camera, client)

    def _follow_camera(self, client: ClientHandle) -> None:
        with self._camera_lock:
            self._camera_waiting.discard(client.client_id)
        self.map.on_camera(client)

    # ------------------------------------------------------------------ state changes
    def set_texture(self, name: str) -> None:
        with self.lock:
            if name not in self.textures:
                raise ValueError(f"unknown texture {name!r}")
            s = self.state
            s.texture = name
            tv = self.ctx.texture_view
            s.frame = MapFrame.around(tv.ref_footprints, self.conf.world_size)
            s.reference = s.draw_centre = None
            s.sequence_filter = s.reason_filter = ALL
            seqs, reasons = filter_values(self.ctx.table())
            self.inspect.sequence.options, self.inspect.reason.options = seqs, reasons
            self.inspect.sequence.value = self.inspect.reason.value = ALL
            self.debug.reference.max = len(tv.texture.database) - 1
            self.live.source.options = ["database", *dict.fromkeys(q for q, _ in tv.queries)]
            self.map.draw_map()
            self.ctx.warm_keypoints()
            self.ctx.overview()
            if self.map.texture.value != name:
                self.map.texture.value = name
            self.set_order()

    def set_method(self, name: str) -> None:
        with self.lock:
            if name not in self.view.methods:
                raise ValueError(f"unknown method {name!r}")
            self.state.method = name
            if self.map.method.value != name:  # called from code: the control follows
                self.map.method.value = name
            self.ctx.warm_keypoints()
            self.set_order()

    def set_mode(self, mode: str) -> None:
        with self.lock:
            if mode not in MODES:
                raise ValueError(f"unknown mode {mode!r}")
            self.state.mode = mode
            if self.map.mode.value != mode:
                self.map.mode.value = mode
            if mode == "distance vs overlap":
                self.ctx.overview(self.live.scatter_rect())
            elif mode != "overlap debug":
                self.ctx.overview()
            self.render()

    def set_method_b(self, name: str) -> None:
        """Method B of the compare view (its filter and the recall difference follow it)."""
        with self.lock:
            if name not in self.view.methods:
                raise ValueError(f"unknown method {name!r}")
            self.state.method_b = name
            if self.inspect.method_b.value != name:
                self.inspect.method_b.value = name
            self.set_order()

    def play(self) -> None:
        self.player.start()

    def pause(self) -> None:
        self.player.stop()
        self.render()

    def set_speed(self, speed: float) -> None:
        self.player.speed = max(0.1, float(speed))

    def set_order(self, sort: str | None = None, failures_only: bool | None = None, compare: str | None = None,
                  sequence: str | None = None, reason: str | None = None) -> None:
        """Re-filter and re-sort the queries of the current texture and method; show the first."""
        with self.lock:
            s, m = self.state, self.map
            if sort is not None:
                s.sort = sort
            if failures_only is not None:
                s.failures_only = failures_only
            for name, value in (("compare_filter", compare), ("sequence_filter", sequence), ("reason_filter", reason)):
                if value is not None:
                    setattr(s, name, value)
            # Keep the controls in step when called from code (their on_update re-enters harmlessly).
            label = sort_label(s.sort)
            if m.sort.value != label:
                m.sort.value = label
            if bool(m.failures.value) != s.failures_only:
                m.failures.value = s.failures_only
            for handle, value in ((self.inspect.sequence, s.sequence_filter), (self.inspect.reason, s.reason_filter)):
                if handle.value != value and value in handle.options:
                    handle.value = value
            s.order = order_inspect(self.ctx.table(), s.sort, s.failures_only, s.compare_filter, s.sequence_filter, s.reason_filter)
            m.query.max = max(len(s.order) - 1, 1)
            m.query.disabled = len(s.order) <= 1
            s.position, s.override = 0, None
            if m.query.value != 0:
                m.query.value = 0  # fires set_position
            self.render()

    def set_position(self, position: int) -> None:
        """Show the query at ``position`` of the current order."""
        with self.lock:
            s = self.state
            s.position = int(np.clip(position, 0, max(len(s.order) - 1, 0)))
            if int(self.map.query.value) != s.position:  # called from code: the slider follows
                self.map.query.value = s.position
            s.override = None
            if s.mode == "overlap debug":
                s.reference = None  # follow the new query's top candidate
            self.render()

    def select_reference(self, index: int, from_gui: bool = False) -> None:
        """Select a reference (click or number box): in retrieval mode it is outlined; the
        overlap-debug view compares it with the current query."""
        with self.lock:
            n = len(self.ctx.texture_view.texture.database)
            if not 0 <= index < n or index == self.state.reference:
                return
            self.state.reference = index
            if not from_gui and int(self.debug.reference.value) != index:
                self.debug.reference.value = index
            self.render()

    def on_map_click(self, event: SceneNodePointerEvent) -> None:
        """A click on the map (ray in world units): select the reference under it, if any; with
        *Draw on the map* on, a corner of the drawn query instead."""
        xy = self.state.frame.map_point(event.ray_origin, event.ray_direction)
        if xy is None:
            return
        if bool(self.live.draw.value):
            self.live.draw_click(xy)
            return
        ref = reference_at(self.ctx.texture_view, xy)
        if ref is not None:
            self.select_reference(ref)

    # ------------------------------------------------------------------ drawing
    def render(self) -> None:
        """Redraw the current query in every panel, in one atomic update of the scene."""
        t0 = time.perf_counter()
        with self.lock, self.server.atomic():
            self._render_query()
        self.last_update_ms = 1000 * (time.perf_counter() - t0)

    def _render_query(self) -> None:
        s, tv = self.state, self.ctx.texture_view
        qi = s.current_query()
        self.map.show_coverage(s.mode == "coverage")
        s.shown = {"texture": s.texture, "method": s.method, "mode": s.mode, "query": None, "position": s.position,
                   "queries": len(s.order), "candidates": [], "reference": s.reference}
        scatter = s.mode == "distance vs overlap"
        if not scatter:
            self.ctx.hide(["/map/scatter"])
        if qi is None and s.override is None:
            if scatter:
                self.live.render_scatter(None)
            self.map.render_empty()
            self.inspect.hide()
            return
        qv: QueryView = s.override[0] if s.override is not None else self.view.query_view(s.method, s.texture, qi)
        s.shown.update(query=qv.query, sequence=qv.sequence, index=qv.index, override=s.override is not None,
                       estimate=None if qv.estimated_pose is None else qv.estimated_pose.tolist(),
                       candidates=[tv.texture.database.paths[int(r)] for r in qv.ranked],
                       overlaps=[float(o) for o in qv.overlaps], recall=qv.recall, failure=qv.failure)
        qimg = self.map.render(qv)
        self.debug.render(qv, qimg)
        self.inspect.render(qv)
        if scatter:
            self.live.render_scatter(qv)

    # ------------------------------------------------------------------ lifetime
    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    def stop(self) -> None:
        self.player.stop()
        self.matches.stop_warming()
        self._camera_worker.shutdown(wait=False, cancel_futures=True)
        self.server.stop()
