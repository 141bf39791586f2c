"""groundviz serve: the Viser app in-process, its binding, and a real headless Chromium (Debian's package)."""
from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from groundviz.sample import make_sample

REPO = Path(__file__).resolve().parents[2]



@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    made = make_sample(tmp_path_factory.mktemp("gvs"))
    return {"data": made["data"], "retrievals": [made["oracle"], made["shuffled"]], "loc": [made["loc"]]}


@pytest.fixture
def viewer(free_port, sample):
    from groundviz.app import serve

    v = serve(sample["data"], sample["retrievals"], sample["loc"], "127.0.0.1", free_port())
    yield v
    v.stop()


def _listening(port: int) -> list[str]:
    import psutil

    return [c.laddr.ip for c in psutil.Process().net_connections(kind="tcp") if c.status == psutil.CONN_LISTEN and c.laddr.port == port]


# ----------------------------------------------------------------------------- in process
def test_binds_loopback_by_default_and_host_when_asked(free_port, sample):
    from groundviz.app import serve

    port = free_port()
    v = serve(sample["data"], sample["retrievals"][:1], [], port=port)
    try:
        assert _listening(v.server.get_port()) == ["127.0.0.1"]
        assert v.url == f"http://127.0.0.1:{v.server.get_port()}"
        # A taken port moves to the next one; the URL says the real one.
        w = serve(sample["data"], sample["retrievals"][:1], [], port=v.server.get_port())
        try:
            assert w.server.get_port() != v.server.get_port() and str(w.server.get_port()) in w.url
        finally:
            w.stop()
    finally:
        v.stop()
    v = serve(sample["data"], sample["retrievals"][:1], [], host="127.0.0.2", port=free_port())
    try:
        assert _listening(v.server.get_port()) == ["127.0.0.2"]
    finally:
        v.stop()
    assert _listening(port) == []  # stop() frees the port


def test_query_control_changes_what_is_shown(viewer):
    first = dict(viewer.shown)
    assert first["texture"] == "concrete" and first["method"] == "oracle" and first["query"] == "test/00000.png"
    viewer.map.query.value = 3  # as a browser would: fires on_update in-process
    assert viewer.shown["query"] == "test/00003.png" and viewer.shown["candidates"] != first["candidates"]
    tv = viewer.view.texture("concrete")
    qv = viewer.view.query_view("oracle", "concrete", 3)
    assert viewer.shown["candidates"] == [tv.texture.database.paths[int(r)] for r in qv.ranked]
    assert "test/00003.png" in viewer.map.info.content
    viewer.map.method.value = "shuffled"
    assert viewer.shown["method"] == "shuffled" and viewer.shown["position"] == 0
    viewer.map.texture.value = "wood"
    assert viewer.shown["texture"] == "wood"


def test_failures_filter_and_sorting(viewer):
    from groundviz.data import order_queries

    viewer.set_method("shuffled")
    assert viewer.map.method.value == "shuffled"  # the control follows a change made from code
    table = viewer.view.query_table("shuffled", "concrete")
    viewer.map.failures.value = True
    assert viewer.state.order == [r["index"] for r in table if r["failure"]]
    viewer.map.failures.value = False
    viewer.map.sort.value = "recall (worst first)"
    recalls = [next(r["recall"] for r in table if r["index"] == i) for i in viewer.state.order]
    assert recalls == sorted(recalls) and viewer.state.order == order_queries(table, "recall")
    viewer.set_method("oracle")
    viewer.map.sort.value = "localization error (worst first)"
    errors = [next(r["translation_error_mm"] for r in viewer.ctx.table() if r["index"] == i) for i in viewer.state.order]
    assert np.isnan(errors[0])  # unlocalized first, then the largest error
    finite = [e for e in errors if not np.isnan(e)]
    assert finite == sorted(finite, reverse=True)


def test_controls_follow_changes_made_from_code(viewer):
    viewer.set_order(failures_only=False)
    viewer.set_position(2)
    assert int(viewer.map.query.value) == 2 and viewer.state.position == 2
    viewer.map.query.value = 1  # and the other way round
    assert viewer.state.position == 1 and viewer.shown["position"] == 1


def test_no_query_to_show_hides_the_last_querys_labels_and_thumbnails(viewer):
    """A filter that keeps no query: nothing of the query shown before stays on screen."""
    viewer.set_order(failures_only=False)
    assert viewer.shown["thumbnails"] > 0 and viewer.map.sheet.visible
    viewer.set_order(reason="a reason no query has")
    assert viewer.state.order == [] and viewer.shown["query"] is None
    assert viewer.shown["thumbnails"] == 0 and not viewer.map.sheet.visible
    viewer.set_order(reason="all")
    assert viewer.shown["thumbnails"] > 0 and viewer.map.sheet.visible


