"""The recording's inspection entities: a sequence's path and estimates, and the matches behind a pose.

Entity paths, per texture ``T``, method ``M`` and sequence ``S`` (SPEC section 5)::

    /T/M/trajectory/S/truth        the true path (line strip through the image centres), static
    /T/M/trajectory/S/estimates    every estimated centre (orange; jumps red, labelled), static
    /T/M/trajectory/S/jumps        segments from an estimate to the next one that the motion cannot explain, static
    /T/M/trajectory/S/travelled    (query timeline) the true path up to the current query
    /T/M/trajectory/S/current      (query timeline) the current query's true (blue) and estimated (orange) centre
    /T/M/matches/map               (query timeline) the matched reference keypoints in map px, by match status
    /T/M/matches/keypoints         (query timeline) the query's keypoints mapped by its true pose
    /T/M/matches/pair_J            (query timeline) query | J-th best candidate with the matches drawn (JPEG)
    /T/M/matches/why               (query timeline) counts and the failure reason (markdown)

The ``log_*`` functions take a ``rerun.RecordingStream`` and the data and log nothing else.
"""
from __future__ import annotations

import numpy as np

from groundret.localization.pose_estimation import MatchExplanation

from groundviz.data import QueryView, TextureView
from groundviz.drawing import match_colors, match_pair
from groundviz.matches import explanation_text
from groundviz.palette import ESTIMATE_COLOR, QUERY_COLOR, TRUTH_COLOR
from groundviz.trajectory import Trajectory

JUMP_COLOR = (255, 40, 40)


def entity_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def trajectory_path(texture: str, method: str, sequence: str) -> str:
    return f"{texture}/{entity_name(method)}/trajectory/{entity_name(sequence)}"


def log_trajectory(rec, traj: Trajectory) -> None:
    """A sequence's true path, its estimates and its jumps (static)."""
    import rerun as rr

    base = trajectory_path(traj.texture, traj.method, traj.sequence)
    truth = traj.truth[np.all(np.isfinite(traj.truth), axis=1)]
    if len(truth) >= 2:
        rec.log(f"{base}/truth", rr.LineStrips2D([truth], colors=TRUTH_COLOR, radii=rr.Radius.ui_points(1.0),
                                                 labels=[f"{traj.sequence} true path"], draw_order=7.0), static=True)
    have = np.all(np.isfinite(traj.estimate), axis=1)
    if have.any():
        colors = np.where(traj.jump[have, None], np.array(JUMP_COLOR), np.array(ESTIMATE_COLOR)).astype(np.uint8)
        rec.log(f"{base}/estimates", rr.Points2D(traj.estimate[have], colors=colors, radii=rr.Radius.ui_points(3.0), draw_order=8.0),
                rr.AnyValues(query=traj.indices[have], jump=traj.jump[have]), static=True)
    seg = traj.jump_segments()
    errs = traj.step_error[traj.jump]
    extra = [rr.AnyValues(step_error_px=errs)] if len(errs) else []
    rec.log(f"{base}/jumps", rr.LineStrips2D(list(seg), colors=JUMP_COLOR, radii=rr.Radius.ui_points(2.0), draw_order=8.5,
                                             labels=[f"jump {e:.0f} px" for e in errs] if len(seg) else None), *extra, static=True)


def log_trajectory_step(rec, traj: Trajectory, row: int) -> None:
    """On the query timeline: the true path travelled so far and the current true and estimated centres."""
    import rerun as rr

    base = trajectory_path(traj.texture, traj.method, traj.sequence)
    done = traj.truth[:row + 1]
    done = done[np.all(np.isfinite(done), axis=1)]
    rec.log(f"{base}/travelled", rr.LineStrips2D([done] if len(done) >= 2 else [], colors=QUERY_COLOR,
                                                 radii=rr.Radius.ui_points(2.0), draw_order=7.5))
    pts, colors = [], []
    if np.all(np.isfinite(traj.truth[row])):
        pts.append(traj.truth[row]), colors.append(QUERY_COLOR)
    if np.all(np.isfinite(traj.estimate[row])):
        pts.append(traj.estimate[row]), colors.append(JUMP_COLOR if traj.jump[row] else ESTIMATE_COLOR)
    rec.log(f"{base}/current", rr.Points2D(np.asarray(pts).reshape(-1, 2), colors=colors or None, radii=rr.Radius.ui_points(6.0),
                                           draw_order=9.0))


def log_matches(rec, tv: TextureView, method: str, qv: QueryView, expl: MatchExplanation | None, reason: str | None,
                pairs: int = 2, width: int = 240, quality: int = 80) -> None:
    """The matches behind the query's pose (or its failure); cleared when ``expl`` is None."""
    import cv2
    import rerun as rr

    base = f"{tv.name}/{entity_name(method)}/matches"
    if expl is None:
        rec.log(base, rr.Clear(recursive=True))
        return
    colors = match_colors(expl.voted, expl.inlier)
    rec.log(f"{base}/map", rr.Points2D(expl.map_xy, colors=colors, radii=rr.Radius.ui_points(2.0), draw_order=6.5),
            rr.AnyValues(reference=expl.reference, inlier=expl.inlier, voted=expl.voted))
    if qv.true_pose is not None and len(expl.keypoints):
        h = np.concatenate([expl.keypoints, np.ones((len(expl.keypoints), 1))], axis=1) @ qv.true_pose.T
        rec.log(f"{base}/keypoints", rr.Points2D(h[:, :2], colors=(0, 170, 255), radii=rr.Radius.ui_points(1.0), draw_order=6.4))
    qimg = tv.texture.load_image(qv.query)
    best = expl.best_references(pairs)
    for j in range(pairs):
        path = f"{base}/pair_{j + 1}"
        if j >= len(best):
            rec.log(path, rr.Clear(recursive=False))
            continue
        image = pair_image(tv, qimg, expl, best[j], width)
        ok, buf = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])  # cv2 wants BGR
        rec.log(path, rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
    rec.log(f"{base}/why", rr.TextDocument(explanation_text(expl, reason), media_type="text/markdown"))


def pair_image(tv: TextureView, qimg: np.ndarray, expl: MatchExplanation, ref: int, width: int) -> np.ndarray:
    """(H, W, 3) RGB: the query and reference ``ref`` side by side, their matches drawn."""
    sel = expl.reference == ref
    colors = match_colors(expl.voted[sel], expl.inlier[sel])
    rimg = tv.texture.load_image(tv.texture.database.paths[ref])
    q_uv = expl.query_xy[sel]
    caption = f"reference {ref}: {int(sel.sum())} matches, {int(expl.inlier[sel].sum())} inliers"
    return match_pair(qimg, rimg, expl.keypoints, q_uv, expl.ref_uv[sel], colors, width, caption)

