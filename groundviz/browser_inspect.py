"""README screenshots of the inspection views (compare, matches, replay) in headless Chromium.

``python -m groundviz.browser_inspect DATA --retrievals A.tsv,B.tsv --localization LOC_A,LOC_B --out assets/``
writes viewer_compare.png, viewer_matches.png and viewer_replay.png.
"""
from __future__ import annotations

import time
from pathlib import Path

from groundviz.browser import launch, open_viewer, save_small_png, screenshot_main, wait_for_text


def screenshots(viewer, out: Path, texture: str, sequence: str | None = None, settle_s: float = 3.0) -> list[Path]:
    from playwright.sync_api import sync_playwright

    out.mkdir(parents=True, exist_ok=True)
    made = []
    with sync_playwright() as p:
        browser = launch(p)
        page = open_viewer(browser, viewer.url, 1400, 900)

        def shot(name: str) -> None:
            time.sleep(settle_s)
            made.append(save_small_png(page.screenshot(), out / name))

        page.get_by_text("Query and candidates").first.click()  # folded: room for the inspection folders
        viewer.set_texture(texture)
        # compare: method A the one of the two that fails more queries on this floor, so that the
        # view of "A fails, B does not" has queries to show
        methods = list(viewer.view.methods)
        if len(methods) > 1:
            fails = {m: sum(bool(r["failure"]) for r in viewer.view.query_table(m, texture)) for m in methods[:2]}
            a, b = sorted(methods[:2], key=lambda m: -fails[m])
            viewer.set_method(a)
            viewer.set_method_b(b)
        viewer.set_mode("compare")
        viewer.set_order(sort="recall_diff", compare="a_not_b")
        page.get_by_text("Compare A / B", exact=True).first.click()
        wait_for_text(page, "B = ")
        shot("viewer_compare.png")
        page.get_by_text("Compare A / B", exact=True).first.click()
        # matches: a query that failed to localize where there is one, else the first query (localized)
        reasons = [r for r in viewer.inspect.reason.options if r not in ("all", "ok (localized)")]
        viewer.set_order(sort="file", compare="all", reason=reasons[0] if reasons else "all")
        viewer.set_mode("matches")
        page.get_by_text("Matches", exact=True).first.click()
        wait_for_text(page, "ratio-tested matches", 120)
        shot("viewer_matches.png")
        page.get_by_text("Matches", exact=True).first.click()
        viewer.set_order(reason="all", sequence=sequence or "all")
        viewer.set_mode("replay")
        viewer.set_position(min(12, len(viewer.state.order) - 1))
        page.get_by_text("Replay", exact=True).first.click()
        wait_for_text(page, "jumps the motion cannot explain")
        shot("viewer_replay.png")
        browser.close()
    return made


def main(argv: list[str] | None = None) -> int:
    return screenshot_main(argv, "python -m groundviz.browser_inspect", __doc__.splitlines()[0],
                           {"texture": ("wood", "the texture of the compare, matches and replay shots"),
                            "sequence": ("test_night", "the sequence the replay plays")}, 8091, screenshots)


if __name__ == "__main__":
    raise SystemExit(main())
