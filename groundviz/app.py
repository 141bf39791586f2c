"""The web viewer (Viser): pick texture, method and query; see the map, the candidates and the truth.

``groundviz serve DATA --retrievals FILE [--retrievals FILE2 | a.tsv,b.tsv] [--localization DIR]``

All state lives in one ``Viewer`` object; its ``shown`` dict says what the server shows now
(texture, method, query, candidates, selected reference), for tests and scripts. The
viewer only reads what the core wrote (``groundviz.data``) and never recomputes
retrievals. World frame: map pixel (x, y) -> ((x - cx) s, -(y - cy) s, z), so that with
+y up on screen the map looks as its images do (y down).

Modes: ``retrieval`` (query footprint, top-k shaded by true overlap, missed references,
estimated/true pose, thumbnails with the shared region outlined in green), ``overlap debug``
(any query and reference: both footprints, their intersection polygon, the overlap, the two
images with the shared region marked) and ``coverage`` (references per floor point, gaps red).
Clicking the map selects the reference under the pointer (nearest centre among those covering it).
"""
from __future__ import annotations

import argparse
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundret.errors import InputError
from groundret.geometry.overlap import footprints, pair_overlap

from groundviz.data import ViewData, load_view_data, order_queries, region_in_image, split_paths
from groundviz.mosaic import MosaicConf, build_coverage, build_mosaic

MODES = ("retrieval", "overlap debug", "coverage")
SORTS = {"file order": "file", "recall (worst first)": "recall", "localization error (worst first)": "error"}


@dataclass(frozen=True)
class ViewerConf:
    thumbnails: int = 6          # candidate thumbnails in the panel
    thumb_width: int = 200       # px, one thumbnail of the contact sheet
    labels: int = 5              # candidates labelled on the map
    map_side: int = 2048         # px, longest side of the mosaic sent to the browser
    world_size: float = 10.0     # the map's longest side in world units


def _rgb(gray: np.ndarray) -> np.ndarray:
    return np.repeat(gray[..., None], 3, axis=2)


