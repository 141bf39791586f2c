"""The golden pipeline on ``tiny`` (see ``tests/golden.py``), and the shipped checkpoints.

One run of every stage through the command line; its normalised outputs must equal the
committed expectation file by file. Regenerate that file with ``.venv/bin/python
tests/golden.py --update`` when a change means to change outputs, and review its diff.
"""
from __future__ import annotations

import json

import pytest

from golden import EXPECTED, run_pipeline

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def golden(tmp_path_factory) -> dict:
    return run_pipeline(tmp_path_factory.mktemp("golden"))


def test_every_output_equals_the_expectation(golden):
    expected = json.loads(EXPECTED.read_text(encoding="utf-8"))
    assert sorted(golden) == sorted(expected), "the set of output files changed"
    differ = [name for name in expected if golden[name] != expected[name]]
    assert not differ, f"{len(differ)} outputs differ from {EXPECTED.name}, first: {differ[:5]}"


def test_the_recording_holds_the_contract_entities(golden):
    entities = golden["out/recording.rrd"]
    for texture in ("carpet", "wood"):
        assert f"/{texture}/map" in entities or any(e.startswith(f"/{texture}/map/") for e in entities)
        assert any(e.startswith(f"/{texture}/query") for e in entities)
        assert any(e.startswith(f"/{texture}/dml/candidates") for e in entities)


# Each shipped model must beat random ranking on its own texture names by this margin of
# R_40@5 (tiny: 16 references, random ranking gives about 5/16). A corrupted or shuffled
# checkpoint falls to random; the CNN model is the weak one of the two (see its card).
SHIPPED_MARGIN = {"dml": 0.40, "dml_smallcnn": 0.08}


@pytest.mark.parametrize("name", sorted(SHIPPED_MARGIN))
def test_shipped_models_retrieve_well_above_random(golden, name):
    random_r40 = golden["out/evaluation/random/report.json"]["mean"]["recall"]["40"]
    report = golden[f"out/evaluation/{name}/report.json"]
    assert set(report["textures"]) == {"carpet", "coarse_asphalt", "concrete", "fine_asphalt", "tiles", "wood"}
    assert report["mean"]["recall"]["40"] >= random_r40 + SHIPPED_MARGIN[name], (report["mean"], random_r40)
    assert report["mean"]["failures"] == 0
