"""groundviz: data loading, mosaic/coverage, the Rerun recording read back with RrdReader, the CLI."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from groundviz.sample import make_sample


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return make_sample(tmp_path_factory.mktemp("gv"))


def _chunks(path: Path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _column(batches: list, name: str) -> list:
    """All rows of one column across an entity's chunks, in the order of the 'query' timeline."""
    rows = []
    for b in batches:
        if name not in b.schema.names:
            continue
        times = b.column("query").to_pylist() if "query" in b.schema.names else [None] * b.num_rows
        rows.extend(zip(times, b.column(name).to_pylist()))
    rows.sort(key=lambda r: -1 if r[0] is None else r[0])
    return [v for _, v in rows]


# ----------------------------------------------------------------------------- data
def test_query_view_matches_literal_definitions(sample):
    from groundret.geometry.overlap import overlap_shapely
    from groundviz.data import load_view_data

    view = load_view_data(sample["data"], [sample["oracle"], sample["shuffled"]], [sample["loc"]])
    assert list(view.methods) == ["oracle", "shuffled"]
    assert view.methods["shuffled"].localization is None
    tv = view.texture("wood")
    seq = tv.texture.sequences["test"]
    dense = overlap_shapely(seq.poses, tv.texture.database.poses, tv.texture.image_size)
    for i in range(len(seq)):
        qv = view.query_view("shuffled", "wood", i)
        np.testing.assert_allclose(qv.overlaps, dense[i, qv.ranked], atol=1e-9)
        truth = set(np.flatnonzero(dense[i] > 1e-12))
        got = set(qv.ranked.tolist())
        assert set(qv.missed.tolist()) == truth - got
        expected = len(truth & got) / min(5, len(truth)) if truth else math.nan
        assert (math.isnan(qv.recall) and math.isnan(expected)) or qv.recall == pytest.approx(expected)
        assert qv.failure == (len(truth & got) == 0)


def test_estimated_pose_from_poses_tsv(sample):
    from groundret.geometry.overlap import centres
    from groundviz.data import load_view_data

    view = load_view_data(sample["data"], [sample["oracle"]], [sample["loc"]])
    qv = view.query_view("oracle", "concrete", 1)
    row = qv.localization
    assert row.has_pose and row.translation_error_mm == pytest.approx(1.0)
    c = centres(qv.estimated_pose, view.dataset["concrete"].image_size)[0]
    assert c == pytest.approx([row.x_px, row.y_px], abs=1e-6)
    theta = math.degrees(math.atan2(qv.estimated_pose[1, 0], qv.estimated_pose[0, 0]))
    assert theta == pytest.approx(row.theta_deg, abs=1e-6)
    assert view.query_view("oracle", "concrete", 2).estimated_pose is None  # unlocalized row


def test_order_queries_failures_and_worst_first():
    from groundviz.data import order_queries

    nan = math.nan
    table = [{"index": 0, "recall": 1.0, "failure": False, "translation_error_mm": 0.5, "localized": True},
             {"index": 1, "recall": 0.0, "failure": True, "translation_error_mm": 9.0, "localized": False},
             {"index": 2, "recall": 0.5, "failure": False, "translation_error_mm": nan, "localized": False},
             {"index": 3, "recall": nan, "failure": True, "translation_error_mm": 2.0, "localized": True}]
    assert order_queries(table) == [0, 1, 2, 3]
    assert order_queries(table, "recall") == [1, 2, 0, 3]
    assert order_queries(table, "error") == [2, 1, 3, 0]  # no pose at all is the worst
    assert order_queries(table, "recall", failures_only=True) == [1, 2, 3]


def test_region_in_image_is_the_shared_region(sample):
    from shapely.geometry import Polygon

    from groundret.data.dataset import load_dataset
    from groundret.geometry.overlap import footprints, pair_overlap
    from groundviz.data import region_in_image

    tex = load_dataset(sample["data"])["concrete"]
    q, r = tex.sequences["test"].poses[0], tex.database.poses[14]
    region = region_in_image(r, q, tex.image_size)
    w, h = tex.image_size
    assert np.all(region >= -1e-6) and np.all(region <= [w + 1e-6, h + 1e-6])  # inside the reference image
    # Scale is 1, so the area in image px equals the area in map px: o(r, q) * area(F_r).
    o = pair_overlap(footprints(r, tex.image_size), footprints(q, tex.image_size))[0]
    assert Polygon(region).area == pytest.approx(o * w * h, rel=1e-6)


