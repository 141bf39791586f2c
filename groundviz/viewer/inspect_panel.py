"""The inspection views: compare (A and B side by side), matches (the keypoints, matches and
inliers behind the pose, on both images and on the map) and replay (each sequence's true path and
estimates over the mosaic, jumps red, played at a chosen speed), with their panel folders and
filters. ``Player`` is the replay's clock.
"""
from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Sequence

import numpy as np

from groundviz.compare import ALL, COMPARE_FILTERS
from groundviz.data import QueryView, region_in_image
from groundviz.drawing import contact_sheet, draw_region, match_colors, srgb_to_linear
from groundviz.matches import explanation_text, other_feature
from groundviz.palette import ESTIMATE_COLOR, QUERY_COLOR, overlap_colors, overlap_text
from groundviz.recording_inspect import JUMP_COLOR, pair_image
from groundviz.trajectory import trajectories
from groundviz.viewer.scene import add_footprint_lines
from groundviz.viewer.state import Actions, Context, ViewerState

if TYPE_CHECKING:  # viser loads only when a viewer starts
    from viser import GuiApi

SPEEDS = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0)  # queries per second of the replay
NODES = ("/map/candidates_b", "/map/matches", "/map/match_keypoints", "/map/traj_truth", "/map/traj_est", "/map/traj_jumps",
         "/map/traj_current", "/map/traj_travelled")


