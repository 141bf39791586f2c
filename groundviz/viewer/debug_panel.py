"""The selected reference (overlap debug, and its outline in retrieval mode): both footprints, their
intersection polygon, o(q, r) and the two images with the shared region.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from groundret.geometry.overlap import footprints, intersection_polygon, pair_overlap

from groundviz.data import QueryView, region_in_image
from groundviz.drawing import draw_region
from groundviz.viewer.scene import add_polygon_outline
from groundviz.viewer.state import Context

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import GuiApi

NO_SELECTION = "Click a footprint on the map or type a reference index."


class DebugPanel:
    """The *Overlap debug* folder: the reference number box, the overlap text and the two images."""

    def __init__(self, ctx: Context, gui: GuiApi) -> None:
        self.ctx = ctx
        blank = np.zeros((8, 8, 3), np.uint8)
        with gui.add_folder("Overlap debug", expand_by_default=False) as self.folder:
            self.reference = gui.add_number("Reference", 0, min=0, step=1)
            self.info = gui.add_markdown("")
            self.query_image = gui.add_image(blank, label="query: shared region", format="jpeg")
            self.reference_image = gui.add_image(blank, label="reference: shared region", format="jpeg")

    def render(self, qv: QueryView, qimg: np.ndarray) -> None:
        """The selected reference: outlined on the map; in overlap-debug mode both footprints,
        their intersection polygon, the overlap number and the two images with the shared region."""
        ctx, s = self.ctx, self.ctx.state
        tv = ctx.texture_view
        size = tv.texture.image_size
        debug = s.mode == "overlap debug"
        ref = s.reference
        if ref is None and debug and len(qv.ranked):
            ref = s.reference = int(qv.ranked[0])
            self.reference.value = ref
        s.shown["reference"] = ref
        if ref is None:
            ctx.lines("/map/selected", np.zeros((0, 4, 2)), (0, 255, 255), 0.005, 3.0, False)
            ctx.lines("/map/intersection", np.zeros((0, 4, 2)), (0, 255, 0), 0.006, 3.0, False)
            self.info.content = NO_SELECTION
            return
        rpose = tv.texture.database.poses[ref]
        ctx.lines("/map/selected", footprints(rpose, size), (255, 255, 255), 0.005, 3.5, s.mode != "coverage")
        if qv.true_pose is None:
            self.info.content = f"reference {ref}: {tv.texture.database.paths[ref]} (the query has no true pose)"
            return
        poly = intersection_polygon(qv.true_pose, rpose, size)
        o = float(pair_overlap(footprints(qv.true_pose, size), footprints(rpose, size))[0])
        s.shown["debug_overlap"] = o
        s.shown["intersection_vertices"] = len(poly)
        if len(poly) >= 3:
            add_polygon_outline(ctx.server.scene, s.frame, "/map/intersection", poly, (0, 230, 0), 0.006, 4.0, debug)
        else:
            ctx.lines("/map/intersection", np.zeros((0, 4, 2)), (0, 255, 0), 0.006, 3.0, False)
        self.info.content = debug_text(qv, ref, tv.texture.database.paths[ref], o, len(poly))
        if debug:
            both = np.concatenate([footprints(qv.true_pose, size)[0], footprints(rpose, size)[0]])
            lo, hi = both.min(0), both.max(0)
            ctx.focus((lo + hi) / 2, 1.6 * float(max(hi - lo)))
            w = ctx.conf.thumb_width
            self.query_image.image = draw_region(qimg, region_in_image(qv.true_pose, rpose, size), w, f"query  o={o:.3f}")
            self.reference_image.image = draw_region(tv.texture.load_image(tv.texture.database.paths[ref]),
                                                     region_in_image(rpose, qv.true_pose, size), w, f"reference {ref}")


def debug_text(qv: QueryView, ref: int, ref_path: str, overlap: float, vertices: int) -> str:
    """The overlap-debug text: o(q, r), both images, the intersection and where r was retrieved."""
    rank = next((j + 1 for j, r in enumerate(qv.ranked) if int(r) == ref), None)
    return (f"**overlap o(q, r) = {overlap:.4f}**  \nquery {qv.query}  \nreference {ref}: {ref_path}  \n"
            f"intersection polygon: {vertices} vertices; "
            + (f"retrieved at rank {rank}" if rank else "not retrieved"))
