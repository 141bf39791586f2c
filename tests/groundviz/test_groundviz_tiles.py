"""The web viewer's detail tiles and footprints in view: what a camera sees, which tiles and
footprints it is sent (against a literal scan of every one), and a real Chromium page that zooms
in and gets them."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest


@pytest.fixture(scope="module")
def sample(pipeline_sample):
    return pipeline_sample


def _levels(sample, max_side=128):
    from groundret.data.dataset import load_dataset
    from groundviz.mosaic import MosaicConf, mosaic_levels

    tex = load_dataset(sample["data"])["wood"]
    return mosaic_levels(tex, MosaicConf(max_side=max_side, detail_side=512, detail_tile=64))


def _frame(levels):
    from groundviz.viewer.scene import MapFrame

    m = levels[0]
    h, w = m.image.shape
    quads = (m.origin + np.array([[[0, 0], [w, 0], [w, h], [0, h]]]) / m.scale)
    return MapFrame.around(quads, 10.0)


def test_camera_view_is_the_rectangle_under_the_camera(sample):
    from groundviz.viewer.tiles import camera_view

    frame = _frame(_levels(sample))
    fov, aspect = math.radians(60), 1.5
    centre = frame.centre + [30.0, -20.0]
    look = frame.world(centre)
    view = camera_view((look[0], look[1], 2.0), look, fov, aspect, 800, frame)
    height = 2 * 2.0 * math.tan(fov / 2) / frame.scale  # map px, top to bottom
    np.testing.assert_allclose((view.lo + view.hi) / 2, centre, atol=1e-9)
    np.testing.assert_allclose(view.hi - view.lo, [height * aspect, height], rtol=1e-9)
    assert view.screen_per_map == pytest.approx(800 / height)


def test_wanted_tiles_are_those_meeting_the_view_at_the_right_level(sample):
    from groundviz.viewer.tiles import View, wanted_tiles

    levels = _levels(sample)
    assert [max(m.image.shape) for m in levels] == [128, 256, 512]
    coarse = levels[0]
    lo = coarse.origin + np.array([40.0, 30.0]) / coarse.scale
    span = np.array([60.0, 40.0]) / coarse.scale  # map px
    # The coarse level is sharp enough: nothing is sent.
    assert wanted_tiles(levels, View(lo, lo + span, coarse.scale * 0.9), budget=16) == []
    # Twice the coarse resolution on screen: level 1's tiles, exactly those meeting the view.
    for screen, level in ((coarse.scale * 1.8, 1), (coarse.scale * 3.5, 2), (coarse.scale * 50, 2)):
        got = wanted_tiles(levels, View(lo, lo + span, screen), budget=64)
        m = levels[level]
        literal = []
        for r, c, tile in m.tiles():
            a = m.origin + np.array([c, r]) / m.scale
            b = a + np.array(tile.shape[::-1]) / m.scale
            if np.all(a <= lo + span) and np.all(b >= lo):
                literal.append((level, r, c))
        assert got == literal and got, (screen, level)
    # The whole map at 3.5x: the finest level's tiles are over the budget, level 1's are not.
    whole = View(coarse.origin, coarse.origin + np.array(coarse.image.shape[::-1]) / coarse.scale, coarse.scale * 3.5)
    level1 = len(list(levels[1].tiles()))
    assert len(list(levels[2].tiles())) > level1
    assert wanted_tiles(levels, whole, budget=level1) == [(1, r, c) for r, c, _ in levels[1].tiles()]
    assert wanted_tiles(levels, whole, budget=level1 - 1) == []  # over the budget everywhere: the coarse map only
    assert wanted_tiles(levels[:1], View(lo, lo + span, 1e9), budget=16) == []  # one level: no detail


def test_boxes_meeting_a_view_are_those_a_literal_loop_finds():
    from groundviz.viewer.tiles import boxes_meeting

    rng = np.random.default_rng(3)
    lo = rng.uniform(0, 100, (400, 2))
    hi = lo + rng.uniform(0, 20, (400, 2))
    for _ in range(20):
        a = rng.uniform(-10, 110, 2)
        b = a + rng.uniform(0, 40, 2)
        literal = [i for i in range(len(lo)) if lo[i][0] <= b[0] and hi[i][0] >= a[0] and lo[i][1] <= b[1] and hi[i][1] >= a[1]]
        assert boxes_meeting(lo, hi, a, b).tolist() == literal
    assert boxes_meeting(lo[:0], hi[:0], a, b).shape == (0,)


def _in_view_literal(quads, lo, hi):
    """Indices of the footprints (N, 4, 2) with a corner range meeting [lo, hi], one by one."""
    out = []
    for i, q in enumerate(quads):
        qlo, qhi = q.min(axis=0), q.max(axis=0)
        if all(qlo[d] <= hi[d] and qhi[d] >= lo[d] for d in range(2)):
            out.append(i)
    return out


@pytest.mark.browser
@pytest.mark.slow
def test_browser_zoomed_in_gets_detail_tiles_and_zoomed_out_drops_them(free_port, chromium, sample):
    from playwright.sync_api import sync_playwright

    from groundviz.app import serve
    from groundviz.browser import launch, open_viewer
    from groundviz.viewer.scene import place_focus
    from groundviz.viewer.state import ViewerConf
    from groundviz.viewer.tiles import client_view

    budget = 6  # footprints: fewer than the floor's references, so they follow the camera too
    v = serve(sample["data"], [sample["bow"]], [sample["loc"]], "127.0.0.1", free_port(),
              ViewerConf(map_side=64, detail_tile=64, detail_budget=16, footprint_budget=budget))
    try:
        v.set_texture("wood")
        with sync_playwright() as p:
            browser = launch(p)
            try:
                open_viewer(browser, v.url)
                deadline = time.time() + 30
                while not v.server.get_clients() and time.time() < deadline:
                    time.sleep(0.2)
                client = next(iter(v.server.get_clients().values()))
                detail = v.map.detail
                assert detail is not None
                # Far above the map: its coarse mosaic is sharp enough, nothing more is sent.
                place_focus(client.camera, v.state.frame, v.state.frame.centre, 40000.0)
                time.sleep(2)
                assert not detail.shown.get(client.client_id)
                sent = detail.sent
                # ... and every footprint is in view, more than the budget: none is sent.
                feet = v.map.in_view
                quads = v.ctx.texture_view.ref_footprints
                assert feet is not None and len(quads) > budget
                assert client.client_id not in feet.shown and feet.sent == 0
                assert "footprints appear where you zoom in" in v.map.legend.content
                # Zoom in on the middle of the map: a span of 40 map px fills the screen.
                place_focus(client.camera, v.state.frame, v.state.frame.centre, 40.0)
                deadline = time.time() + 30
                while not detail.shown.get(client.client_id) and time.time() < deadline:
                    time.sleep(0.2)
                tiles = dict(detail.shown[client.client_id])
                finest = detail.levels()[-1]
                assert tiles and {t[0] for t in tiles} == {len(detail.levels()) - 1}  # the finest level there
                assert len(tiles) <= 4 < len(list(finest.tiles()))  # only what is in view, not the whole level
                assert detail.sent - sent == len(tiles)  # each sent once
                # The footprints meeting the sent region around the view, as a literal loop finds them.
                deadline = time.time() + 30
                while client.client_id not in feet.shown and time.time() < deadline:
                    time.sleep(0.2)
                lo, hi, idx = feet.shown[client.client_id]
                view = client_view(client, v.state.frame)
                assert np.all(lo <= view.lo) and np.all(view.hi <= hi)
                assert 0 < len(idx) <= budget < len(quads)
                assert idx.tolist() == _in_view_literal(quads, lo, hi)
                assert feet.sent == len(idx)
                place_focus(client.camera, v.state.frame, v.state.frame.centre, 40000.0)
                deadline = time.time() + 30
                while (detail.shown.get(client.client_id) or client.client_id in feet.shown) and time.time() < deadline:
                    time.sleep(0.2)
                assert not detail.shown.get(client.client_id) and client.client_id not in feet.shown
            finally:
                browser.close()
    finally:
        v.stop()
