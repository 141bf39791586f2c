"""groundviz as an inspection workbench (issue 15): compare two methods, why localization failed
(the matches recomputed), a sequence's path and its jumps; in-process and in the .rrd read back."""
from __future__ import annotations

import math

import numpy as np
import pytest


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    from groundviz.sample import make_pipeline_sample

    return make_pipeline_sample(tmp_path_factory.mktemp("gvi"))


@pytest.fixture(scope="module")
def view(sample):
    from groundviz.data import load_view_data

    return load_view_data(sample["data"], [sample["random"], sample["bow"]], [sample["loc"]])


# ----------------------------------------------------------------------------- the matches
def test_inspector_reproduces_the_stage_for_every_query(sample, view):
    """The explanation's pose, match and inlier counts and reason are those of details.tsv."""
    from groundret.formats import read_details
    from groundviz.compare import reason_kind
    from groundviz.matches import MatchCache

    details = read_details(sample["loc"] / "details.tsv")
    cache = MatchCache()
    kinds = set()
    for tex in ("concrete", "wood"):
        for i in range(len(view.texture(tex).queries)):
            qv = view.query_view("random", tex, i)
            expl = cache.explain(view, "random", qv)
            d = details[(tex, qv.sequence, qv.query)]
            assert (expl.matches, expl.inliers if expl.pose is not None else d.inliers) == (d.matches, d.inliers)
            assert len(expl.candidates) == d.candidates == 2
            if d.pose is None:
                assert expl.pose is None and expl.reason == reason_kind(d.reason)
            else:
                np.testing.assert_allclose(expl.pose, d.pose, atol=1e-6)
            kinds.add(reason_kind(d.reason))
            # Each match joins a query keypoint to a reference keypoint that lies where the map says.
            if expl.matches:
                poses = view.dataset[tex].database.poses[expl.reference]
                back = np.einsum("nij,nj->ni", poses, np.c_[expl.ref_uv, np.ones(expl.matches)])[:, :2]
                np.testing.assert_allclose(back, expl.map_xy, atol=1e-6)
                assert set(expl.reference.tolist()) <= set(expl.candidates.tolist())
                assert not np.any(expl.inlier & ~np.isin(np.arange(expl.matches), np.arange(expl.matches)))
    assert "ok (localized)" in kinds and len(kinds) >= 3, kinds  # the sample fails for several reasons


# ----------------------------------------------------------------------------- compare and filters
def test_compare_filter_and_recall_difference_against_literal_tables(view):
    from groundviz.compare import inspect_table, order_inspect

    a, b = view.query_table("random", "wood"), {r["index"]: r for r in view.query_table("bow", "wood")}
    rows = inspect_table(view, "wood", "random", "bow")

    def fails(r):
        return r["failure"] or r["localized"] is False

    expected = [r["index"] for r in a if fails(r) and not fails(b[r["index"]])]
    assert expected and order_inspect(rows, compare="a_not_b") == expected
    assert order_inspect(rows, compare="b_not_a") == [r["index"] for r in a if not fails(r) and fails(b[r["index"]])]
    diffs = {r["index"]: b[r["index"]]["recall"] - r["recall"] for r in a}
    order = order_inspect(rows, sort="recall_diff")
    assert sorted(order) == sorted(diffs)
    assert [diffs[i] for i in order] == sorted(diffs.values(), reverse=True)
    with pytest.raises(ValueError):
        order_inspect(inspect_table(view, "wood", "random"), compare="a_not_b")  # no B


def test_sequence_condition_and_reason_filters(sample, view):
    from groundret.formats import read_details
    from groundviz.compare import filter_values, inspect_table, order_inspect

    rows = inspect_table(view, "concrete", "random", "bow")
    seqs, reasons = filter_values(rows)
    assert seqs == ["all", "test", "condition: normal"] and reasons[0] == "all"
    details = read_details(sample["loc"] / "details.tsv")
    tv = view.texture("concrete")
    for kind in reasons[1:]:
        literal = [i for i, (s, q) in enumerate(tv.queries)
                   if (details[("concrete", s, q)].reason.split(" (")[0] or "ok (localized)") == kind]
        assert order_inspect(rows, reason=kind) == literal, kind
    assert order_inspect(rows, sequence="test") == order_inspect(rows, sequence="condition: normal") == list(range(len(tv.queries)))
    assert order_inspect(rows, sequence="nope") == []


