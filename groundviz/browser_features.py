"""README screenshot of the matches view on a blurred query: SIFT's matches beside the learned ones.

``python -m groundviz.browser_features DATA --retrievals R.tsv --localization LOC --texture wood
--sequence stress_blur --out assets/`` writes viewer_matches_learned.png: the first query of that
sequence that LOC (a SIFT localization) failed and the learned feature localizes on the same
candidates, else the first failed one.
"""
from __future__ import annotations

import time
from pathlib import Path

from groundviz.browser import launch, open_viewer, save_small_png, screenshot_main, wait_for_text


def screenshots(viewer, out: Path, texture: str, sequence: str, settle_s: float = 3.0) -> list[Path]:
    from playwright.sync_api import sync_playwright

    out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = launch(p)
        page = open_viewer(browser, viewer.url, 1400, 1500)
        page.get_by_text("Query and candidates").first.click()  # folded: room for the matches folder
        viewer.set_texture(texture)
        viewer.set_mode("matches")
        viewer.set_order(sort="file", failures_only=True, sequence=sequence)
        chosen = 0
        for position in range(len(viewer.state.order)):
            viewer.set_position(position)
            if viewer.shown["matches"]["pose"] is None and viewer.shown["matches"]["other"]["pose"] is not None:
                chosen = position
                break
        viewer.set_position(chosen)
        page.get_by_text("Matches", exact=True).first.click()
        wait_for_text(page, "on the same candidates", 120)
        page.get_by_text("on the same candidates").first.scroll_into_view_if_needed()
        time.sleep(settle_s)
        made = [save_small_png(page.screenshot(), out / "viewer_matches_learned.png")]
        browser.close()
    return made


def main(argv: list[str] | None = None) -> int:
    return screenshot_main(argv, "python -m groundviz.browser_features", __doc__.splitlines()[0],
                           {"texture": ("wood", "the texture whose query is shown"),
                            "sequence": ("stress_blur", "the sequence whose query is shown")}, 8092, screenshots)


if __name__ == "__main__":
    raise SystemExit(main())
