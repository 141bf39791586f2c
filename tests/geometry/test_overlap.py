"""Exact overlap: analytic cases, agreement with a slow shapely loop, pruning, properties."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundret.geometry.overlap import (
    candidate_pairs,
    clip_convex,
    footprints,
    intersection_area,
    intersection_polygon,
    overlap_matrix,
    overlap_shapely,
    pair_overlap,
    signed_area,
)

W, H = 320, 240


def pose(x: float, y: float, theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def about_centre(theta: float, size=(W, H)) -> np.ndarray:
    cx, cy = size[0] / 2, size[1] / 2
    return pose(cx, cy, 0) @ pose(0, 0, theta) @ pose(-cx, -cy, 0)


def one(q: np.ndarray, r: np.ndarray, size=(W, H)) -> float:
    return float(overlap_matrix(q[None], r[None], size).toarray()[0, 0])


def test_same_pose_is_one():
    assert one(pose(10, 20, 0.3), pose(10, 20, 0.3)) == pytest.approx(1.0, abs=1e-12)


def test_shift_by_half_width_is_half():
    assert one(pose(0, 0, 0), pose(W / 2, 0, 0)) == pytest.approx(0.5, abs=1e-12)
    rot = 0.7
    shift = pose(0, 0, rot) @ pose(W / 2, 0, 0)  # half a width along the image's own x axis
    assert one(pose(0, 0, rot), shift) == pytest.approx(0.5, abs=1e-12)


def test_rotation_by_90_about_centre_is_square_in_rectangle():
    # The rotated H x W footprint cuts an H x H square out of the W x H one.
    assert one(pose(0, 0, 0), about_centre(np.pi / 2)) == pytest.approx(H * H / (W * H), abs=1e-12)


@pytest.mark.parametrize("other", [pose(1000, 0, 0), pose(W, 0, 0), pose(0, H, 0), pose(W, H, 0), pose(-W - 1, 0, 1.0)])
def test_disjoint_and_touching_are_zero(other):
    assert one(pose(0, 0, 0), other) == pytest.approx(0.0, abs=1e-12)


def test_overlap_is_normalised_by_the_query():
    # A reference twice as large (scaled pose) containing the query: o(q, r) = 1, o(r, q) = 1/4.
    big = np.diag([2.0, 2.0, 1.0]) @ pose(-W / 4, -H / 4, 0)
    q = pose(0, 0, 0)
    fq, fr = footprints(q, (W, H)), footprints(big, (W, H))
    assert pair_overlap(fq, fr)[0] == pytest.approx(1.0)
    assert pair_overlap(fr, fq)[0] == pytest.approx(0.25)


def random_poses(rng: np.random.Generator, n: int, extent: float, mirror_every: int = 0) -> np.ndarray:
    out = np.stack([pose(*rng.uniform(0, extent, 2), rng.uniform(-np.pi, np.pi)) for _ in range(n)])
    if mirror_every:
        out[::mirror_every, :, 0] *= -1  # left-handed poses must work too
    return out


def test_agrees_with_shapely_on_thousands_of_random_pairs():
    rng = np.random.default_rng(1)
    q = random_poses(rng, 60, 500)
    r = random_poses(rng, 60, 500, mirror_every=4)
    fast = overlap_matrix(q, r, (W, H)).toarray()
    slow = overlap_shapely(q, r, (W, H))
    assert (slow > 0).sum() > 500  # the case really exercises intersections
    np.testing.assert_allclose(fast, slow, atol=1e-9, rtol=0)


def test_pruning_never_drops_an_overlapping_pair():
    rng = np.random.default_rng(2)
    q = footprints(random_poses(rng, 40, 2000), (W, H))
    r = footprints(random_poses(rng, 300, 2000), (W, H))
    qi, ri = candidate_pairs(q, r)
    kept = set(zip(qi.tolist(), ri.tolist()))
    all_q, all_r = np.meshgrid(np.arange(40), np.arange(300), indexing="ij")
    o = pair_overlap(q[all_q.ravel()], r[all_r.ravel()])
    touching = {(a, b) for a, b, v in zip(all_q.ravel(), all_r.ravel(), o) if v > 0}
    assert touching and touching <= kept
    assert len(kept) < 40 * 300 / 4  # and it does prune


def test_intersection_polygon_area_matches():
    rng = np.random.default_rng(3)
    a = footprints(random_poses(rng, 200, 300), (W, H))
    b = footprints(random_poses(rng, 200, 300), (W, H))
    verts, counts = clip_convex(a, b)
    np.testing.assert_allclose(np.abs(signed_area(verts, counts)), intersection_area(a, b), atol=1e-6)
    poly = intersection_polygon(pose(0, 0, 0), pose(W / 2, 0, 0), (W, H))
    assert abs(signed_area(poly[None])[0]) == pytest.approx(W * H / 2)


def test_empty_inputs_give_empty_outputs():
    assert overlap_matrix(np.zeros((0, 3, 3)), random_poses(np.random.default_rng(0), 3, 10), (W, H)).shape == (0, 3)
    assert overlap_matrix(random_poses(np.random.default_rng(0), 3, 10), np.zeros((0, 3, 3)), (W, H)).shape == (3, 0)
    assert pair_overlap(np.zeros((0, 4, 2)), np.zeros((0, 4, 2))).shape == (0,)


# Values under 1e-9 (pixels, radians) are taken as 0: at coordinates near 1e-289, GEOS (shapely's
# engine, the reference here) misjudges the intersection (see the test below).
finite = st.floats(-2000, 2000, allow_nan=False).map(lambda v: 0.0 if abs(v) < 1e-9 else v)
angle = st.floats(-np.pi, np.pi, allow_nan=False).map(lambda v: 0.0 if abs(v) < 1e-9 else v)


def test_footprints_touching_at_a_corner_do_not_overlap_even_at_tiny_coordinates():
    """Two footprints turned 2 rad apart about one shared corner meet only there: overlap 0, for
    a corner at 0 and at 5.6e-289 (where shapely reported 0.85, the example Hypothesis found)."""
    e = 5.6027460621731475e-289
    assert one(pose(0, 0, 0), pose(0, 0, 2.0)) == 0.0
    assert one(pose(e, e, e), pose(0, e, 2.0)) == 0.0
    assert one(pose(0, 0, 0), pose(0, 0, 1.0)) == pytest.approx(overlap_shapely(pose(0, 0, 0)[None], pose(0, 0, 1.0)[None], (W, H))[0, 0])


@settings(max_examples=150, deadline=None)
@given(x=finite, y=finite, t=angle, x2=finite, y2=finite, t2=angle)
def test_property_bounds_and_shapely(x, y, t, x2, y2, t2):
    q, r = pose(x, y, t), pose(x2, y2, t2)
    value = one(q, r)
    assert 0.0 <= value <= 1.0
    assert value == pytest.approx(overlap_shapely(q[None], r[None], (W, H))[0, 0], abs=1e-9)
    # Same-size footprints: the intersection is symmetric, so is the overlap.
    assert value == pytest.approx(one(r, q), abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(x=finite, y=finite, t=angle, dx=finite, dy=finite)
def test_property_rigid_motion_invariance(x, y, t, dx, dy):
    q, r = pose(0, 0, 0), pose(x / 10, y / 10, t)
    moved = pose(dx, dy, t / 3)
    assert one(moved @ q, moved @ r) == pytest.approx(one(q, r), abs=1e-9)