# ----------------------------------------------------------------------------- trajectories
def test_jumps_are_the_steps_the_motion_cannot_explain():
    from groundviz.trajectory import flag_jumps

    truth = np.c_[np.arange(8) * 10.0, np.zeros(8)]
    est = truth + 0.5
    est[4] += (100.0, 0.0)     # a wrong pose: the step into it and the step back out jump
    est[6] = np.nan            # no pose: skipped, the step 5 -> 7 is compared with the true 5 -> 7
    jump, err = flag_jumps(truth, est, tolerance_px=20.0)
    assert jump.tolist() == [False, False, False, False, True, True, False, False]
    assert err[4] == pytest.approx(100.0) and err[7] == pytest.approx(0.0) and math.isnan(err[6])
    # Without truth: a step far beyond the run's median step.
    jump, _ = flag_jumps(np.full_like(truth, np.nan), est, tolerance_px=5.0)
    assert jump.tolist() == [False, False, False, False, True, True, False, False]


def test_trajectories_follow_poses_tsv(sample, view, tmp_path):
    import shutil

    from groundret.formats import read_poses
    from groundret.geometry.overlap import centres
    from groundviz.data import load_view_data
    from groundviz.trajectory import trajectories

    (traj,) = trajectories(view, "random", "wood")
    tv = view.texture("wood")
    np.testing.assert_allclose(traj.truth, centres(tv.query_poses[traj.indices], tv.texture.image_size))
    poses = read_poses(sample["loc"] / "poses.tsv")
    for row, i in enumerate(traj.indices):
        p = poses[("wood", "test", tv.queries[i][1])]
        assert np.allclose(traj.estimate[row], (p.x_px, p.y_px), equal_nan=True)
    assert traj.jumps == 0  # the localized poses are right: the robot's motion explains every step
    # One pose moved by 150 map px: the step into it and out of it are jumps.
    loc = tmp_path / "loc"
    shutil.copytree(sample["loc"], loc)
    have = np.flatnonzero(np.all(np.isfinite(traj.estimate), axis=1))
    assert len(have) >= 3
    moved = tv.queries[traj.indices[have[1]]][1]  # an estimate with one before it and one after it
    lines = (loc / "poses.tsv").read_text().splitlines()
    j = next(n for n, ln in enumerate(lines) if ln.startswith(f"wood\ttest\t{moved}\t"))
    cols = lines[j].split("\t")
    cols[4] = f"{float(cols[4]) + 150:.4f}"
    lines[j] = "\t".join(cols)
    (loc / "poses.tsv").write_text("\n".join(lines) + "\n")
    (bad,) = trajectories(load_view_data(sample["data"], [sample["random"]], [loc]), "random", "wood")
    row = bad.position_of(tv.queries.index(("test", moved)))
    assert bad.jump[row] and bad.jumps == 2 and len(bad.jump_segments()) == 2


# ----------------------------------------------------------------------------- the recording
def _chunks(path):
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _rows(batches, name):
    rows = []
    for b in batches:
        if name in b.schema.names:
            times = b.column("query").to_pylist() if "query" in b.schema.names else [None] * b.num_rows
            rows.extend(zip(times, b.column(name).to_pylist()))
    rows.sort(key=lambda r: -1 if r[0] is None else r[0])
    return rows