def draw_region(image: np.ndarray, region: np.ndarray, width: int, caption: str | None = None,
                color: tuple[int, int, int] = (0, 220, 0)) -> np.ndarray:
    """(H, W) gray -> (h, width, 3) RGB thumbnail with ``region`` (V, 2 image px) outlined, a caption bar below."""
    import cv2

    f = width / image.shape[1]
    small = cv2.resize(image, (width, max(1, round(image.shape[0] * f))), interpolation=cv2.INTER_AREA)
    out = _rgb(small)
    if len(region) >= 3:
        pts = np.round(region * f * 8).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, color, thickness=max(2, width // 90), lineType=cv2.LINE_AA, shift=3)
    if caption:
        bar = np.full((max(18, width // 9), width, 3), 30, np.uint8)
        scale = bar.shape[0] / 36
        (tw, _), _ = cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        scale *= min(1.0, (width - 8) / max(tw, 1))  # the caption always fits
        cv2.putText(bar, caption, (4, bar.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, scale, (240, 240, 240), 1, cv2.LINE_AA)
        out = np.concatenate([out, bar], axis=0)
    return out


def contact_sheet(images: list[np.ndarray], columns: int = 2, gap: int = 4) -> np.ndarray:
    """Equal-width RGB thumbnails -> one (H, W, 3) grid, row-major, on a white background."""
    h = max(im.shape[0] for im in images)
    w = images[0].shape[1]
    rows = -(-len(images) // columns)
    out = np.full((rows * (h + gap) - gap, columns * (w + gap) - gap, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, columns)
        out[r * (h + gap):r * (h + gap) + im.shape[0], c * (w + gap):c * (w + gap) + im.shape[1]] = im
    return out


def srgb_to_linear(colors) -> np.ndarray:
    """Viser's line colours are taken as linear and shown sRGB-encoded: pre-compensate so
    (255, 64, 38) is seen as (255, 64, 38), not as a pastel."""
    c = np.asarray(colors, dtype=np.float64) / 255.0
    return np.round(255.0 * c ** 2.2).astype(np.uint8)


def display_levels(gray: np.ndarray) -> np.ndarray:
    """Stretch the floor's gray levels into [25, 185]: contrast, and dark enough for coloured lines to stand out."""
    valid = gray[gray > 0]
    if valid.size == 0:
        return gray
    lo, hi = np.percentile(valid, [1, 99])
    out = 25 + (gray.astype(np.float32) - lo) * (160.0 / max(hi - lo, 1.0))
    return np.where(gray > 0, np.clip(out, 0, 255), 0).astype(np.uint8)


def overlap_rgb(o: float) -> tuple[int, int, int]:
    from groundviz.recording import overlap_colors

    return tuple(int(v) for v in overlap_colors(np.array([o]))[0])


class Viewer:
    """The app: server, GUI handles and every piece of state (texture, method, order, query, mode, reference)."""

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
        self._tables: dict[tuple[str, str], list[dict]] = {}
        self._frame = (np.zeros(2), 1.0)
        self._build_gui()
        self.server.on_client_connect(self._on_connect)
        self.set_texture(self.texture)

    # ------------------------------------------------------------------ geometry
    def world(self, xy: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Map px (..., 2) -> world (..., 3)."""
        c, s = self._frame
        xy = np.asarray(xy, dtype=np.float64)
        return np.concatenate([(xy[..., :1] - c[0]) * s, -(xy[..., 1:2] - c[1]) * s, np.full(xy.shape[:-1] + (1,), z)], axis=-1)

    def map_point(self, origin, direction) -> np.ndarray | None:
        """Map px where a click ray meets the map plane z = 0."""
        o, d = np.asarray(origin, float), np.asarray(direction, float)
        if abs(d[2]) < 1e-12:
            return None
        t = -o[2] / d[2]
        p = o + t * d
        c, s = self._frame
        return np.array([p[0] / s + c[0], -p[1] / s + c[1]])

    def reference_at(self, xy: np.ndarray) -> int | None:
        """The reference whose footprint holds map point ``xy`` and whose centre is nearest."""
        tv = self.view.texture(self.texture)
        fp = tv.ref_footprints
        edges = np.roll(fp, -1, axis=1) - fp
        rel = xy[None, None, :] - fp
        cross = edges[..., 0] * rel[..., 1] - edges[..., 1] * rel[..., 0]
        inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
        if not inside.any():
            return None
        idx = np.flatnonzero(inside)
        return int(idx[np.argmin(np.hypot(*(tv.ref_centres[idx] - xy).T))])

    def _segments(self, quads: np.ndarray, z: float) -> np.ndarray:
        """(N, 4, 2) footprints -> (4N, 2, 3) line segments."""
        quads = np.asarray(quads).reshape(-1, 4, 2)
        a = self.world(quads, z)
        b = np.roll(a, -1, axis=1)
        return np.stack([a, b], axis=2).reshape(-1, 2, 3)

    def _lines(self, name: str, quads: np.ndarray, colors, z: float, width: float = 2.0, visible: bool = True):
        quads = np.asarray(quads).reshape(-1, 4, 2)
        if len(quads) == 0:
            quads = np.zeros((1, 4, 2)) + self._frame[0]  # a degenerate placeholder keeps the node
            visible = False
        seg = self._segments(quads, z)
        colors = srgb_to_linear(colors)
        if colors.ndim == 2:  # one colour per footprint
            colors = np.repeat(colors, 4, axis=0)[:, None, :].repeat(2, axis=1)
        return self.server.scene.add_line_segments(name, seg, colors if colors.ndim == 3 else tuple(int(c) for c in colors),
                                                   thickness=width, thickness_units="screen", visible=visible)

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.h_texture = gui.add_dropdown("Texture", self.textures, initial_value=self.textures[0])
        self.h_method = gui.add_dropdown("Method", list(self.view.methods), initial_value=next(iter(self.view.methods)))
        self.h_mode = gui.add_dropdown("View", list(MODES), initial_value=MODES[0])
        self.h_sort = gui.add_dropdown("Sort", list(SORTS), initial_value="file order")
        self.h_failures = gui.add_checkbox("Failures only", False)
        self.h_query = gui.add_slider("Query", min=0, max=1, step=1, initial_value=0)
        self.h_info = gui.add_markdown("")
        self.h_legend = gui.add_markdown(
            "<small>map: <b style='color:#00c8ff'>query</b> · candidates by true overlap "
            "<b style='color:#ff2626'>0</b>→<b style='color:#e6e626'>0.5</b>→<b style='color:#26ff26'>1</b> · "
            "<b style='color:#e600e6'>missed</b> · <b style='color:#ff8c00'>estimate</b> · "
            "<b style='color:#aaaaaa'>selected</b>; click a footprint to select it</small>")
        with gui.add_folder("Query and candidates"):
            # One contact sheet: the query, then its top candidates, each with the shared region outlined.
            self.h_sheet = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="query and top candidates (shared region in green)", format="jpeg", jpeg_quality=90)
        with gui.add_folder("Overlap debug", expand_by_default=False) as self.h_debug_folder:
            self.h_reference = gui.add_number("Reference", 0, min=0, step=1)
            self.h_debug_info = gui.add_markdown("")
            self.h_debug_query = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="query: shared region", format="jpeg")
            self.h_debug_ref = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="reference: shared region", format="jpeg")
        self.h_coverage_info = gui.add_markdown("", visible=False)

        self.h_texture.on_update(lambda _: self.set_texture(self.h_texture.value))
        self.h_method.on_update(lambda _: self.set_method(self.h_method.value))
        self.h_mode.on_update(lambda _: self.set_mode(self.h_mode.value))
        self.h_sort.on_update(lambda _: self.set_order(sort=SORTS[self.h_sort.value]))
        self.h_failures.on_update(lambda _: self.set_order(failures_only=bool(self.h_failures.value)))
        self.h_query.on_update(lambda _: self.set_position(int(self.h_query.value)))
        self.h_reference.on_update(lambda _: self.select_reference(int(self.h_reference.value), from_gui=True))

    def _on_connect(self, client) -> None:
        self._place_camera(client.camera)

    def _place_camera(self, camera) -> None:
        """Top-down, the map filling the view left of the control panel."""
        tv = self.view.texture(self.texture)
        lo, hi = tv.ref_footprints.reshape(-1, 2).min(0), tv.ref_footprints.reshape(-1, 2).max(0)
        w, h = (hi - lo) * self._frame[1]
        visible = max(h / 0.88, w / 1.08)  # world units seen top to bottom (wide windows, panel on the right)
        dist = visible / 2 / math.tan(float(getattr(camera, "fov", 1.32)) / 2)
        shift = 0.17 * visible  # the panel covers the right of the window: move the map left
        camera.up_direction = (0.0, 1.0, 0.0)
        camera.position = (shift, 0.0, float(dist))
        camera.look_at = (shift, 0.0, 0.0)

    def _focus(self, xy: np.ndarray, span_px: float) -> None:
        """Every client's camera over map point ``xy``, ``span_px`` map px seen top to bottom."""
        visible = span_px * self._frame[1]
        for client in self.server.get_clients().values():
            cam = client.camera
            dist = visible / 2 / math.tan(float(getattr(cam, "fov", 1.32)) / 2)
            x, y, _ = self.world(np.asarray(xy, dtype=np.float64))
            shift = 0.17 * visible
            cam.up_direction = (0.0, 1.0, 0.0)
            cam.position = (float(x + shift), float(y), float(dist))
            cam.look_at = (float(x + shift), float(y), 0.0)

    # ------------------------------------------------------------------ state changes
    def set_texture(self, name: str) -> None:
        with self.lock:
            if name not in self.textures:
                raise ValueError(f"unknown texture {name!r}")
            self.texture = name
            tv = self.view.texture(name)
            lo, hi = tv.ref_footprints.reshape(-1, 2).min(0), tv.ref_footprints.reshape(-1, 2).max(0)
            self._frame = ((lo + hi) / 2, self.conf.world_size / float(max(hi - lo)))
            self.reference = None
            self.h_reference.max = len(tv.texture.database) - 1
            self._draw_map()
            for client in self.server.get_clients().values():
                self._place_camera(client.camera)
            if self.h_texture.value != name:
                self.h_texture.value = name
            self.set_order()

    def set_method(self, name: str) -> None:
        with self.lock:
            if name not in self.view.methods:
                raise ValueError(f"unknown method {name!r}")
            self.method = name
            self.set_order()

    def set_mode(self, mode: str) -> None:
        with self.lock:
            if mode not in MODES:
                raise ValueError(f"unknown mode {mode!r}")
            self.mode = mode
            if self.h_mode.value != mode:
                self.h_mode.value = mode
            if mode != "overlap debug":
                for client in self.server.get_clients().values():
                    self._place_camera(client.camera)
            self._render()

    def table(self) -> list[dict]:
        key = (self.method, self.texture)
        if key not in self._tables:
            self._tables[key] = self.view.query_table(self.method, self.texture)
        return self._tables[key]

    def set_order(self, sort: str | None = None, failures_only: bool | None = None) -> None:
        """Re-filter and re-sort the queries of the current texture and method; show the first."""
        with self.lock:
            if sort is not None:
                self.sort = sort
            if failures_only is not None:
                self.failures_only = failures_only
            # Keep the controls in step when called from code (their on_update re-enters harmlessly).
            label = next(k for k, v in SORTS.items() if v == self.sort)
            if self.h_sort.value != label:
                self.h_sort.value = label
            if bool(self.h_failures.value) != self.failures_only:
                self.h_failures.value = self.failures_only
            self.order = order_queries(self.table(), self.sort, self.failures_only)
            self.h_query.max = max(len(self.order) - 1, 1)
            self.h_query.disabled = len(self.order) <= 1
            self.position = 0
            if self.h_query.value != 0:
                self.h_query.value = 0  # fires set_position
            self._render()

    def set_position(self, position: int) -> None:
        """Show the query at ``position`` of the current order."""
        with self.lock:
            self.position = int(np.clip(position, 0, max(len(self.order) - 1, 0)))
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
            if not from_gui and int(self.h_reference.value) != index:
                self.h_reference.value = index
            self._render()

    # ------------------------------------------------------------------ drawing
    def _draw_map(self) -> None:
        tv = self.view.texture(self.texture)
        mosaic = build_mosaic(tv.texture, MosaicConf(max_side=self.conf.map_side, tile=8192))
        scene = self.server.scene
        h, w = mosaic.image.shape
        centre = mosaic.origin + np.array([w, h]) / mosaic.scale / 2
        s = self._frame[1]
        self.h_mosaic = scene.add_image("/map/mosaic", _rgb(display_levels(mosaic.image)[::-1]), w / mosaic.scale * s, h / mosaic.scale * s,
                                        format="jpeg", jpeg_quality=85, position=tuple(self.world(centre, -0.01)))
        self.h_mosaic.on_click(self._on_map_click)
        cov = build_coverage(tv.texture, MosaicConf())
        ch, cw = cov.count.shape
        ccentre = cov.origin + np.array([cw, ch]) / cov.scale / 2
        self.h_coverage = scene.add_image("/map/coverage", cov.colors()[::-1], cw / cov.scale * s, ch / cov.scale * s, format="png",
                                          position=tuple(self.world(ccentre, 0.0)), visible=self.mode == "coverage")
        self.h_coverage.on_click(self._on_map_click)
        stats = cov.stats()
        self.h_coverage_info.content = (f"**Coverage of {self.texture}**: {len(tv.texture.database)} references, mean "
                                        f"{stats['mean_coverage']:.2f} per floor point (max {stats['max_coverage']}); "
                                        f"gaps (red) {100 * stats['gap_fraction']:.1f}% of the map's hull.  \n"
                                        "<small>references per point: <b style='color:#440154'>1</b> → "
                                        "<b style='color:#21918c'>half</b> → <b style='color:#c8b400'>max</b>; "
                                        "<b style='color:#e61e1e'>red: no reference</b></small>")
        self._coverage_stats = stats
        self._lines("/map/references", tv.ref_footprints, (175, 200, 230), 0.001, 1.0)

    def _on_map_click(self, event) -> None:
        xy = self.map_point(event.ray_origin, event.ray_direction)
        if xy is None:
            return
        ref = self.reference_at(xy)
        if ref is not None:
            self.select_reference(ref)

    def current_query(self) -> int | None:
        return self.order[self.position] if self.order else None

    def _render(self) -> None:
        t0 = time.perf_counter()
        with self.lock, self.server.atomic():
            self._render_inner()
        self.last_update_ms = 1000 * (time.perf_counter() - t0)

    def _render_inner(self) -> None:
        from groundviz.recording import ESTIMATE_COLOR, MISSED_COLOR, QUERY_COLOR, overlap_colors

        tv = self.view.texture(self.texture)
        scene, size = self.server.scene, tv.texture.image_size
        qi = self.current_query()
        self.h_coverage.visible = self.mode == "coverage"
        self.h_coverage_info.visible = self.mode == "coverage"
        self.shown = {"texture": self.texture, "method": self.method, "mode": self.mode, "query": None, "position": self.position,
                      "queries": len(self.order), "candidates": [], "reference": self.reference}
        if qi is None:
            self.h_info.content = f"**{self.texture}** / {self.method}: no query to show" + (" (no failures)" if self.failures_only else "")
            for name in ("/map/query", "/map/candidates", "/map/missed", "/map/estimate", "/map/truth", "/map/selected", "/map/intersection"):
                scene.add_frame(name, show_axes=False, visible=False)
            return
        qv = self.view.query_view(self.method, self.texture, qi)
        self.shown.update(query=qv.query, sequence=qv.sequence, index=qi, candidates=[tv.texture.database.paths[int(r)] for r in qv.ranked],
                          overlaps=[float(o) for o in qv.overlaps], recall=qv.recall, failure=qv.failure)
        retrieval = self.mode == "retrieval"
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
                scene.add_label(name, f"#{j + 1} {qv.overlaps[j]:.2f}", position=tuple(self.world(c, 0.01)), font_screen_scale=0.8, anchor="center-center")
            else:
                scene.add_label(name, "", visible=False)
        # Info text.
        loc = qv.localization
        loc_text = ("no localization" if loc is None else
                    f"localization {'ok' if loc.success else 'FAILED'}: {loc.translation_error_mm:.2f} mm, {loc.rotation_error_deg:.2f} deg"
                    if loc.has_pose or math.isfinite(loc.translation_error_mm) else "localization: no pose found")
        recall = "n/a" if not math.isfinite(qv.recall) else f"{qv.recall:.2f}"
        self.h_info.content = (f"**{qv.query}** ({qv.sequence}), {self.position + 1} of {len(self.order)}  \n"
                               f"recall@{k} {recall}{'  **RETRIEVAL FAILURE**' if qv.failure else ''}; "
                               f"{int(np.sum(qv.overlaps > 0))} of top-{k} overlap, {len(qv.missed)} missed  \n{loc_text}")
        # Panel: query image and thumbnails with the shared region outlined (green).
        w = self.conf.thumb_width
        qimg = tv.texture.load_image(qv.query)
        thumbs = [draw_region(qimg, np.zeros((0, 2)), w, "query", color=(0, 200, 255))]
        for j in range(min(self.conf.thumbnails - 1, k)):
            r = int(qv.ranked[j])
            region = region_in_image(tv.texture.database.poses[r], qv.true_pose, size) if qv.true_pose is not None else np.zeros((0, 2))
            thumbs.append(draw_region(tv.texture.load_image(tv.texture.database.paths[r]), region, w,
                                      f"#{j + 1} o={qv.overlaps[j]:.2f} d={qv.distances[j]:.3g}"))
        self.h_sheet.image = contact_sheet(thumbs, columns=2)
        self.shown["thumbnails"] = len(thumbs) - 1
        self._render_selection(qv, qimg)

    def _render_selection(self, qv, qimg: np.ndarray) -> None:
        """The selected reference: outlined on the map; in overlap-debug mode both footprints,
        their intersection polygon, the overlap number and the two images with the shared region."""
        tv = self.view.texture(self.texture)
        size = tv.texture.image_size
        debug = self.mode == "overlap debug"
        ref = self.reference
        if ref is None and debug and len(qv.ranked):
            ref = self.reference = int(qv.ranked[0])
            self.h_reference.value = ref
        self.shown["reference"] = ref
        if ref is None:
            self._lines("/map/selected", np.zeros((0, 4, 2)), (0, 255, 255), 0.005, 3.0, False)
            self._lines("/map/intersection", np.zeros((0, 4, 2)), (0, 255, 0), 0.006, 3.0, False)
            self.h_debug_info.content = "Click a footprint on the map or type a reference index."
            return
        rpose = tv.texture.database.poses[ref]
        self._lines("/map/selected", footprints(rpose, size), (255, 255, 255), 0.005, 3.5, self.mode != "coverage")
        if qv.true_pose is None:
            self.h_debug_info.content = f"reference {ref}: {tv.texture.database.paths[ref]} (the query has no true pose)"
            return
        from groundret.geometry.overlap import intersection_polygon

        poly = intersection_polygon(qv.true_pose, rpose, size)
        o = float(pair_overlap(footprints(qv.true_pose, size), footprints(rpose, size))[0])
        self.shown["debug_overlap"] = o
        self.shown["intersection_vertices"] = len(poly)
        if len(poly) >= 3:
            a = self.world(poly, 0.006)
            self.server.scene.add_line_segments("/map/intersection", np.stack([a, np.roll(a, -1, axis=0)], axis=1), (0, 230, 0),
                                                 thickness=4.0, thickness_units="screen", visible=debug)
        else:
            self._lines("/map/intersection", np.zeros((0, 4, 2)), (0, 255, 0), 0.006, 3.0, False)
        rank = next((j + 1 for j, r in enumerate(qv.ranked) if int(r) == ref), None)
        self.h_debug_info.content = (f"**overlap o(q, r) = {o:.4f}**  \nquery {qv.query}  \nreference {ref}: {tv.texture.database.paths[ref]}  \n"
                                     f"intersection polygon: {len(poly)} vertices; "
                                     + (f"retrieved at rank {rank}" if rank else "not retrieved"))
        if debug:
            both = np.concatenate([footprints(qv.true_pose, size)[0], footprints(rpose, size)[0]])
            lo, hi = both.min(0), both.max(0)
            self._focus((lo + hi) / 2, 1.6 * float(max(hi - lo)))
            w = self.conf.thumb_width
            self.h_debug_query.image = draw_region(qimg, region_in_image(qv.true_pose, rpose, size), w, f"query  o={o:.3f}")
            self.h_debug_ref.image = draw_region(tv.texture.load_image(tv.texture.database.paths[ref]), region_in_image(rpose, qv.true_pose, size),
                                                 w, f"reference {ref}")

    # ------------------------------------------------------------------ lifetime
    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    def stop(self) -> None:
        self.server.stop()


def benchmark_query_change(viewer: Viewer, n: int = 20) -> dict:
    """Median and worst time (ms) of a change of query, measured in-process."""
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        viewer.set_position((i * 7 + 1) % max(len(viewer.order), 1))
        times.append(1000 * (time.perf_counter() - t0))
    return {"n": n, "median_ms": float(np.median(times)), "max_ms": float(np.max(times))}


def serve(data: Path, retrievals: list[Path], localization: list[Path] = (), host: str = "127.0.0.1", port: int = 8080,
          conf: ViewerConf = ViewerConf()) -> Viewer:
    """Load and start the viewer (non-blocking); the caller keeps it alive and calls ``stop()``."""
    view = load_view_data(data, retrievals, list(localization))
    return Viewer(view, host, port, conf)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (SPEC layout)")
    parser.add_argument("--retrievals", action="append", required=True, help="RETRIEVALS.tsv (repeat, or comma list, for several methods)")
    parser.add_argument("--localization", action="append", default=[], help="localization folder of the i-th --retrievals file (repeatable)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=8080, help="port (default 8080; a taken port moves to the next free one)")


def serve_until_interrupted(data: Path, retrievals: list[Path], localization: list[Path], host: str, port: int) -> None:
    """Start the viewer, print its real URL and keep serving until Ctrl-C (then stop it)."""
    viewer = serve(data, retrievals, localization, host, port)
    print(f"groundviz: viewer at {viewer.url}  (Ctrl-C stops)", flush=True)
    try:
        while True:
            time.sleep(3600)
    finally:
        viewer.stop()


def run(args: argparse.Namespace) -> int:
    serve_until_interrupted(args.data, split_paths(args.retrievals), split_paths(args.localization), args.host, args.port)
