"""The viewers at warehouse scale: ``groundviz log`` of the 1,000 m^2 floor (``--full``; 41,209
references), its .rrd opened in Rerun's own web viewer in Chromium, and the Viser app's detail
tiles where a browser zooms in.

The floor is ``groundret synth --preset warehouse`` (one concrete texture at 160x120; 40 m^2
without ``--full``, 4 m^2 with ``--quick``). The retrievals are the random baseline's top 20: what
the viewers cost does not depend on the method. The log runs in a process of its own with a cold
cache (its mosaic levels built), for its wall time and peak memory. The web viewer's figure is
the time from loading the page until the map view shows the floor (Chromium with software WebGL,
swiftshader, polled every 2 s). The Viser rows: its start (data, overlap truth, map, first query),
the change of query (median and mean of 20, the first excluded), and a browser zoomed in on the
middle of the map: the tiles and reference footprints it was sent (at the overview and zoomed
in) and how long until it had the tiles. With ``--full`` the two screenshots go to ``assets/``.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import Row, bench_dataset, run_measured

SECTION = "viewer_scale"
REPO = Path(__file__).resolve().parents[1]
K = 20


def run(quick: bool = False, full: bool = False) -> list[Row]:
    area = 1000.0 if full else (4.0 if quick else 40.0)
    data = bench_dataset("warehouse", "concrete", area_m2=area)
    from groundret.data.dataset import load_dataset

    tex = load_dataset(data)["concrete"]
    method = "dml" if full else "random"
    tag = f"warehouse {area:g} m^2, {len(tex.database):,} refs, {len(tex.sequences['test'])} queries, {method} top {K}"
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="groundviz-scale-") as tmp:
        tmp = Path(tmp)
        env = {"GROUNDRET_CACHE": str(tmp / "cache")}  # a cold cache: the log builds its mosaic levels
        tsv = tmp / f"{method}.tsv"
        run_measured([sys.executable, "-m", "groundret", "retrieve", str(data), "--method", method, "--k", str(K),
                      "--out", str(tsv)], env=env)
        rrd = tmp / "warehouse.rrd"
        seconds, peak, _ = run_measured([sys.executable, "-m", "groundviz", "log", str(data), "--retrievals", str(tsv),
                                         "--out", str(rrd)], env=env)
        from groundviz.mosaic import level_sides

        sides = level_sides(tex)
        rows += [Row(SECTION, f"{tag}: groundviz log, cold cache", seconds, "s",
                     f"peak RSS {peak:,.0f} MiB; mosaic levels of {', '.join(f'{s:,}' for s in sides)} px", {"peak_rss_mib": peak}),
                 Row(SECTION, f"{tag}: recording size", rrd.stat().st_size / 2**20, "MiB", "target <= 300 MB")]
        opened, shot = rerun_web_open(rrd)
        if full:
            from groundviz.browser import save_small_png

            save_small_png(shot, REPO / "assets" / "viewer_warehouse_rerun.png")
        rows.append(Row(SECTION, f"{tag}: Rerun web viewer, page load to the map drawn", opened, "s",
                        "Chromium, software WebGL (swiftshader); target <= 60 s"))
        rows += viser_rows(data, tsv, tag, env, REPO / "assets" / "viewer_warehouse_detail.png" if full else None)
    return rows


def floor_pixels(image: np.ndarray) -> int:
    """Pixels of drawn floor: mid-level and varying from pixel to pixel (the viewers' UI is flat)."""
    lum = image.astype(float).mean(-1)
    varying = np.zeros(lum.shape, bool)
    varying[1:-1, 1:-1] = (np.abs(lum[1:-1, 1:-1] - lum[:-2, 1:-1]) + np.abs(lum[1:-1, 1:-1] - lum[1:-1, :-2])) > 6
    return int(np.sum(varying & (lum > 20) & (lum < 235)))


def _png(page) -> tuple[bytes, np.ndarray]:
    import cv2

    png = page.screenshot()
    return png, cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def _until_floor(page, box: tuple[float, float, float, float], pixels: int, deadline: float) -> bool:
    """Poll screenshots every 2 s until the part ``box`` (top, bottom, left, right as fractions of
    the page) shows more than ``pixels`` of drawn floor (``floor_pixels``); False past ``deadline``."""
    top, bottom, left, right = box
    while time.time() < deadline:
        time.sleep(2)
        _, image = _png(page)
        h, w = image.shape[:2]
        if floor_pixels(image[int(top * h):int(bottom * h), int(left * w):int(right * w)]) > pixels:
            return True
    return False


def rerun_web_open(rrd: Path, timeout_s: float = 300.0) -> tuple[float, bytes]:
    """Seconds from loading Rerun's web viewer page until its map view shows the floor, and a
    screenshot once the query panel shows its image too (the map is the first entity to stream
    in, the queries come after) and the view has settled (``settled_png``)."""
    from playwright.sync_api import sync_playwright

    from groundviz.browser import launch, rerun_web_viewer

    with rerun_web_viewer(rrd) as url, sync_playwright() as p:
        browser = launch(p)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            t0 = time.time()
            page.goto(url)
            if not _until_floor(page, (0.13, 0.70, 0.17, 0.50), 60_000, t0 + timeout_s):  # the map view
                raise RuntimeError(f"Rerun's web viewer did not draw the map within {timeout_s:.0f} s")
            opened = time.time() - t0
            if not _until_floor(page, (0.11, 0.30, 0.53, 0.76), 5_000, t0 + timeout_s):  # the query panel
                raise RuntimeError(f"Rerun's web viewer did not draw the query image within {timeout_s:.0f} s")
            return opened, settled_png(page)
        finally:
            browser.close()


def settled_png(page, every_s: float = 3.0, timeout_s: float = 180.0) -> bytes:
    """A screenshot once two taken ``every_s`` apart agree (mean absolute difference under half a
    grey level): the viewer has drawn what it had streamed. RuntimeError past ``timeout_s``."""
    image = _png(page)[1]
    t0 = time.time()
    while time.time() < t0 + timeout_s:
        time.sleep(every_s)
        next_png, next_image = _png(page)
        if next_image.shape == image.shape and np.abs(next_image.astype(float) - image).mean() < 0.5:
            return next_png
        image = next_image
    raise RuntimeError(f"the view did not settle within {timeout_s:.0f} s")


def _footprints_sent(viewer, client) -> int:
    """How many reference footprints ``client``'s scene holds now: all of them on a map within the
    footprint budget, else those the camera brought (``ViewFootprints``)."""
    feet = viewer.map.in_view
    if feet is None:
        return len(viewer.ctx.texture_view.ref_footprints)
    shown = feet.shown.get(client.client_id)
    return 0 if shown is None else len(shown[2])


def viser_rows(data: Path, tsv: Path, tag: str, env: dict, screenshot: Path | None) -> list[Row]:
    """The Viser app on the floor: start, change of query, and a browser zoomed in on the middle."""
    from playwright.sync_api import sync_playwright

    from groundviz.app import benchmark_query_change, serve
    from groundviz.browser import free_port, launch, open_viewer
    from groundviz.viewer.scene import place_focus

    saved = {name: os.environ.get(name) for name in env}
    os.environ.update(env)  # the log's cache: its mosaic levels
    t0 = time.perf_counter()
    viewer = serve(data, [tsv], [], "127.0.0.1", free_port())
    start = time.perf_counter() - t0
    try:
        benchmark_query_change(viewer, n=1)  # warm-up
        change = benchmark_query_change(viewer, n=20)
        rows = [Row(SECTION, f"{tag}: Viser viewer start (load, overlap truth, map, first query)", start, "s"),
                Row(SECTION, f"{tag}: Viser change of query, median", change["median_ms"], "ms", "in-process, no browser"),
                Row(SECTION, f"{tag}: Viser change of query, mean", change["mean_ms"], "ms")]
        with sync_playwright() as p:
            browser = launch(p)
            try:
                page = open_viewer(browser, viewer.url)
                deadline = time.time() + 30
                while not viewer.server.get_clients() and time.time() < deadline:
                    time.sleep(0.2)
                client = next(iter(viewer.server.get_clients().values()))
                time.sleep(3)
                detail, feet = viewer.map.detail, viewer.map.in_view
                before = len(detail.shown.get(client.client_id, {})) if detail else 0
                feet_before = _footprints_sent(viewer, client)
                t0 = time.perf_counter()
                place_focus(client.camera, viewer.state.frame, viewer.state.frame.centre, 600.0)  # 600 map px top to bottom
                while detail and not detail.shown.get(client.client_id) and time.perf_counter() - t0 < 120:
                    time.sleep(0.1)
                zoomed = time.perf_counter() - t0
                tiles = len(detail.shown.get(client.client_id, {})) if detail else 0
                while feet is not None and client.client_id not in feet.shown and time.perf_counter() - t0 < 120:
                    time.sleep(0.1)
                feet_zoomed = _footprints_sent(viewer, client)
                total = sum(len(list(m.tiles())) for m in detail.levels()[1:]) if detail else 0
                if screenshot is not None:
                    from groundviz.browser import save_small_png

                    time.sleep(4)
                    save_small_png(page.screenshot(), screenshot)
            finally:
                browser.close()
        rows.append(Row(SECTION, f"{tag}: Viser zoomed in on 600 map px, detail tiles sent", tiles, "tiles",
                        f"of {total:,} in the finer levels; {before} at the overview; {zoomed:.2f} s until they were sent "
                        "(the first zoom builds or reads the finer levels)"))
        refs = len(viewer.ctx.texture_view.ref_footprints)
        budget = f"of {refs:,}; at most {viewer.conf.footprint_budget:,} a browser"
        rows.append(Row(SECTION, f"{tag}: Viser reference footprints sent at the overview", feet_before, "footprints", budget))
        rows.append(Row(SECTION, f"{tag}: Viser reference footprints sent zoomed in on 600 map px", feet_zoomed, "footprints", budget))
        return rows
    finally:
        viewer.stop()
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