class InspectPanel:
    """Filters (sequence or condition, failure reason), method B and its filter, matches and replay."""

    def __init__(self, ctx: Context, actions: Actions, gui: GuiApi, methods: Sequence[str]) -> None:
        self.ctx = ctx
        methods = list(methods)
        blank = np.zeros((8, 8, 3), np.uint8)
        with gui.add_folder("Filters"):
            self.sequence = gui.add_dropdown("Sequence", [ALL], initial_value=ALL)
            self.reason = gui.add_dropdown("Failure reason", [ALL], initial_value=ALL)
        with gui.add_folder("Compare A / B", expand_by_default=False) as self.compare_folder:
            self.method_b = gui.add_dropdown("Method B", methods, initial_value=methods[1] if len(methods) > 1 else methods[0])
            self.compare = gui.add_dropdown("Compare filter", list(COMPARE_FILTERS), initial_value="all queries")
            self.compare_info = gui.add_markdown("")
            self.compare_sheet = gui.add_image(blank, label="A (left) and B (right): top candidates", format="jpeg", jpeg_quality=85)
        with gui.add_folder("Matches", expand_by_default=False) as self.matches_folder:
            self.matches_info = gui.add_markdown("")
            self.matches_image = gui.add_image(blank, label="query | best candidates, matches drawn", format="jpeg", jpeg_quality=88)
            self.other_info = gui.add_markdown("")
            self.other_image = gui.add_image(blank, label="the other feature type: query | best candidate", format="jpeg",
                                             jpeg_quality=88)
        with gui.add_folder("Replay", expand_by_default=False) as self.replay_folder:
            self.play = gui.add_button("Play")
            self.pause = gui.add_button("Pause")
            self.speed = gui.add_dropdown("Speed (queries/s)", [str(s) for s in SPEEDS], initial_value="2.0")
            self.replay_info = gui.add_markdown("")
        self.player = Player(ctx.state, actions)
        self.trajectories: list = []
        self.trajectory_key: tuple | None = None

    def hide(self) -> None:
        self.ctx.hide(NODES)

    def render(self, qv: QueryView) -> None:
        """The current mode's extra layers and panel content for query ``qv``; the others hidden."""
        self.hide()
        mode = self.ctx.state.mode
        self.compare_folder.expand_by_default = mode == "compare"
        if qv.index < 0 and mode in ("compare", "replay"):  # a live query has no method B and no path
            return
        if mode == "compare":
            self.render_compare(qv)
        elif mode == "matches":
            self.render_matches(qv)
        elif mode == "replay":
            self.render_replay(qv)

    def _segments(self, name: str, seg: np.ndarray, color, z: float, width: float):
        seg = np.asarray(seg, dtype=np.float64).reshape(-1, 2, 2)
        scene = self.ctx.server.scene
        if not len(seg):
            return scene.add_frame(name, show_axes=False, visible=False)
        return scene.add_line_segments(name, self.ctx.world(seg, z), tuple(int(c) for c in srgb_to_linear(color)),
                                       thickness=width, thickness_units="screen")

    def _points(self, name: str, xy: np.ndarray, colors, z: float, size_px: float):
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        scene = self.ctx.server.scene
        if not len(xy):
            return scene.add_frame(name, show_axes=False, visible=False)
        colors = np.broadcast_to(np.asarray(colors, np.uint8), (len(xy), 3)).copy()  # point colours are shown as given
        return scene.add_point_cloud(name, self.ctx.world(xy, z).astype(np.float32), colors,
                                     point_size=float(size_px * self.ctx.state.frame.scale), point_shape="circle", precision="float32")

    def render_compare(self, qv: QueryView) -> None:
        """B's candidates on the map (thin, beside A's), and A's and B's top candidates in two columns."""
        ctx, s = self.ctx, self.ctx.state
        tv = ctx.texture_view
        b = ctx.view.query_view(s.method_b, s.texture, qv.index)
        row = next((r for r in ctx.table() if r["index"] == qv.index), None)
        label = next(k for k, val in COMPARE_FILTERS.items() if val == s.compare_filter)
        self.compare_info.content = compare_text(s.method, s.method_b, row, len(s.order), label)
        s.shown["compare"] = {"a": s.method, "b": s.method_b, "filter": s.compare_filter,
                              "candidates_b": [] if b is None else [tv.texture.database.paths[int(r)] for r in b.ranked],
                              "recall_b": None if b is None else b.recall}
        if b is None:
            return
        order = np.argsort(np.nan_to_num(b.overlaps, nan=0.0), kind="stable")
        add_footprint_lines(ctx.server.scene, s.frame, "/map/candidates_b",
                            tv.ref_footprints[b.ranked[order]] * 0.96 + tv.ref_centres[b.ranked[order], None] * 0.04,
                            overlap_colors(b.overlaps[order]), 0.0025, 1.2)
        w = ctx.conf.thumb_width
        size = tv.texture.image_size
        thumbs = []
        for j in range(min(3, len(qv.ranked), len(b.ranked))):
            for name, view in ((s.method, qv), (s.method_b, b)):
                r = int(view.ranked[j])
                region = (np.zeros((0, 2)) if view.true_pose is None
                          else region_in_image(tv.texture.database.poses[r], view.true_pose, size))
                thumbs.append(draw_region(tv.texture.load_image(tv.texture.database.paths[r]), region, w,
                                          f"{name} #{j + 1} o={overlap_text(view.overlaps[j])}"))
        if thumbs:
            self.compare_sheet.image = contact_sheet(thumbs, columns=2)

    def render_matches(self, qv: QueryView) -> None:
        """The matches behind the pose: matched map points by status and the query's keypoints (by its
        true pose) on the map; the query beside its two best candidates with the matches drawn."""
        ctx, s = self.ctx, self.ctx.state
        tv = ctx.texture_view
        expl = ctx.matches.explain(ctx.view, s.method, qv)
        loc = ctx.view.methods[s.method].localization
        detail = loc.details.get((s.texture, qv.sequence, qv.query)) if loc is not None else None
        reason = detail.reason if detail is not None else None
        self.matches_info.content = explanation_text(expl, reason)
        size = max(1.0, tv.texture.image_size[0] / 60 * float(np.sqrt(abs(np.linalg.det(tv.texture.database.poses[0][:2, :2])))))
        order = np.argsort(expl.inlier, kind="stable")  # inliers drawn last
        self._points("/map/matches", expl.map_xy[order], match_colors(expl.voted, expl.inlier)[order], 0.007, size)
        if qv.true_pose is not None and len(expl.keypoints):
            h = np.concatenate([expl.keypoints, np.ones((len(expl.keypoints), 1))], axis=1) @ qv.true_pose.T
            self._points("/map/match_keypoints", h[:, :2], (0, 170, 255), 0.0065, size * 0.6)
        best = expl.best_references(2)
        qimg = ctx.query_image(qv)
        pairs = [pair_image(tv, qimg, expl, r, ctx.conf.thumb_width) for r in best]
        if pairs:
            self.matches_image.image = np.concatenate(pairs, axis=0)
        # the other feature type's matches (learned beside SIFT, SIFT beside learned), same candidates
        stage_conf = loc.summary.get("conf") if loc is not None else None
        other = other_feature(ctx.matches.inspector(tv, stage_conf).conf.feature)  # the explanation's own inspector
        oexpl = ctx.matches.explain(ctx.view, s.method, qv, feature=other, image=qimg)
        self.other_info.content = (f"**{other}** on the same candidates: {oexpl.inliers} inliers of {oexpl.matches} matches, "
                                   f"{oexpl.reason or 'localized'}")
        obest = oexpl.best_references(1)
        if obest:
            self.other_image.image = pair_image(tv, qimg, oexpl, obest[0], ctx.conf.thumb_width)
        s.shown["matches"] = {"keypoints": len(expl.keypoints), "matches": expl.matches, "inliers": expl.inliers, "reason": reason,
                              "explained_reason": expl.reason, "best": [tv.texture.database.paths[r] for r in best],
                              "pose": None if expl.pose is None else expl.pose.tolist(),
                              "other": {"feature": other, "matches": oexpl.matches, "inliers": oexpl.inliers,
                                        "reason": oexpl.reason, "pose": None if oexpl.pose is None else oexpl.pose.tolist()}}

    def render_replay(self, qv: QueryView) -> None:
        """Every sequence's true path and estimates; the current query's sequence travelled so far."""
        ctx, s = self.ctx, self.ctx.state
        key = (s.method, s.texture)
        if self.trajectory_key != key:
            self.trajectories, self.trajectory_key = trajectories(ctx.view, s.method, s.texture), key
        trajs = [t for t in self.trajectories if t.sequence == qv.sequence]  # the current query's run
        truth = [np.stack([t.truth[:-1], t.truth[1:]], 1) for t in trajs if len(t.truth) > 1]
        truth = np.concatenate(truth)[np.all(np.isfinite(np.concatenate(truth)), axis=(1, 2))] if truth else np.zeros((0, 2, 2))
        self._segments("/map/traj_truth", truth, (235, 235, 235), 0.004, 1.5)
        est = np.concatenate([t.estimate for t in trajs]) if trajs else np.zeros((0, 2))
        jumped = np.concatenate([t.jump for t in trajs]) if trajs else np.zeros(0, bool)
        ok = np.all(np.isfinite(est), axis=1)
        colors = np.where(jumped[ok, None], np.array(JUMP_COLOR), np.array(ESTIMATE_COLOR)).astype(np.uint8)
        tex = ctx.texture_view.texture
        scale = float(np.sqrt(abs(np.linalg.det(tex.database.poses[0][:2, :2]))))
        size = max(1.0, tex.image_size[0] / 25 * scale)
        self._points("/map/traj_est", est[ok], colors, 0.0045, size)
        jumps = [t.jump_segments() for t in trajs]
        self._segments("/map/traj_jumps", np.concatenate(jumps) if jumps else np.zeros((0, 2, 2)), JUMP_COLOR, 0.005, 3.0)
        traj = next(t for t in trajs if t.sequence == qv.sequence)
        row = traj.position_of(qv.index)
        done = traj.truth[:row + 1]
        done = done[np.all(np.isfinite(done), axis=1)]
        self._segments("/map/traj_travelled", np.stack([done[:-1], done[1:]], 1) if len(done) > 1 else np.zeros((0, 2, 2)),
                       QUERY_COLOR, 0.0055, 3.0)
        cur = [p for p in (traj.truth[row], traj.estimate[row]) if np.all(np.isfinite(p))]
        self._points("/map/traj_current", np.asarray(cur).reshape(-1, 2),
                     [QUERY_COLOR, JUMP_COLOR if traj.jump[row] else ESTIMATE_COLOR][:len(cur)] if len(cur) == 2 else QUERY_COLOR,
                     0.006, size * 2.2)
        p = self.player
        self.replay_info.content = replay_text(traj.sequence, row, len(traj.indices), traj.jumps, bool(traj.jump[row]), p.playing, p.speed)
        s.shown["replay"] = {"sequence": traj.sequence, "row": row, "frames": len(traj.indices), "jumps": traj.jumps,
                             "jump_here": bool(traj.jump[row]), "playing": p.playing, "speed": p.speed}


