"""The distance-against-overlap scatter and the live query.

The scatter is drawn over the map; a click on a point opens its pair in overlap debug. A live
query is an uploaded, picked or drawn image (``groundviz.draw_query``), retrieved and localized
in-process, then shown as a logged query is (``ViewerState.override``).
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Sequence

import numpy as np

from groundret.errors import InputError
from groundret.geometry import rigid as g2
from groundret.geometry.overlap import footprints

from groundviz.data import QueryView
from groundviz.live import PAIR_INDEX, Retrievers, decode_image, live_query, live_text, reference_as_query
from groundviz.scatter import candidate_points, draw_scatter, pick, reference_points, ring, scatter_text
from groundviz.viewer.scene import add_footprint_lines, add_map_image
from groundviz.viewer.state import Actions, Context

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import GuiApi, SceneNodePointerEvent

SCATTER_Z = 0.03     # the drawing floats above every map layer
SCATTER_SIZE = (1400, 700)
DRAWN_COLOR = (255, 160, 0)  # the drawn query's preview, before its second click
LIVE_HELP = ("<small>Upload an image file, pick an image of the dataset, or draw one on the map: it is retrieved "
             "with the current *Method* and localized in-process, then shown as a logged query.</small>")
DRAW_HELP = ("<small>With *Draw on the map* on, click the map twice: the query's centre, then where its x axis "
             "points (the same point twice: *Angle*). Its pixels are the references'.</small>")


class LivePanel:
    """The scatter's folder; the live query's upload button, dataset picker, button, drawing switch and text."""

    def __init__(self, ctx: Context, actions: Actions, gui: GuiApi, sources: Sequence[str] = ("database",)) -> None:
        self.ctx, self.actions = ctx, actions
        self.retrievers = Retrievers()  # one-image retrieval per (method, texture), models loaded once
        self.scatter_cache: dict[tuple, tuple] = {}
        self.scatter_notes: dict[tuple, str] = {}
        sources = list(sources) or ["database"]
        with gui.add_folder("Distance vs overlap", expand_by_default=False) as self.scatter_folder:
            self.scatter_info = gui.add_markdown("Choose the view *distance vs overlap*.")
        with gui.add_folder("Live query", expand_by_default=False) as self.live_folder:
            self.help = gui.add_markdown(LIVE_HELP)
            self.upload = gui.add_upload_button("Upload image", mime_type="image/*", icon=None)
            self.source = gui.add_dropdown("Dataset images", sources, initial_value=sources[0])
            self.image_index = gui.add_number("Image index", 0, min=0, step=1)
            self.run = gui.add_button("Query this image")
            self.draw = gui.add_checkbox("Draw on the map", False)
            self.angle = gui.add_number("Angle (deg)", 0.0, min=-180.0, max=180.0, step=1.0)
            self.draw_help = gui.add_markdown(DRAW_HELP)
            self.live_info = gui.add_markdown("")
        self.upload.on_upload(lambda _: self.run_upload(self.upload.value.name, self.upload.value.content))
        self.run.on_click(lambda _: self.run_dataset_image(self.source.value, int(self.image_index.value)))

    # ------------------------------------------------------------------ scatter
    def scatter_rect(self) -> np.ndarray:
        """(1, 4, 2) map px rectangle the drawing covers: the map's width, half as high, centred on the map."""
        frame = self.ctx.state.frame
        side = self.ctx.conf.world_size / frame.scale
        w, h = side, side * SCATTER_SIZE[1] / SCATTER_SIZE[0]
        lo, hi = frame.centre - [w / 2, h / 2], frame.centre + [w / 2, h / 2]
        return np.array([[lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]]])

    def scatter_sets(self) -> tuple:
        """The current (method, texture)'s two point sets, computed once (reference pairs: the method's
        retriever; a method without one, e.g. a random baseline, has only its candidates), with the
        drawing and its layout."""
        ctx, s = self.ctx, self.ctx.state
        key = (s.method, s.texture)
        if key not in self.scatter_cache:
            sets = [candidate_points(ctx.view, s.method, s.texture)]
            try:
                retriever = self.retrievers.get(ctx.view, s.method, s.texture)
                sets.append(reference_points(ctx.texture_view, retriever.reference_distances))
            except Exception as exc:  # no retriever for this method: the candidates alone
                self.scatter_notes[key] = f"reference pairs: not available ({exc})"
            image, layout = draw_scatter(sets, *SCATTER_SIZE, title=f"{s.texture} / {s.method}")
            self.scatter_cache[key] = (sets, image, layout)
        return self.scatter_cache[key]

    def render_scatter(self, qv: QueryView | None) -> None:
        """The scatter over the map, the current query's candidates ringed."""
        ctx, s = self.ctx, self.ctx.state
        t0 = time.perf_counter()
        sets, image, layout = self.scatter_sets()
        marked = {0: np.flatnonzero(sets[0].a == qv.index)} if qv is not None and qv.index >= 0 else {}
        rect = self.scatter_rect()[0]
        side = float(rect[1, 0] - rect[0, 0])
        node = add_map_image(ctx.server.scene, s.frame, "/map/scatter", ring(image, layout, sets, marked)[::-1], SCATTER_SIZE[0] / side,
                             rect[0], SCATTER_Z, format="png")
        node.on_click(self.on_scatter_click)
        note = self.scatter_notes.get((s.method, s.texture))
        self.scatter_info.content = scatter_text(sets) + (f"  \n{note}" if note else "")
        s.shown["scatter"] = {"points": [len(p) for p in sets], "kinds": [p.kind for p in sets], "dmax": layout.dmax,
                              "marked": int(sum(len(m) for m in marked.values())), "ms": 1e3 * (time.perf_counter() - t0)}

    def scatter_pixel(self, origin, direction) -> tuple[float, float] | None:
        """Drawing px where a click ray meets the scatter's plane."""
        o, d = np.asarray(origin, float), np.asarray(direction, float)
        if abs(d[2]) < 1e-12:
            return None
        frame = self.ctx.state.frame
        p = o + (SCATTER_Z - o[2]) / d[2] * d
        xy = np.array([p[0] / frame.scale + frame.centre[0], -p[1] / frame.scale + frame.centre[1]])
        rect = self.scatter_rect()[0]
        k = SCATTER_SIZE[0] / float(rect[1, 0] - rect[0, 0])
        return float((xy[0] - rect[0, 0]) * k), float((xy[1] - rect[0, 1]) * k)

    def on_scatter_click(self, event: SceneNodePointerEvent) -> None:
        px = self.scatter_pixel(event.ray_origin, event.ray_direction)
        if px is None or self.ctx.state.mode != "distance vs overlap":
            return
        sets, _, layout = self.scatter_sets()
        hit = pick(sets, layout, *px)
        self.ctx.state.shown["scatter_click"] = {"pixel": px, "hit": hit}
        if hit is not None:
            self.open_point(*hit)

    def open_point(self, kind: int, i: int) -> None:
        """Open point ``i`` of set ``kind`` (0: a query's candidate, 1: a reference pair) in overlap debug."""
        ctx, s, act = self.ctx, self.ctx.state, self.actions
        sets, _, _ = self.scatter_sets()
        pts = sets[kind]
        a, b = int(pts.a[i]), int(pts.b[i])
        with ctx.lock:
            if kind == 0:
                if a not in s.order:
                    act.set_order(failures_only=False, compare="all", sequence="all", reason="all")
                act.set_mode("overlap debug")
                act.set_position(s.order.index(a))
            else:
                act.set_mode("overlap debug")
                ctx.matches.forget(s.method, s.texture, PAIR_INDEX)
                s.override = (reference_as_query(ctx.texture_view, a, b, float(pts.distance[i])), None)
            s.reference = None
            act.select_reference(b)
            s.opened = {"kind": pts.kind, "a": a, "b": b, "overlap": float(pts.overlap[i]), "distance": float(pts.distance[i])}

    # ------------------------------------------------------------------ live query
    def _failed(self, message: str) -> None:
        self.live_info.content = f"**live query failed**: {message}"
        self.ctx.state.shown["live"] = {"error": message}

    def run_live(self, image: np.ndarray, name: str, true_pose: np.ndarray | None = None) -> None:
        """Retrieve and localize ``image`` with the current method and show it as the current query."""
        ctx, s = self.ctx, self.ctx.state
        with ctx.lock:
            self.live_info.content = f"querying {name} ..."
            try:
                result = live_query(ctx.view, self.retrievers, ctx.matches, s.method, s.texture, image, name, true_pose)
            except Exception as exc:  # a bad file or a method without a retriever: say so in the panel
                self._failed(str(exc))
                return
            s.override = (result.view, result.image)
            s.reference = None
            if s.mode in ("compare", "replay", "coverage", "distance vs overlap"):
                self.actions.set_mode("retrieval")
            self.actions.render()
            self.live_info.content = live_text(result)
            loc = result.view.localization
            s.shown["live"] = {"query": name, "candidates": [ctx.texture_view.texture.database.paths[int(r)] for r in result.view.ranked],
                               "pose": None if result.explanation.pose is None else result.explanation.pose.tolist(),
                               "x_px": loc.x_px, "y_px": loc.y_px, "theta_deg": loc.theta_deg, "success": loc.success,
                               "translation_error_mm": loc.translation_error_mm, "inliers": result.explanation.inliers,
                               "times_ms": result.times_ms}

    def draw_click(self, xy: np.ndarray) -> None:
        """A click of the drawn query: the first sets its centre (a preview at the *Angle* box's angle
        is drawn), the second its heading, and the image the references show there is queried."""
        from groundviz.draw_query import pose_from_points, render_at_pose

        ctx, s = self.ctx, self.ctx.state
        with ctx.lock:
            tex = ctx.texture_view.texture
            angle = float(self.angle.value)
            if s.draw_centre is None:
                s.draw_centre = np.asarray(xy, float)
                quad = footprints(pose_from_points(s.draw_centre, None, tex.image_size, angle)[None], tex.image_size)
                add_footprint_lines(ctx.server.scene, s.frame, "/map/drawn", quad, DRAWN_COLOR, 0.012, 3.0)
                self.live_info.content = f"centre at ({xy[0]:.1f}, {xy[1]:.1f}) px: click where its x axis points"
                s.shown["drawn"] = {"centre": s.draw_centre.tolist()}
                return
            centre, s.draw_centre = s.draw_centre, None
            ctx.hide(["/map/drawn"])
            pose = pose_from_points(centre, xy, tex.image_size, angle)
            self.angle.value = round(g2.angle_deg(pose), 1)
            try:
                image, covered = render_at_pose(tex, pose)
            except InputError as exc:
                self._failed(exc.message)
                return
            self.run_live(image, "drawn", pose)
            s.shown["drawn"] = {"centre": centre.tolist(), "pose": pose.tolist(), "covered": covered}

    def run_dataset_image(self, source: str, index: int) -> None:
        """A live query of image ``index`` of the texture's ``source`` (``database`` or a sequence), its true pose known."""
        tex = self.ctx.texture_view.texture
        seq = tex.database if source == "database" else tex.sequences[source]
        index = int(np.clip(index, 0, len(seq.paths) - 1))
        poses = seq.poses
        self.run_live(tex.load_image(seq.paths[index]), seq.paths[index], None if poses is None else poses[index])

    def run_upload(self, name: str, content: bytes) -> None:
        try:
            image = decode_image(content, name or "upload")
        except InputError as exc:
            self._failed(str(exc))
            return
        self.run_live(image, name or "upload")
