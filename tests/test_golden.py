"""The golden pipeline on ``tiny`` (see ``tests/golden.py``), and the shipped checkpoints.

One run of every stage through the command line; its normalised outputs must equal the
committed expectation file by file. Regenerate that file with ``.venv/bin/python
tests/golden.py --update`` when a change means to change outputs, and review its diff.
"""
from __future__ import annotations

import json

import pytest

from golden import EXPECTED, run_pipeline, same

pytestmark = pytest.mark.slow


def test_same_allows_another_machines_rounding_and_nothing_more():
    """The comparison of ``tests/golden.py``: last-digit float noise and one-gray-level pixels
    pass; a changed name, a changed count, a distance 1 % off, a darker image block fail."""
    row = "carpet\ttest\ttest/000000.png\t2\tdatabase/000014.png\t0.0658896"
    assert same([row], [row.replace("0.0658896", "0.0658895")])
    assert not same([row], [row.replace("000014", "000015")])
    assert not same([row], [row.replace("0.0658896", "0.0665")])
    assert not same([row], [row, row])
    # a retrieval's distance: a product-quantiser code flip on another CPU passes, 1 % off fails
    tsv = "out/retrievals/dml.tsv"
    assert same([row], [row.replace("0.0658896", "0.0659880")], tsv) and not same([row], [row.replace("0.0658896", "0.0659880")])
    assert not same([row], [row.replace("0.0658896", "0.0665")], tsv)
    assert not same([row], [row.replace("000014", "000015")], tsv)
    assert same({"median_mm": 0.025122544714099977, "n": 16}, {"median_mm": 0.025122544714074158, "n": 16})
    assert not same({"n": 16}, {"n": 15}) and not same({"n": 16}, {"n": 16, "m": 1})
    assert not same({"ok": True}, {"ok": False}) and not same("a", "b")
    image = {"image": [120, 160], "blocks": "100.00 50.25"}
    assert same(image, {"image": [120, 160], "blocks": "100.30 50.00"})
    assert not same(image, {"image": [120, 160], "blocks": "98.00 50.25"})
    assert not same(image, {"image": [120, 161], "blocks": "100.00 50.25"})
    assert not same(image, {"image": [120, 160], "blocks": "100.00"})


@pytest.fixture(scope="module")
def golden(tmp_path_factory) -> dict:
    return run_pipeline(tmp_path_factory.mktemp("golden"))


def test_every_output_equals_the_expectation(golden):
    expected = json.loads(EXPECTED.read_text(encoding="utf-8"))
    assert sorted(golden) == sorted(expected), "the set of output files changed"
    differ = [name for name in expected if not same(golden[name], expected[name], name)]
    assert not differ, f"{len(differ)} outputs differ from {EXPECTED.name}, first: {differ[:5]}"


def test_the_recording_holds_the_contract_entities(golden):
    entities = golden["out/recording.rrd"]
    for texture in ("carpet", "wood"):
        assert f"/{texture}/map" in entities or any(e.startswith(f"/{texture}/map/") for e in entities)
        assert any(e.startswith(f"/{texture}/query") for e in entities)
        assert any(e.startswith(f"/{texture}/dml/candidates") for e in entities)


# Each shipped model must beat random ranking on its own texture names by this margin of
# R_40@5 (tiny: 16 references, random ranking gives about 5/16). A corrupted or shuffled
# checkpoint falls to random. "dml" is the
# default (the compact cnn-family model), "dml_netvlad" the NetVLAD model over SIFT.
SHIPPED_MARGIN = {"dml": 0.40, "dml_netvlad": 0.40}


@pytest.mark.parametrize("name", sorted(SHIPPED_MARGIN))
def test_shipped_models_retrieve_well_above_random(golden, name):
    random_r40 = golden["out/evaluation/random/report.json"]["mean"]["recall"]["40"]
    report = golden[f"out/evaluation/{name}/report.json"]
    assert set(report["textures"]) == {"carpet", "coarse_asphalt", "concrete", "fine_asphalt", "tiles", "wood"}
    assert report["mean"]["recall"]["40"] >= random_r40 + SHIPPED_MARGIN[name], (report["mean"], random_r40)
    assert report["mean"]["failures"] == 0
