"""The inspection views in a real headless Chromium (Debian's package): compare, matches and replay in
the Viser viewer (the play button clicked in the page), and a recording opened in Rerun's own web viewer."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "test-artifacts"



@pytest.fixture(scope="module")
def sample(pipeline_sample):
    return pipeline_sample


def _png(page, name: str) -> np.ndarray:
    import cv2

    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path))
    return cv2.imread(str(path))[..., ::-1]


def _near(image: np.ndarray, rgb, tol: int = 40) -> int:
    return int(np.sum(np.all(np.abs(image.astype(int) - np.array(rgb)) <= tol, axis=-1)))


@pytest.mark.browser
@pytest.mark.slow
def test_browser_compare_matches_and_replay(free_port, chromium, sample):
    from playwright.sync_api import sync_playwright

    from groundviz.app import serve
    from groundviz.browser import launch, open_viewer, wait_for_text

    v = serve(sample["data"], [sample["random"], sample["bow"]], [sample["loc"]], "127.0.0.1", free_port())
    try:
        with sync_playwright() as p:
            browser = launch(p)
            try:
                page = open_viewer(browser, v.url)
                for label in ("Filters", "Compare A / B", "Matches", "Replay"):
                    assert page.get_by_text(label, exact=True).count() >= 1, label
                # Compare: the filter keeps the queries that fail with A but not with B; the page says so.
                v.set_texture("wood")
                v.set_mode("compare")
                v.inspect.compare.value = "fails with A, not with B"
                page.get_by_text("Compare A / B", exact=True).first.click()
                wait_for_text(page, "fails with A, not with B)")
                wait_for_text(page, "B = bow")
                time.sleep(1.5)
                _png(page, "inspect_compare_browser.png")
                # Matches: a failed query's reason and the match lines in the panel's image.
                v.inspect.compare.value = "all queries"
                v.inspect.reason.value = "too few inliers"
                v.set_mode("matches")
                page.get_by_text("Matches", exact=True).first.click()
                wait_for_text(page, "ratio-tested matches")
                wait_for_text(page, "too few inliers")
                deadline = time.time() + 20  # until the panel's image shows match lines / points
                while True:
                    time.sleep(0.5)
                    shot = _png(page, "inspect_matches_browser.png")
                    drawn = _near(shot, (40, 230, 40)) + _near(shot, (240, 40, 40))
                    if drawn > 30 or time.time() > deadline:
                        break
                assert drawn > 30, drawn  # match lines / points drawn
                # Replay: the Play button clicked in the page moves the server through the path.
                v.inspect.reason.value = "all"
                v.set_mode("replay")
                v.inspect.speed.value = "10.0"
                page.get_by_text("Replay", exact=True).first.click()
                wait_for_text(page, "jumps the motion cannot explain")
                page.get_by_role("button", name="Play").first.click()
                deadline = time.time() + 20
                while v.state.position < 4 and time.time() < deadline:
                    time.sleep(0.1)
                page.get_by_role("button", name="Pause").first.click()
                deadline = time.time() + 10
                while v.player.playing and time.time() < deadline:
                    time.sleep(0.1)
                assert v.state.position >= 4 and not v.player.playing
                wait_for_text(page, f"frame {v.state.position + 1} of 16")
                time.sleep(1.0)
                _png(page, "inspect_replay_browser.png")
            finally:
                browser.close()
    finally:
        v.stop()


@pytest.mark.browser
@pytest.mark.slow
def test_rerun_web_viewer_opens_the_recording_and_draws_the_map(free_port, chromium, sample):
    """``rerun --web-viewer`` (the rerun-sdk wheel's own viewer, served offline) shows the recording's map."""
    from playwright.sync_api import sync_playwright

    from groundviz import recording
    from groundviz.browser import launch, rerun_web_viewer

    rrd = recording.main({"textures": ["wood"]}, sample["data"], [sample["random"]], sample["root"] / "web.rrd", [sample["loc"]])
    with rerun_web_viewer(rrd) as url, sync_playwright() as p:
        browser = launch(p)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            # Software WebGL needs tens of seconds before the first frame: poll the screenshot.
            found, deadline = 0, time.time() + 120
            while time.time() < deadline:
                time.sleep(2)
                shot = _png(page, "rerun_web_viewer_browser.png")
                h, w = shot.shape[:2]
                found = _map_pixels(shot[int(0.13 * h):int(0.70 * h), int(0.17 * w):int(0.50 * w)])  # the map view only
                if found > 20_000:
                    break
            assert found > 20_000, f"the map's mosaic is not drawn ({found} textured pixels)"
        finally:
            browser.close()


def _map_pixels(image: np.ndarray) -> int:
    """Pixels of gray floor texture: neutral colour, mid-level, and varying from pixel to pixel (the UI is flat)."""
    g = image.astype(int)
    neutral = (np.ptp(g, axis=-1) < 12) & (g.mean(-1) > 20) & (g.mean(-1) < 235)
    lum = g.mean(-1)
    varying = np.zeros_like(neutral)
    varying[1:-1, 1:-1] = (np.abs(lum[1:-1, 1:-1] - lum[:-2, 1:-1]) + np.abs(lum[1:-1, 1:-1] - lum[1:-1, :-2])) > 6
    return int(np.sum(neutral & varying))