class Player:
    """The replay clock: steps the viewer's position ``speed`` times a second until the end or ``stop``."""

    def __init__(self, state: ViewerState, actions: Actions) -> None:
        self.state, self.actions = state, actions
        self.speed = 2.0
        self.playing = False
        self.steps = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self.playing:
            return
        self._stop.clear()
        self.playing = True
        self._thread = threading.Thread(target=self._run, name="groundviz-replay", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.playing = False
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)

    def _run(self) -> None:
        s = self.state
        while not self._stop.wait(1.0 / self.speed):
            if s.position + 1 >= len(s.order):
                break
            self.actions.set_position(s.position + 1)
            self.steps += 1
        self.playing = False
        if s.mode == "replay":
            self.actions.set_position(s.position)  # the panel says it stopped


def compare_text(a: str, b: str, row: dict | None, count: int, label: str) -> str:
    """The compare line: both recalls, who fails, the difference, how many queries the filter keeps."""
    if row is None:
        return f"**A = {a}**, **B = {b}**: no query ({label})"

    def state(fails, recall):
        r = "n/a" if recall != recall else f"{recall:.2f}"
        return f"recall {r}, {'**fails**' if fails else 'ok'}"

    diff = row.get("recall_diff", float("nan"))
    return (f"**A = {a}**: {state(row['fails'], row['recall'])}  \n**B = {b}**: {state(row.get('fails_b'), row.get('recall_b', float('nan')))}  \n"
            f"recall B - A: {'n/a' if diff != diff else f'{diff:+.2f}'}; {count} queries ({label})")


def replay_text(sequence: str, row: int, count: int, jumps: int, jump_here: bool, playing: bool, speed: float) -> str:
    here = "  \n**this estimate jumped**" if jump_here else ""
    return (f"**{sequence}**: frame {row + 1} of {count}; {jumps} jumps the motion cannot explain (red){here}  \n"
            f"{'playing' if playing else 'paused'} at {speed:g} queries/s  \n"
            "<small>white: true path · <b style='color:#00c8ff'>travelled</b> · <b style='color:#ff8c00'>estimates</b> · "
            "<b style='color:#ff2828'>jumps</b></small>")