def test_bad_poses_tsv_names_file_and_line(sample, tmp_path):
    from groundret.errors import InputError
    from groundviz.data import read_localization

    (tmp_path / "poses.tsv").write_text((sample["loc"] / "poses.tsv").read_text().replace("\t1\t", "\tyes\t", 1))
    with pytest.raises(InputError, match=r"poses.tsv:\d+: success must be 0 or 1"):
        read_localization(tmp_path)


# ----------------------------------------------------------------------------- mosaic
def test_mosaic_places_images_at_their_poses_and_tiles(sample):
    from groundret.data.dataset import load_dataset
    from groundret.geometry.overlap import centres
    from groundviz.mosaic import MosaicConf, build_mosaic

    tex = load_dataset(sample["data"])["wood"]
    conf = MosaicConf(max_side=1000, tile=128)
    m = build_mosaic(tex, conf)
    assert max(m.image.shape) == 1000 and m.scale > 1
    # The last reference is drawn last: a patch around its centre is its own centre patch, upscaled.
    last = len(tex.database) - 1
    c = m.to_mosaic(centres(tex.database.poses[last:], tex.image_size))[0]
    patch = m.image[int(c[1]) - 3:int(c[1]) + 4, int(c[0]) - 3:int(c[0]) + 4].astype(float)
    img = tex.load_image(tex.database.paths[last]).astype(float)
    w, h = tex.image_size
    own = img[h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1]
    assert abs(patch.mean() - own.mean()) < 12
    tiles = list(m.tiles())
    rows, cols = -(-m.image.shape[0] // 128), -(-m.image.shape[1] // 128)
    assert len(tiles) == rows * cols and all(max(t.shape) <= 128 for _, _, t in tiles)
    rebuilt = np.zeros_like(m.image)
    for r, col, t in tiles:
        rebuilt[r:r + t.shape[0], col:col + t.shape[1]] = t
    assert np.array_equal(rebuilt, m.image)


def test_mosaic_levels_double_and_agree(sample):
    """A map larger than the coarse level gets finer levels, each twice the side of the one before,
    in small tiles, and each shows what the coarser one shows (downsampled, the same image)."""
    import cv2

    from groundret.data.dataset import load_dataset
    from groundviz.mosaic import MosaicConf, level_sides, mosaic_levels

    tex = load_dataset(sample["data"])["wood"]
    conf = MosaicConf(max_side=100, detail_side=400, detail_tile=64)
    assert level_sides(tex, conf) == [100, 200, 400]
    assert level_sides(tex, MosaicConf(max_side=100000)) == [100000]  # already finer than the images: one level
    levels = mosaic_levels(tex, conf)
    assert [max(m.image.shape) for m in levels] == [100, 200, 400]
    assert all(max(t.shape) <= 64 for m in levels[1:] for _, _, t in m.tiles())
    assert levels[1].scale == pytest.approx(2 * levels[0].scale, rel=0.02)
    for coarse, fine in zip(levels, levels[1:]):
        down = cv2.resize(fine.image, coarse.image.shape[::-1], interpolation=cv2.INTER_AREA).astype(float)
        both = (coarse.image > 0) & (down > 0)
        assert both.mean() > 0.5 and np.abs(down[both] - coarse.image[both]).mean() < 12


def test_mosaic_is_cached_by_content(sample, tmp_path):
    import shutil

    from groundret.cache import cache_root
    from groundret.data.dataset import load_dataset
    from groundviz.mosaic import MosaicConf, build_mosaic

    data = tmp_path / "data"
    shutil.copytree(sample["data"], data)
    conf = MosaicConf(max_side=300)
    a = build_mosaic(load_dataset(data)["concrete"], conf)
    files = set((cache_root() / "groundviz-mosaic").glob("*.npz"))
    b = build_mosaic(load_dataset(data)["concrete"], conf)
    assert np.array_equal(a.image, b.image) and set((cache_root() / "groundviz-mosaic").glob("*.npz")) == files
    # A changed reference image is a new key: the mosaic is rebuilt, not trusted.
    import cv2

    rel = load_dataset(data)["concrete"].database.paths[-1]
    cv2.imwrite(str(data / "concrete" / rel), np.full((48, 64), 255, np.uint8))
    c = build_mosaic(load_dataset(data)["concrete"], conf)
    assert not np.array_equal(a.image, c.image)
    assert len(set((cache_root() / "groundviz-mosaic").glob("*.npz"))) == len(files) + 1


def test_coverage_counts_footprints_and_finds_gaps(sample, tmp_path):
    import shutil

    from shapely.geometry import Point, Polygon

    from groundret.data.dataset import load_dataset
    from groundret.data.pose_files import write_pose_file
    from groundret.geometry.overlap import footprints
    from groundviz.mosaic import MosaicConf, build_coverage

    tex = load_dataset(sample["data"])["concrete"]
    conf = MosaicConf(coverage_side=200)
    cov = build_coverage(tex, conf)
    polys = [Polygon(p) for p in footprints(tex.database.poses, tex.image_size)]
    rng = np.random.default_rng(0)
    h, w = cov.count.shape
    for _ in range(300):
        r, c = int(rng.integers(0, h)), int(rng.integers(0, w))
        pt = Point(cov.origin + (np.array([c, r]) + 0.5) / cov.scale)
        literal = sum(p.contains(pt) for p in polys)
        on_edge = any(p.exterior.distance(pt) < 1.0 / cov.scale for p in polys)
        assert on_edge or cov.count[r, c] == literal, (r, c)
    full_gaps = cov.stats()["gap_fraction"]
    # Remove the references around the middle of the map: a hole opens.
    data = tmp_path / "data"
    shutil.copytree(sample["data"], data)
    keep = [i for i in range(len(tex.database)) if i not in (8, 9, 14, 15)]
    write_pose_file(data / "concrete" / "database.txt", [tex.database.paths[i] for i in keep], tex.database.poses[keep])
    holed = build_coverage(load_dataset(data)["concrete"], conf)
    assert holed.stats()["gap_fraction"] > full_gaps + 0.03
    rgba = holed.colors()
    assert rgba.shape == (*holed.count.shape, 4)
    assert np.all(rgba[holed.gaps] == (230, 30, 30, 230)) and np.all(rgba[~holed.inside, 3] == 0)


# ----------------------------------------------------------------------------- recording
def test_log_cli_writes_recording_read_back(sample):
    from groundret.data.dataset import load_dataset
    from groundret.geometry.overlap import overlap_shapely
    from groundviz.cli import VERBS
    from groundret.cli import run_verbs

    out = sample["root"] / "rec" / "x.rrd"
    code = run_verbs("groundviz", VERBS, "", ["log", str(sample["data"]), "--retrievals", f"{sample['oracle']},{sample['shuffled']}",
                                               "--localization", str(sample["loc"]), "--out", str(out)])
    assert code == 0 and out.is_file()
    assert not [p for p in out.parent.iterdir() if p.name != "x.rrd"]  # no temp file left
    chunks = _chunks(out)
    paths = set(chunks)
    for tex in ("concrete", "wood"):
        for suffix in ("map/mosaic/L0/tile_0_0", "coverage/layer", "map/references", "map/query", "map/truth", "query/image",
                       "map/oracle/candidates", "map/oracle/missed", "map/oracle/estimate", "map/shuffled/candidates",
                       "oracle/candidates/rank_1", "oracle/candidates/rank_1/overlap", "oracle/metrics/recall",
                       "oracle/metrics/translation_error_mm", "shuffled/metrics/failure"):
            assert f"/{tex}/{suffix}" in paths, suffix
    ds = load_dataset(sample["data"])
    tex = ds["wood"]
    # One batch of closed strips holds every reference footprint.
    strips = _column(chunks["/wood/map/references"], "LineStrips2D:strips")
    assert len(strips) == 1 and len(strips[0]) == len(tex.database)
    assert all(len(s) == 5 and s[0] == s[-1] for s in strips[0])
    # Per query: k candidate strips and their true overlaps, equal to the literal shapely overlap.
    seq = tex.sequences["test"]
    dense = overlap_shapely(seq.poses, tex.database.poses, tex.image_size)
    cand = _column(chunks["/wood/map/shuffled/candidates"], "LineStrips2D:strips")
    overlaps = _column(chunks["/wood/map/shuffled/candidates"], "overlap")
    assert len(cand) == len(seq) and all(len(c) == 5 for c in cand)
    from groundret.formats import read_retrievals

    ret = read_retrievals(sample["shuffled"])
    for i, q in enumerate(seq.paths):
        refs = [tex.database.paths.index(r) for r in ret.blocks[("wood", "test")][q].references]
        np.testing.assert_allclose(overlaps[i], dense[i, refs], atol=1e-6)
    # The map layers go as columns: one chunk holds every query's footprint, the true one.
    from groundret.geometry.overlap import footprints

    assert len(chunks["/wood/map/query"]) == 1
    query_strips = _column(chunks["/wood/map/query"], "LineStrips2D:strips")
    assert len(query_strips) == len(seq)
    for i, strip in enumerate(query_strips):
        np.testing.assert_allclose(np.array(strip[0])[:4], footprints(seq.poses[i], tex.image_size)[0], atol=1e-3)
    # The oracle's localization has a query without a pose: its estimate row is empty, the others one footprint.
    estimates = _column(chunks["/concrete/map/oracle/estimate"], "LineStrips2D:strips")
    assert len(estimates) == len(ds["concrete"].sequences["test"]) and [] in estimates and any(len(e) == 1 for e in estimates)
    # ... each at the pose the localization wrote (``sample.write_localization``: every third
    # query unlocalized, the others the true centre shifted by 2 px x its index), its error the shift
    from groundret.geometry.overlap import centres

    concrete = ds["concrete"]
    truth = centres(concrete.sequences["test"].poses, concrete.image_size)
    for i, estimate in enumerate(estimates):
        if i % 3 == 2:
            assert estimate == [], i
        else:
            assert len(estimate) == 1, i
            np.testing.assert_allclose(np.array(estimate[0])[:4].mean(0), truth[i] + (2.0 * i, 0.0), atol=1e-2)
    errors = _column(chunks["/concrete/oracle/metrics/translation_error_mm"], "Scalars:scalars")
    assert [e[0] for e in errors] == pytest.approx([float(i) for i in range(len(estimates)) if i % 3 != 2])
    missed = _column(chunks["/wood/map/shuffled/missed"], "LineStrips2D:strips")
    assert [len(m) for m in missed] == [int(np.sum(dense[i] > 0)) - int(np.sum(dense[i, [tex.database.paths.index(r) for r in
                                        ret.blocks[("wood", "test")][q].references]] > 0)) for i, q in enumerate(seq.paths)]
    recall = _column(chunks["/wood/oracle/metrics/recall"], "Scalars:scalars")
    assert [r[0] for r in recall] == pytest.approx([1.0] * len(seq))  # the oracle retrieves the best
    # Images are JPEG.
    media = _column(chunks["/wood/query/image"], "EncodedImage:media_type")
    assert len(media) == len(seq) and all(m == ["image/jpeg"] for m in media)
    from rerun.chunk import RrdReader

    assert RrdReader(out).blueprints(), "the recording carries a blueprint"


def test_log_bad_input_is_one_line_and_leaves_nothing(sample, tmp_path, capsys):
    from groundret.cli import run_verbs
    from groundviz.cli import VERBS

    bad = tmp_path / "bad.tsv"
    bad.write_text(sample["oracle"].read_text().replace("concrete", "marble"))
    out = tmp_path / "x.rrd"
    code = run_verbs("groundviz", VERBS, "", ["log", str(sample["data"]), "--retrievals", str(bad), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "bad.tsv" in err[0] and "marble" in err[0]
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]
    code = run_verbs("groundviz", VERBS, "", ["log", str(sample["data"]), "--retrievals", str(sample["oracle"]),
                                               "--localization", str(tmp_path / "nope"), "--out", str(out)])
    assert code == 2 and "nope" in capsys.readouterr().err and not out.exists()


def test_groundviz_help_lists_verbs(capsys):
    from groundviz.cli import VERBS
    from groundret.cli import run_verbs

    assert run_verbs("groundviz", VERBS, "groundviz", ["--help"]) == 0
    text = capsys.readouterr().out
    assert all(v in text for v in ("log", "serve", "demo"))


# ----------------------------------------------------------------------------- demo
@pytest.mark.slow
def test_demo_no_serve_writes_everything_and_resumes(tmp_path, capsys):
    """The demo pipeline on the tiny preset with the random baseline (the same stages as the real demo)."""
    from rerun.chunk import RrdReader

    from groundret.cli import run_verbs
    from groundviz.cli import VERBS

    out = tmp_path / "demo"
    argv = ["demo", "--no-serve", "--out", str(out), "--preset", "tiny", "--textures", "concrete,wood",
            "--methods", "random", "--map-rerank", "random", "--localize", "random", "--k", "5"]
    assert run_verbs("groundviz", VERBS, "", argv) == 0
    err = capsys.readouterr().err
    for stage in ("data", "retrieve-random", "rerank-random", "localize-random", "record"):
        assert f"{stage}: done" in err, stage
    rrd = out / "demo.rrd"
    assert (out / "retrievals" / "random.tsv").is_file() and (out / "localization" / "random" / "poses.tsv").is_file()
    # the re-ranked retrieval is groundret map-rerank's of the demo's own
    from groundret.formats import read_retrievals
    from groundret.retrieval import map_rerank

    reranked = read_retrievals(out / "retrievals" / "random+map.tsv")
    redone = read_retrievals(map_rerank.main(map_rerank.MapRerankConf(), out / "data", out / "retrievals" / "random.tsv",
                                             tmp_path / "again.tsv"))
    def lists(r):
        return {(key, q): list(res.references) for key, block in r.blocks.items() for q, res in block.items()}

    assert reranked.method == "random+map" and lists(reranked) == lists(redone) and lists(reranked)
    paths = {c.entity_path for c in RrdReader(rrd).stream()}
    assert {"/concrete/map/references", "/wood/map/random/candidates", "/wood/map/random/estimate",
            "/wood/map/random_map/candidates"} <= paths
    before = {p: p.stat().st_mtime_ns for p in (rrd, out / "retrievals" / "random.tsv")}
    # Unchanged inputs: every stage is reused, nothing rewritten.
    assert run_verbs("groundviz", VERBS, "", argv) == 0
    err = capsys.readouterr().err
    assert err.count("reusing") == 5 and "done in" not in err.replace("all stages done in", "")
    assert {p: p.stat().st_mtime_ns for p in before} == before
    # A changed parameter reruns that stage and everything downstream, not the data.
    assert run_verbs("groundviz", VERBS, "", argv[:-1] + ["4"]) == 0
    err = capsys.readouterr().err
    assert "data: reusing" in err and "retrieve-random: done" in err and "localize-random: done" in err and "record: done" in err
    assert "rerank-random: done" in err  # its source changed


def test_demo_refuses_a_re_ranking_of_a_method_it_does_not_retrieve(tmp_path, capsys):
    from groundret.cli import run_verbs
    from groundviz.cli import VERBS

    code = run_verbs("groundviz", VERBS, "", ["demo", "--no-serve", "--out", str(tmp_path / "d"), "--methods", "random",
                                              "--map-rerank", "bow"])
    err = capsys.readouterr().err
    assert code == 2 and "--map-rerank: 'bow'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "d").exists()


def test_demo_refuses_a_data_folder_it_did_not_make(tmp_path, capsys):
    from groundret.cli import run_verbs
    from groundviz.cli import VERBS

    (tmp_path / "data" / "mine").mkdir(parents=True)
    code = run_verbs("groundviz", VERBS, "", ["demo", "--no-serve", "--out", str(tmp_path), "--methods", "random"])
    assert code == 2 and "not made by groundviz demo" in capsys.readouterr().err
    assert (tmp_path / "data" / "mine").is_dir()