def test_click_selects_reference_and_overlap_debug(viewer):
    from types import SimpleNamespace

    from groundret.geometry.overlap import footprints, pair_overlap

    tv = viewer.view.texture("concrete")
    target = 14
    centre = tv.ref_centres[target]
    # A click ray from above, through the reference's centre, as the browser sends it.
    w = viewer.world(centre)
    event = SimpleNamespace(ray_origin=(w[0] + 0.1, w[1] - 0.2, 5.0), ray_direction=(-0.1 / 5, 0.2 / 5, -1.0))
    viewer.on_map_click(event)
    assert viewer.state.reference == target and viewer.shown["reference"] == target
    assert int(viewer.debug.reference.value) == target
    viewer.map.mode.value = "overlap debug"
    size = tv.texture.image_size
    qpose = tv.query_pose(viewer.state.current_query())
    o = pair_overlap(footprints(qpose, size), footprints(tv.texture.database.poses[target], size))[0]
    assert viewer.shown["debug_overlap"] == pytest.approx(o)
    assert f"{o:.4f}" in viewer.debug.info.content
    viewer.debug.reference.value = 0  # the number box picks any reference
    o0 = pair_overlap(footprints(qpose, size), footprints(tv.texture.database.poses[0], size))[0]
    assert viewer.state.reference == 0 and viewer.shown["debug_overlap"] == pytest.approx(o0)
    # A click outside every footprint selects nothing.
    far = viewer.world(tv.ref_footprints.reshape(-1, 2).min(0) - 500)
    viewer.on_map_click(SimpleNamespace(ray_origin=(far[0], far[1], 5.0), ray_direction=(0.0, 0.0, -1.0)))
    assert viewer.state.reference == 0
    viewer.map.mode.value = "coverage"
    assert viewer.map.coverage_layer.visible and viewer.map.coverage_info.visible


def test_benchmark_query_change_runs(viewer):
    from groundviz.app import benchmark_query_change

    out = benchmark_query_change(viewer, n=5)
    assert out["n"] == 5 and out["median_ms"] > 0  # a timing, not a timed test: see benchmarks


# ----------------------------------------------------------------------------- real browser
@pytest.mark.browser
@pytest.mark.slow
def test_browser_connects_and_query_control_drives_server(chromium, viewer, tmp_path):
    from playwright.sync_api import sync_playwright

    from groundviz.browser import launch, open_viewer, wait_for_text

    with sync_playwright() as p:
        browser = launch(p)
        try:
            page = open_viewer(browser, viewer.url)
            for label in ("Texture", "Method", "Query", "Failures only"):
                assert page.get_by_text(label, exact=True).count() >= 1, label
            wait_for_text(page, "test/00000.png")
            assert viewer.shown["query"] == "test/00000.png"
            slider = page.get_by_role("slider").first
            slider.focus()
            page.keyboard.press("ArrowRight")
            page.keyboard.press("ArrowRight")
            deadline = time.time() + 20
            while viewer.shown["query"] != "test/00002.png" and time.time() < deadline:
                time.sleep(0.1)
            assert viewer.shown["query"] == "test/00002.png"  # the server followed the browser's control
            wait_for_text(page, "test/00002.png")              # and the page shows the new query
            assert page.get_by_text("test/00000.png").count() == 0
            time.sleep(1.0)
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot))
            artifacts = REPO / "test-artifacts"
            artifacts.mkdir(exist_ok=True)
            (artifacts / "viewer_browser_test.png").write_bytes(shot.read_bytes())
            assert shot.stat().st_size > 10_000
        finally:
            browser.close()


@pytest.mark.browser
@pytest.mark.slow
def test_several_pages_and_one_that_drops_mid_update(chromium, viewer):
    """Load test (issue 8 item 5): three pages at once; one closes while updates stream; the others keep being served."""
    from playwright.sync_api import sync_playwright

    from groundviz.browser import launch, open_viewer, wait_for_text

    with sync_playwright() as p:
        browser = launch(p)
        try:
            pages = [browser.new_page(viewport={"width": 900, "height": 600}) for _ in range(3)]
            for page in pages:  # all three load at once
                page.goto(viewer.url, wait_until="commit")
            for page in pages:
                wait_for_text(page, "test/00000.png", 90)
            deadline = time.time() + 20
            while len(viewer.server.get_clients()) < 3 and time.time() < deadline:
                time.sleep(0.1)
            assert len(viewer.server.get_clients()) == 3
            stop = threading.Event()
            errors: list[BaseException] = []

            def churn() -> None:
                i = 0
                try:
                    while not stop.is_set():
                        viewer.set_position(i % 6)
                        i += 1
                        time.sleep(0.02)  # a fast user, not a flood the pages would take minutes to drain
                except BaseException as exc:  # noqa: BLE001 - reported below
                    errors.append(exc)

            worker = threading.Thread(target=churn)
            worker.start()
            time.sleep(0.5)
            pages[0].close()  # disconnects mid-update
            time.sleep(1.0)
            stop.set()
            worker.join(timeout=30)
            assert not worker.is_alive() and not errors, errors
            deadline = time.time() + 20
            while len(viewer.server.get_clients()) != 2 and time.time() < deadline:
                time.sleep(0.1)
            assert len(viewer.server.get_clients()) == 2
            viewer.set_position(4)
            for page in pages[1:]:
                wait_for_text(page, "test/00004.png")
            # A fresh page still connects and sees the current query.
            late = open_viewer(browser, viewer.url, 900, 600, close_notice=False)
            wait_for_text(late, "test/00004.png")
        finally:
            browser.close()
