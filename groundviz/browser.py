"""Headless Chromium (Debian's ``chromium`` package) driven by Playwright: tests and README screenshots.

``python -m groundviz.browser DATA --retrievals A.tsv [--localization DIR] --out assets/`` writes
viewer_map.png, viewer_failure.png, viewer_overlap_debug.png and viewer_coverage.png.
"""
from __future__ import annotations

import argparse
import shutil
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--no-first-run",
                 # Several viewer pages at once: background pages must keep handling messages.
                 "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
                 "--disable-backgrounding-occluded-windows"]


def chromium_path() -> str | None:
    """Debian's chromium, or None where it is not installed."""
    if Path(CHROMIUM).exists():
        return CHROMIUM
    return shutil.which("chromium")


def launch(playwright, **kwargs):
    path = chromium_path()
    if path is None:
        raise RuntimeError("Debian's chromium is not installed (run: make browser-deps)")
    return playwright.chromium.launch(executable_path=path, args=CHROMIUM_ARGS, **kwargs)


def free_port() -> int:
    """A TCP port of 127.0.0.1 that is free now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def rerun_web_viewer(rrd: Path, timeout_s: float = 60.0) -> Iterator[str]:
    """Rerun's own web viewer (the rerun-sdk wheel's ``rerun --web-viewer``, served offline) with
    ``rrd`` loaded: yields the page's URL once its port answers; ends the viewer after."""
    import os
    import signal
    import socket
    import subprocess
    import sys

    web, grpc = free_port(), free_port()
    rerun = Path(sys.executable).with_name("rerun")
    proc = subprocess.Popen([str(rerun), "--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port", str(web), "--port", str(grpc),
                             str(rrd)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", web)) == 0:
                    break
            time.sleep(0.5)
        yield f"http://127.0.0.1:{web}?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    finally:
        # The ``rerun`` script runs the viewer binary as its child: end the whole process group,
        # or the viewer outlives its caller and keeps a core busy.
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)


def open_viewer(browser, url: str, width: int = 1280, height: int = 820, timeout_s: float = 60.0, close_notice: bool = True):
    """A page connected to the viewer, its GUI shown and the software-WebGL notice closed."""
    page = browser.new_page(viewport={"width": width, "height": height})
    page.goto(url)
    page.get_by_text("Texture", exact=True).first.wait_for(timeout=timeout_s * 1000)
    page.get_by_text("Connected").first.wait_for(timeout=timeout_s * 1000)
    if not close_notice:
        return page
    try:  # software WebGL (swiftshader) raises a notice over the map: close it
        page.locator("#webgl-software-rendering button").first.click(timeout=8000)
    except Exception:  # no notice (hardware WebGL): nothing to close
        pass
    return page


def wait_for_text(page, text: str, timeout_s: float = 20.0) -> None:
    page.get_by_text(text).first.wait_for(timeout=timeout_s * 1000)


def save_small_png(png: bytes, path: Path, colors: int = 256) -> Path:
    """A screenshot as a palette PNG (README-sized: a few hundred KB), written atomically."""
    import io

    from PIL import Image

    from groundret.io import atomic_write_bytes

    image = Image.open(io.BytesIO(png)).convert("RGB").quantize(colors=colors, method=Image.Quantize.FASTOCTREE,
                                                                   dither=Image.Dither.NONE)
    buf = io.BytesIO()
    image.save(buf, format="PNG", optimize=True)
    return atomic_write_bytes(path, buf.getvalue())


def screenshots(viewer, out: Path, texture_map: str, texture_failure: str, settle_s: float = 3.0) -> list[Path]:
    """The four README views of ``viewer`` as PNGs under ``out``."""
    from playwright.sync_api import sync_playwright

    out.mkdir(parents=True, exist_ok=True)
    made = []
    with sync_playwright() as p:
        browser = launch(p)
        page = open_viewer(browser, viewer.url)

        def shot(name: str) -> None:
            time.sleep(settle_s)
            path = out / name
            save_small_png(page.screenshot(), path)
            made.append(path)

        viewer.set_texture(texture_map)
        viewer.set_position(0)
        shot("viewer_map.png")
        viewer.set_texture(texture_failure)
        # failures only, worst first, of the first method that has a failure on that floor
        failing = [m for m in viewer.view.methods if any(r["failure"] for r in viewer.view.query_table(m, texture_failure))]
        first = viewer.state.method
        if failing:
            viewer.set_method(failing[0])
        viewer.set_order(sort="recall", failures_only=True)
        shot("viewer_failure.png")
        viewer.set_method(first)
        viewer.set_order(sort="file", failures_only=False)
        viewer.set_position(0)
        qv = viewer.view.query_view(viewer.state.method, viewer.state.texture, viewer.state.current_query())
        partial = [int(r) for r, o in zip(qv.ranked, qv.overlaps) if 0.2 < o < 0.6]
        viewer.set_mode("overlap debug")
        if partial:
            viewer.select_reference(partial[0])
        page.get_by_text("Query and candidates").first.click()
        page.get_by_text("Overlap debug", exact=True).first.click()
        shot("viewer_overlap_debug.png")
        page.get_by_text("Overlap debug", exact=True).first.click()
        viewer.set_mode("coverage")
        shot("viewer_coverage.png")
        browser.close()
    return made


def screenshot_main(argv: list[str] | None, prog: str, description: str, options: dict[str, tuple[str, str]], port: int,
                    take: Callable[..., list[Path]]) -> int:
    """The screenshot scripts' command line: ``DATA --retrievals A.tsv[,B.tsv] [--localization
    DIR[,DIR]]``, the script's own string ``options`` (name -> (default, help); passed to ``take``
    after the viewer and the output folder, in this order) and ``--out``. The viewer is served
    on 127.0.0.1:``port`` for the shots and stopped after; each PNG's path is printed."""
    from groundviz.app import serve
    from groundviz.data import split_paths

    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("data", type=Path, help="the dataset folder the viewer serves")
    parser.add_argument("--retrievals", action="append", required=True,
                        help="RETRIEVALS.tsv files (comma-separated or repeated), as groundviz serve takes them")
    parser.add_argument("--localization", action="append", default=[],
                        help="localization folders (comma-separated or repeated; default none)")
    for name, (default, text) in options.items():
        parser.add_argument("--" + name.replace("_", "-"), default=default, help=f"{text} (default {default})")
    parser.add_argument("--out", type=Path, default=Path("assets"), help="folder of the PNGs (default assets)")
    args = parser.parse_args(argv)
    viewer = serve(args.data, split_paths(args.retrievals), split_paths(args.localization), "127.0.0.1", port)
    try:
        for path in take(viewer, args.out, *(getattr(args, name) for name in options)):
            print(path)
    finally:
        viewer.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    return screenshot_main(argv, "python -m groundviz.browser", __doc__.splitlines()[0],
                           {"map_texture": ("concrete", "the texture of the map view's shot"),
                            "failure_texture": ("wood", "the texture of the failure view's shot")}, 8090, screenshots)


if __name__ == "__main__":
    raise SystemExit(main())
