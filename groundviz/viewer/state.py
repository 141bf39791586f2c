"""What the viewer's panels share: its settings, its state, the server's scene and the actions a
panel may ask of the viewer.

``ViewerState`` is every choice the user made (texture, methods, view, order, query, selected
reference) and what the server shows now (``shown``, for tests and scripts). ``Context`` holds it
with the data, the server and the caches that several panels read. ``Actions`` is what a panel
may ask of the viewer that owns it (``groundviz.viewer.core.Viewer``), so that no panel imports it.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, Sequence

import numpy as np

from groundviz.compare import ALL, inspect_table
from groundviz.data import QueryView, TextureView, ViewData
from groundviz.matches import MatchCache
from groundviz.viewer.scene import MapFrame, add_footprint_lines, place_focus, place_overview

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import LineSegmentsHandle, ViserServer

MODES = ("retrieval", "compare", "matches", "replay", "overlap debug", "coverage", "distance vs overlap")


@dataclass(frozen=True)
class ViewerConf:
    thumbnails: int = 6          # candidate thumbnails in the panel
    thumb_width: int = 200       # px, one thumbnail of the contact sheet
    labels: int = 5              # candidates labelled on the map
    map_side: int = 2048         # px, longest side of the mosaic sent to the browser
    world_size: float = 10.0     # the map's longest side in world units
    warm_keypoints: bool = True  # extract the reference keypoints in the background (live queries)
    detail_tile: int = 512       # px, one tile of the mosaic's finer levels (sent where a browser zooms in)
    detail_budget: int = 16      # the most detail tiles one browser holds
    footprint_budget: int = 5000  # a map with more references sends each browser only the footprints in its view, at most this many


@dataclass
class ViewerState:
    """The user's choices and what is shown. ``order`` holds query indices of the current texture
    (filtered and sorted), ``position`` the shown one's place in it; ``override`` a live query or a
    reference pair, (QueryView, image or None), shown instead of the order's query."""

    texture: str
    method: str
    method_b: str                       # compare: method B
    mode: str = MODES[0]
    sort: str = "file"
    failures_only: bool = False
    compare_filter: str = "all"
    sequence_filter: str = ALL
    reason_filter: str = ALL
    order: list[int] = field(default_factory=list)
    position: int = 0
    reference: int | None = None        # the selected reference (overlap debug / click)
    override: tuple[QueryView, np.ndarray | None] | None = None
    draw_centre: np.ndarray | None = None  # map px of a drawn query's first click
    opened: dict | None = None          # the scatter point last opened in overlap debug
    frame: MapFrame = field(default_factory=MapFrame)
    shown: dict = field(default_factory=dict)

    def current_query(self) -> int | None:
        return self.order[self.position] if self.order else None


class Actions(Protocol):
    """The state changes a panel may ask for; each re-renders what it changes."""

    def set_mode(self, mode: str) -> None: ...

    def set_order(self, sort: str | None = None, failures_only: bool | None = None, compare: str | None = None,
                  sequence: str | None = None, reason: str | None = None) -> None: ...

    def set_position(self, position: int) -> None: ...

    def select_reference(self, index: int, from_gui: bool = False) -> None: ...

    def render(self) -> None: ...


class Context:
    """The data, the server, the state and the caches every panel reads; ``lock`` guards them all."""

    def __init__(self, view: ViewData, conf: ViewerConf, server: ViserServer, state: ViewerState) -> None:
        self.view, self.conf, self.server, self.state = view, conf, server, state
        self.lock = threading.RLock()
        self.matches = MatchCache()  # the texture's reference keypoints, warmed in the background
        self._tables: dict[tuple, list[dict]] = {}

    @property
    def texture_view(self) -> TextureView:
        return self.view.texture(self.state.texture)

    def world(self, xy: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Map px (..., 2) -> world (..., 3)."""
        return self.state.frame.world(xy, z)

    def lines(self, name: str, quads: np.ndarray, colors: Sequence[int] | np.ndarray, z: float, width: float = 2.0,
              visible: bool = True) -> LineSegmentsHandle:
        """Footprints (N, 4, 2 map px) as one scene node."""
        return add_footprint_lines(self.server.scene, self.state.frame, name, quads, colors, z, width, visible)

    def hide(self, names: Sequence[str]) -> None:
        for name in names:
            self.server.scene.add_frame(name, show_axes=False, visible=False)

    def overview(self, quads: np.ndarray | None = None) -> None:
        """Every client's camera over the footprints ``quads`` (default: the texture's references)."""
        quads = self.texture_view.ref_footprints if quads is None else quads
        for client in self.server.get_clients().values():
            place_overview(client.camera, self.state.frame, quads)

    def focus(self, xy: np.ndarray, span_px: float) -> None:
        """Every client's camera over map point ``xy``, ``span_px`` map px seen top to bottom."""
        for client in self.server.get_clients().values():
            place_focus(client.camera, self.state.frame, xy, span_px)

    def table(self) -> list[dict]:
        """The current texture's queries under method A with B's figures, condition and failure reason (cached)."""
        s = self.state
        key = (s.method, s.method_b, s.texture)
        if key not in self._tables:
            self._tables[key] = inspect_table(self.view, s.texture, s.method, s.method_b)
        return self._tables[key]

    def query_image(self, qv: QueryView) -> np.ndarray:
        """The shown query's image: a live query's own pixels, else the dataset's file."""
        o = self.state.override
        if o is not None and o[0] is qv and o[1] is not None:
            return o[1]
        return self.texture_view.texture.load_image(qv.query)

    def warm_keypoints(self) -> None:
        """Start bringing the current texture's reference keypoints into memory (once per texture and
        localization configuration), for the live queries and the matches view."""
        if not self.conf.warm_keypoints:
            return
        loc = self.view.methods[self.state.method].localization
        self.matches.warm_in_background(self.texture_view, loc.summary.get("conf") if loc is not None else None)