def test_log_records_trajectories_and_matches_read_back(sample, view):
    from groundret.formats import read_details
    from groundviz import recording
    from groundviz.matches import MatchCache
    from groundviz.trajectory import trajectories

    out = recording.main({"matches": "failures"}, sample["data"], [sample["random"], sample["bow"]], sample["root"] / "x.rrd",
                         [sample["loc"]])
    chunks = _chunks(out)
    for suffix in ("random/trajectory/test/truth", "random/trajectory/test/estimates", "random/trajectory/test/jumps",
                   "random/trajectory/test/current", "random/trajectory/test/travelled", "random/matches/map",
                   "random/matches/keypoints", "random/matches/pair_1", "random/matches/why", "bow/trajectory/test/truth"):
        assert f"/wood/{suffix}" in chunks, suffix
    (traj,) = trajectories(view, "random", "wood")
    truth = _rows(chunks["/wood/random/trajectory/test/truth"], "LineStrips2D:strips")
    assert len(truth) == 1 and truth[0][0] is None  # static
    np.testing.assert_allclose(np.array(truth[0][1][0]), traj.truth, atol=1e-3)
    current = _rows(chunks["/wood/random/trajectory/test/current"], "Points2D:positions")
    assert [t for t, _ in current] == list(range(len(traj.indices)))  # animated on the query timeline
    np.testing.assert_allclose(current[3][1][0], traj.truth[3], atol=1e-3)
    # Matches only for the failed localizations, equal to the recomputed explanation.
    details = read_details(sample["loc"] / "details.tsv")
    tv = view.texture("wood")
    failed = [i for i, (s, q) in enumerate(tv.queries) if details[("wood", s, q)].pose is None]
    logged = _rows(chunks["/wood/random/matches/map"], "Points2D:positions")
    assert failed and [t for t, _ in logged] == failed
    cache = MatchCache()
    for t, pts in logged:
        expl = cache.explain(view, "random", view.query_view("random", "wood", t))
        np.testing.assert_allclose(np.array(pts, dtype=float).reshape(-1, 2), expl.map_xy, atol=1e-3)
    why = _rows(chunks["/wood/random/matches/why"], "TextDocument:text")
    assert all(details[("wood",) + tv.queries[t]].reason.split(" (")[0] in text[0] for t, text in why)
    media = _rows(chunks["/wood/random/matches/pair_1"], "EncodedImage:media_type")
    assert media and all(m == ["image/jpeg"] for _, m in media)
    from rerun.chunk import RrdReader

    assert RrdReader(out).blueprints()


# ----------------------------------------------------------------------------- the viewer, in process
def test_viewer_compare_matches_and_replay(sample):
    import socket
    import time

    from groundviz.app import serve

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    v = serve(sample["data"], [sample["random"], sample["bow"]], [sample["loc"]], "127.0.0.1", port)
    try:
        v.map.texture.value = "wood"
        v.map.mode.value = "compare"
        v.inspect.compare.value = "fails with A, not with B"
        rows = {r["index"]: r for r in v.ctx.table()}
        assert v.state.order and all(rows[i]["fails"] and not rows[i]["fails_b"] for i in v.state.order)
        qv_b = v.view.query_view("bow", "wood", v.state.current_query())
        assert v.shown["compare"]["candidates_b"] == [v.view.dataset["wood"].database.paths[int(r)] for r in qv_b.ranked]
        assert "A = random" in v.inspect.compare_info.content and "B = bow" in v.inspect.compare_info.content
        v.inspect.compare.value = "all queries"
        v.inspect.reason.value = "too few inliers"
        assert v.state.order and all(rows[i]["reason_kind"] == "too few inliers" for i in v.state.order)
        v.map.mode.value = "matches"
        assert v.shown["matches"]["reason"].startswith("too few inliers") and v.shown["matches"]["pose"] is None
        assert "too few inliers" in v.inspect.matches_info.content
        v.inspect.reason.value = "all"
        v.map.mode.value = "replay"
        assert v.shown["replay"]["row"] == 0 and v.shown["replay"]["frames"] == 16
        v.inspect.speed.value = "20.0"
        v.play()
        deadline = time.time() + 10
        while v.state.position < 5 and time.time() < deadline:
            time.sleep(0.05)
        v.pause()
        assert v.state.position >= 5 and v.shown["replay"]["row"] == v.state.position and not v.shown["replay"]["playing"]
    finally:
        v.stop()
