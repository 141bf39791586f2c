"""One set of localization defaults for every image size and exposure, and the real-photo check set.

The pixel parameters are fractions of the image width and the keypoint budget a density per
image area (``LocalizeConf.for_image``); detection runs on a contrast-stretched image. These
tests run the stage with its defaults, as a user would, on the same procedural ground
rendered at three resolutions, after a 4x gain drop, and on maps cut from real photographs.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from groundret.localization import localize as loc
from groundret.localization.conf import LocalizeConf

QUERIES = 4


@pytest.fixture(scope="module")
def worlds(tmp_path_factory) -> dict[tuple[int, int], Path]:
    """The tiny preset's concrete at three resolutions (the same ground, the same poses in mm)."""
    from groundret.data.synth.generate import generate

    out = {}
    for size in ((160, 120), (320, 240), (640, 480)):
        root = tmp_path_factory.mktemp(f"world{size[0]}") / "data"
        generate(root, preset="tiny", seed=0, textures=["concrete"], resolution=size)
        out[size] = root
    return out


def _localize(data: Path, out: Path, **conf) -> dict:
    loc.main({"mode": "all", "sequence": "test", "max_queries": QUERIES, **conf}, data, out)
    return json.loads((out / "localization.json").read_text(encoding="utf-8"))["textures"]["concrete"]


def test_pixel_parameters_scale_with_the_image():
    conf = LocalizeConf()
    small, base, big = (conf.for_image(s) for s in ((160, 120), (320, 240), (1288, 964)))
    assert base.cell_px == pytest.approx(40.0) and base.inlier_px == pytest.approx(4.0)
    assert base.feature.max_keypoints == 1000
    assert big.cell_px == pytest.approx(1288 * conf.cell) and big.feature.max_keypoints == round(1000 * (1288 * 964 / 76800) ** 0.5)
    assert small.inlier_px == pytest.approx(2.0) and small.feature.max_keypoints == 500
    assert conf.query_keypoints((40, 30)) == conf.min_keypoints  # a floor for very small images
    assert conf.reference_feature((320, 240)).max_keypoints == base.feature.max_keypoints
    explicit = LocalizeConf(cell_px=33.0).for_image((1288, 964))
    assert explicit.cell_px == 33.0


@pytest.mark.parametrize("size", [(160, 120), (320, 240), (640, 480)])
def test_same_defaults_localize_at_every_resolution(worlds, tmp_path, size):
    got = _localize(worlds[size], tmp_path / "loc")
    assert got["queries"] == QUERIES
    assert got["successes"] == QUERIES, got["failures"]


def test_same_defaults_localize_after_a_4x_gain_drop(worlds, tmp_path):
    import cv2

    data = tmp_path / "data"
    shutil.copytree(worlds[(320, 240)], data)
    tex = data / "concrete"
    queries = (tex / "test.test").read_text().split()[:QUERIES]
    for rel in queries:
        image = cv2.imread(str(tex / rel), cv2.IMREAD_GRAYSCALE)
        dim = np.round(image.astype(np.float64) / 4.0).astype(np.uint8)  # a quarter of the light, 8-bit again
        assert dim.max() <= 64
        cv2.imwrite(str(tex / rel), dim)
    got = _localize(data, tmp_path / "loc")
    assert got["successes"] == QUERIES, got["failures"]
    # Without the contrast stretch the same detector finds far fewer keypoints in the dim images.
    plain = _localize(data, tmp_path / "plain", feature={"name": "sift", "max_keypoints": 0, "contrast_threshold": 0.01})
    assert plain["successes"] <= got["successes"]


def test_a_flat_image_fails_with_its_keypoint_count_and_contrast(worlds, tmp_path):
    import cv2

    data = tmp_path / "data"
    shutil.copytree(worlds[(160, 120)], data)
    rel = (data / "concrete" / "test.test").read_text().split()[0]
    cv2.imwrite(str(data / "concrete" / rel), np.full((120, 160), 90, np.uint8))
    loc.main({"mode": "all", "sequence": "test", "max_queries": 1}, data, tmp_path / "loc")
    from groundret.formats import read_details

    row = next(iter(read_details(tmp_path / "loc" / "details.tsv").values()))
    assert row.pose is None and row.reason.startswith("too few keypoints (") and "contrast 0 gray levels" in row.reason


