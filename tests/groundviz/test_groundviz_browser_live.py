"""Issue 15 items 4 and 5 in a real headless Chromium (Debian's package): a click on a point of the
distance-against-overlap scatter opens its pair in overlap debug, an image file uploaded
through the page's upload button is retrieved, localized and shown with its pose, and a query
drawn on the map with two clicks is localized where it was drawn."""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "test-artifacts"



@pytest.fixture(scope="module")
def sample(pipeline_sample):
    return pipeline_sample


def _screen_of_world(client, world, size) -> tuple[float, float]:
    """Page px of a world point (the camera looks straight down)."""
    cam = np.asarray(client.camera.position, float)
    half = (cam[2] - world[2]) * math.tan(float(client.camera.fov) / 2)  # world units from centre to top edge
    w, h = size
    return w / 2 + (world[0] - cam[0]) / half * (h / 2), h / 2 - (world[1] - cam[1]) / half * (h / 2)


def _screen_of(v, client, xy_drawing, size) -> tuple[float, float]:
    """Page px of a drawing pixel of the scatter."""
    from groundviz.viewer.live_panel import SCATTER_SIZE, SCATTER_Z

    rect = v.live.scatter_rect()[0]
    s = SCATTER_SIZE[0] / float(rect[1, 0] - rect[0, 0])
    return _screen_of_world(client, v.state.frame.world(rect[0] + np.asarray(xy_drawing) / s, SCATTER_Z), size)


def _screen_of_map(v, client, xy, size) -> tuple[float, float]:
    """Page px of map point ``xy`` (on the plane z = 0)."""
    return _screen_of_world(client, v.state.frame.world(np.asarray(xy, float), 0.0), size)


@pytest.mark.browser
@pytest.mark.slow
def test_browser_scatter_click_opens_overlap_debug_and_upload_is_localized(free_port, chromium, sample, tmp_path):
    import cv2
    from playwright.sync_api import sync_playwright

    from groundviz.app import serve
    from groundviz.browser import launch, open_viewer, wait_for_text

    v = serve(sample["data"], [sample["bow"], sample["random"]], [sample["loc"]], "127.0.0.1", free_port())
    size = (1280, 820)
    try:
        with sync_playwright() as p:
            browser = launch(p)
            try:
                page = open_viewer(browser, v.url, *size)
                v.set_texture("wood")
                page.get_by_text("Query and candidates").first.click()  # folded: room for the other folders
                v.set_mode("distance vs overlap")
                page.get_by_text("Distance vs overlap", exact=True).first.click()
                wait_for_text(page, "mean |d - (1 - o)|")
                time.sleep(3.0)
                ARTIFACTS.mkdir(exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "scatter_browser.png"))
                # Click the most isolated query-candidate point (so that the nearest one is unambiguous).
                sets, _, layout = v.live.scatter_sets()
                cand = sets[0]
                xy = layout.to_px(0, cand.overlap, cand.distance)
                d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
                d[np.arange(len(d)), np.arange(len(d))] = np.inf
                j = int(np.argmax(d.min(1)))
                assert d[j].min() > 12, "no isolated point to click"
                client = next(iter(v.server.get_clients().values()))
                sx, sy = _screen_of(v, client, xy[j], size)
                assert 0 < sx < size[0] * 0.7 and 0 < sy < size[1], (sx, sy)
                page.mouse.click(sx, sy)
                deadline = time.time() + 20
                while v.state.opened is None and time.time() < deadline:
                    time.sleep(0.1)
                with v.lock:  # the click's render has finished
                    assert v.state.mode == "overlap debug", v.shown.get("scatter_click")
                    assert v.state.opened["a"] == int(cand.a[j]) and v.state.opened["b"] == int(cand.b[j])
                    assert v.shown["reference"] == int(cand.b[j]) and v.shown["index"] == int(cand.a[j])
                page.get_by_text("Overlap debug", exact=True).first.click()
                wait_for_text(page, f"overlap o(q, r) = {cand.overlap[j]:.4f}")
                page.screenshot(path=str(ARTIFACTS / "scatter_click_browser.png"))
                page.get_by_text("Overlap debug", exact=True).first.click()
                # Upload a test image through the page; the server retrieves and localizes it.
                v.set_method("bow")
                v.set_mode("retrieval")
                tex = v.view.texture("wood").texture
                seq = tex.sequences["test"]
                path = tmp_path / "upload_me.png"
                cv2.imwrite(str(path), tex.load_image(seq.paths[6]))
                page.get_by_text("Live query", exact=True).first.click()
                page.get_by_role("button", name="Upload image").first.wait_for(timeout=20000)
                page.locator("input[type=file]").first.set_input_files(str(path))
                wait_for_text(page, "live query upload_me.png", 120)
                live = v.shown["live"]
                centre = np.array([tex.image_size[0] / 2, tex.image_size[1] / 2, 1.0])
                np.testing.assert_allclose([live["x_px"], live["y_px"]], (seq.poses[6] @ centre)[:2], atol=2.0)
                wait_for_text(page, f"pose at ({live['x_px']:.1f}, {live['y_px']:.1f}) px")
                assert v.shown["query"] == "upload_me.png" and v.shown["override"]
                time.sleep(2.0)
                page.screenshot(path=str(ARTIFACTS / "live_upload_browser.png"))
                # Draw a query on the map: two clicks in the page, its centre and its heading.
                v.live.draw.value = True
                pose = seq.poses[6]
                drawn_centre = (pose @ centre)[:2]
                heading = drawn_centre + pose[:2, :2] @ np.array([0.4 * tex.image_size[0], 0.0])
                client = next(iter(v.server.get_clients().values()))
                for xy in (drawn_centre, heading):
                    sx, sy = _screen_of_map(v, client, xy, size)
                    assert 0 < sx < size[0] * 0.7 and 0 < sy < size[1], (sx, sy)
                    page.mouse.click(sx, sy)
                    time.sleep(0.5)
                wait_for_text(page, "live query drawn", 120)
                drawn, live = v.shown["drawn"], v.shown["live"]
                assert live["query"] == "drawn" and live["success"] and drawn["covered"] > 0.99
                # The clicks land within a few map px of where they were aimed.
                assert np.hypot(*(np.array(drawn["centre"]) - drawn_centre)) < 0.05 * tex.image_size[0]
                assert abs((np.degrees(np.arctan2(pose[1, 0], pose[0, 0])) - live["theta_deg"] + 180) % 360 - 180) < 3.0
                page.mouse.move(size[0] - 5, size[1] - 5)  # off the map: Viser tints a clickable node under the pointer
                time.sleep(2.0)
                page.screenshot(path=str(ARTIFACTS / "live_drawn_browser.png"))
            finally:
                browser.close()
    finally:
        v.stop()