@pytest.mark.parametrize("photo_set", ["check", "ground"])
def test_real_photo_check_set_localizes_beside_the_plain_baseline(tmp_path, photo_set):
    """Maps cut from real photographs (scikit-image's moon, hubble_deep_field, ihc; and the
    held-out ground set: brick, grass, gravel): normal and low-light queries. The project's
    defaults localize at least 90 % and no fewer than the plain OpenCV pipeline on the same
    queries."""
    from groundret.data import photos

    data = photos.main(photos.PhotoSetConf(), None, tmp_path / "photos", photo_set)
    ours = loc.main({"mode": "all"}, data, tmp_path / "ours")
    base = loc.main({"mode": "all", "pipeline": "opencv"}, data, tmp_path / "opencv")
    a = json.loads((ours / "localization.json").read_text())
    b = json.loads((base / "localization.json").read_text())
    n = sum(t["queries"] for t in a["textures"].values())
    ok = sum(t["successes"] for t in a["textures"].values())
    ok_base = sum(t["successes"] for t in b["textures"].values())
    assert n == 72 and sorted(a["textures"]) == sorted(photos.SKIMAGE_SETS[photo_set])
    assert json.loads((data / "photos.json").read_text())["set"] == photo_set
    assert ok >= 0.9 * n, a["textures"]
    assert ok >= ok_base
    for tex in a["textures"].values():
        assert set(tex["sequences"]) == {"test", "test_lowlight"}
        assert tex["sequences"]["test_lowlight"]["condition"] == "lowlight"


def test_coarse_try_is_the_full_conf_at_a_smaller_scale():
    conf = LocalizeConf()
    base, coarse = conf.for_image((320, 240)), conf.coarse((320, 240))
    assert coarse.feature.downscale == 0.5 and coarse.feature.max_keypoints == 500
    assert (coarse.cell_px, coarse.inlier_px, coarse.distinct_px) == (base.cell_px, base.inlier_px, base.distinct_px)
    assert coarse.reference_feature((320, 240)) == coarse.feature  # the map at the query's scale
    assert conf.coarse((160, 120)) is None  # 80 px wide: too small to be worth a try
    assert LocalizeConf(coarse_scale=1.0).coarse((640, 480)) is None


def _stage_rows(out: Path) -> dict:
    from groundret.formats import read_details

    return {query: row for (_, _, query), row in read_details(out / "details.tsv").items()}


def test_coarse_try_finds_poses_and_the_full_resolution_tries_follow_where_it_cannot(worlds, tmp_path):
    """At 320x240 the coarse try (160x120, a budget of 500) localizes queries on its own; a
    coarse scale so small that it finds nothing leaves every query to the full-resolution tries,
    which then give exactly the poses of a run without a coarse try."""
    data = worlds[(320, 240)]
    coarse = _localize(data, tmp_path / "coarse")
    assert coarse["successes"] == QUERIES, coarse["failures"]
    rows = _stage_rows(tmp_path / "coarse")
    assert any(row.query_keypoints <= 500 for row in rows.values())  # found at the coarse scale
    none = _localize(data, tmp_path / "none", coarse_scale=1.0)
    useless = _localize(data, tmp_path / "useless", coarse_scale=0.05, coarse_min_width=1)  # 16x12 px
    assert none["successes"] == useless["successes"] == QUERIES
    a, b = _stage_rows(tmp_path / "none"), _stage_rows(tmp_path / "useless")
    assert all(row.query_keypoints > 500 for row in b.values())  # every pose from the full resolution
    for query in a:
        assert np.allclose(a[query].pose, b[query].pose)


def test_inspector_makes_the_stage_s_tries_with_the_coarse_one_first(worlds, tmp_path):
    from groundret.data.dataset import load_texture
    from groundret.localization.query_tries import Inspector

    data = worlds[(320, 240)]
    _localize(data, tmp_path / "loc")
    tex = load_texture(data / "concrete")
    inspector = Inspector(tex)
    (levels,) = inspector.passes  # one feature type: one pass
    assert len(levels) == 2 and levels[0]["tconf"].feature.downscale < 1  # the coarse scale first
    for query, row in _stage_rows(tmp_path / "loc").items():
        got = inspector.explain(tex.load_image(query), None, query)
        assert np.allclose(got.pose, row.pose), query
        assert (got.tries == 1) == (row.query_keypoints <= 500)
