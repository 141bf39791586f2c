"""Issue 15 items 4 and 5: the one-image retrieval module against the batch stage, the
distance-against-overlap scatter (a point opens its pair in overlap debug) and the live query,
in-process; and that groundviz imports no private groundret name."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny preset's wood texture, retrieved by DML (the shipped model) and BoW with `groundret retrieve`."""
    from groundret.data.synth.generate import generate
    from groundret.retrieval import retrieve

    root = tmp_path_factory.mktemp("sq")
    data = generate(root / "data", preset="tiny", textures=["wood"], seed=0)
    out = {"data": data}
    for m in ("dml", "bow"):
        out[m] = retrieve.main({"method": m, "k": 5, "textures": None, "sequence": None}, data, root / f"{m}.tsv")
    # the shipped cnn-family model, with the region vectors its checkpoint names (regions 4); the
    # default "dml" is its compact form (projected, product-quantised); the NetVLAD model over SIFT
    for name, model in (("cnn", "dml_cnn_demo.pt"), ("netvlad", "dml_netvlad_demo.pt")):
        out[name] = retrieve.main({"method": "dml", "k": 5, "textures": None, "sequence": None,
                                   "options": {"model": REPO / "assets" / "models" / model}}, data, root / f"{name}.tsv")
    # the improved BoW (soft assignment and the angle vote) and the cnn model without its regions
    out["bow-geo"] = retrieve.main({"method": "bow", "k": 5, "textures": None, "sequence": None,
                                    "options": {"soft": 3, "geo_weight": 0.5}}, data, root / "bow-geo.tsv")
    out["cnn-flat"] = retrieve.main({"method": "dml", "k": 5, "textures": None, "sequence": None,
                                     "options": {"model": REPO / "assets" / "models" / "dml_cnn_demo.pt", "regions": 0}},
                                    data, root / "cnn-flat.tsv")
    return out


@pytest.mark.parametrize("method", ["dml", "bow", "bow-geo", "cnn", "cnn-flat", "netvlad"])
def test_one_image_retrieval_gives_the_top_k_of_groundret_retrieve(tiny, method):
    """The viewer's one-image retrieval (the family object's encode_queries of the image itself,
    not its cached vectors) ranks as the batch stage for every vector form: regions (compact
    and full), flat, NetVLAD variants, plain and improved BoW."""
    from groundret.data.dataset import load_dataset
    from groundret.formats import read_retrievals
    from groundret.retrieval.methods.registry import TextureRetriever, load_method

    r = read_retrievals(tiny[method])
    tex = load_dataset(tiny["data"])["wood"]
    base = "bow" if method.startswith("bow") else "dml"
    sq = TextureRetriever(tex, base, load_method(base).options_from_meta(r.meta))
    if base == "dml":
        assert sq.family.scale == {"dml": 4, "cnn": 4, "cnn-flat": 0, "netvlad": 0}[method]
        assert (sq.family.loaded.projection is not None) == (method == "dml")  # the default model is the compact one
    else:
        assert sq.references.geometric == (method == "bow-geo")
    rows = [(s, q, res) for (t, s), block in r.blocks.items() for q, res in block.items()]
    assert len(rows) >= 16
    for _, query, res in rows:
        dist, idx = sq.retrieve(tex.load_image(query), 5)
        assert [tex.database.paths[i] for i in idx] == list(res.references), query
        np.testing.assert_allclose(dist, res.distances, atol=1e-4)  # the file keeps 6 digits


@pytest.mark.parametrize("method", ["netvlad", "bow"])
def test_reference_distances_are_those_of_a_reference_retrieved_as_a_query(tiny, method):
    from groundret.data.dataset import load_dataset
    from groundret.retrieval.methods.registry import TextureRetriever

    tex = load_dataset(tiny["data"])["wood"]
    sq = TextureRetriever(tex, "bow") if method == "bow" else TextureRetriever(tex, "dml", {"model": REPO / "assets" / "models" / "dml_netvlad_demo.pt"})
    for a in (0, 7, len(tex.database) - 1):
        dist, idx = sq.retrieve(tex.load_image(tex.database.paths[a]), 6)
        np.testing.assert_allclose(sq.reference_distances(np.full(len(idx), a), idx), dist, atol=1e-4)


@pytest.mark.parametrize("method", ["dml", "bow"])
def test_a_map_re_ranked_file_is_redone_for_one_image(tiny, method, tmp_path):
    """for_retrievals of a `groundret map-rerank` file: its source's retrieval, then the same
    re-ranking, gives the file's lists (which differ from the source's, or the test shows nothing)."""
    from groundret.data.dataset import load_dataset
    from groundret.formats import read_retrievals
    from groundret.retrieval import map_rerank
    from groundret.retrieval.methods.registry import for_retrievals

    path = map_rerank.main(map_rerank.MapRerankConf(), tiny["data"], tiny[method], tmp_path / "map.tsv")
    source, reranked = read_retrievals(tiny[method]), read_retrievals(path)
    tex = load_dataset(tiny["data"])["wood"]
    live = for_retrievals(tex, reranked.method, reranked.meta)
    assert isinstance(live, map_rerank.MapReranked)
    changed = 0
    for (_, seq), block in reranked.blocks.items():
        for query, res in block.items():
            dist, idx = live.retrieve(tex.load_image(query), 5)
            assert [tex.database.paths[i] for i in idx] == list(res.references), query
            assert dist.tolist() == list(res.distances)  # the ranks, as the file writes them
            changed += list(res.references) != list(source.blocks[("wood", seq)][query].references)
    assert changed > 0
    # a re-ranking written before its sidecar kept the source's options cannot be redone: one clear error
    from groundret.errors import InputError

    old = {k: v for k, v in reranked.meta.items() if k != "source"}
    with pytest.raises(InputError, match="map-rerank again"):
        for_retrievals(tex, reranked.method, old)


def test_one_image_retrieval_refuses_what_it_cannot_do(tiny):
    from groundret.data.dataset import load_dataset
    from groundret.errors import InputError
    from groundret.retrieval.methods.registry import TextureRetriever, for_retrievals

    tex = load_dataset(tiny["data"])["wood"]
    with pytest.raises(InputError, match="supports dml, bow"):
        TextureRetriever(tex, "random")
    with pytest.raises(InputError, match="live queries need a dml or bow"):
        for_retrievals(tex, "random", {"method": "random"})
    with pytest.raises(InputError, match="expected an \\(H, W\\) image"):
        TextureRetriever(tex, "bow").retrieve(np.zeros((2, 3, 4, 5), np.uint8), 3)


def test_groundviz_imports_no_private_groundret_name():
    bad = []
    for path in sorted((REPO / "groundviz").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("groundret"):
                names = [a.name for a in node.names] + node.module.split(".")
                bad += [f"{path.name}: {node.module}.{n}" for n in names if n.startswith("_") and not n.startswith("__")]
            elif isinstance(node, ast.Import):
                bad += [f"{path.name}: {a.name}" for a in node.names
                        if a.name.startswith("groundret") and any(p.startswith("_") for p in a.name.split("."))]
            elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                base = ast.unparse(node.value)
                if base.split(".")[0] in ("groundret",):
                    bad.append(f"{path.name}: {base}.{node.attr}")
    assert not bad, bad


# ----------------------------------------------------------------------------- the viewer, in-process
@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    from groundviz.sample import make_pipeline_sample

    return make_pipeline_sample(tmp_path_factory.mktemp("gvl"))


@pytest.fixture()
def viewer(sample):
    from groundviz.app import serve

    v = serve(sample["data"], [sample["bow"], sample["random"]], [sample["loc"]], "127.0.0.1", 8740)
    v.set_texture("wood")
    yield v
    v.stop()


def test_scatter_points_are_the_candidates_and_open_in_overlap_debug(viewer):
    from groundviz.scatter import pick

    v = viewer
    v.set_mode("distance vs overlap")
    sets, _, layout = v.live.scatter_sets()
    tv = v.view.texture("wood")
    cand, refs = sets
    assert len(cand) == 5 * len(tv.queries) and len(refs) > 0
    qv = v.view.query_view("bow", "wood", 3)
    rows = cand.a == 3
    np.testing.assert_array_equal(cand.b[rows], qv.ranked)
    np.testing.assert_allclose(cand.distance[rows], qv.distances)
    np.testing.assert_allclose(cand.overlap[rows], qv.overlaps)
    assert v.shown["scatter"]["points"] == [len(cand), len(refs)]
    # The drawing picks each point back at its own pixel (the nearest of those drawn there).
    j = int(np.argmax(cand.overlap))
    px, py = layout.to_px(0, cand.overlap[j], cand.distance[j])
    kind, i = pick(sets, layout, px, py)
    assert kind == 0 and np.isclose(cand.overlap[i], cand.overlap[j]) and np.isclose(cand.distance[i], cand.distance[j])
    # A query's candidate opens that query and reference in overlap debug, its overlap recomputed there.
    v.live.open_point(0, j)
    assert v.state.mode == "overlap debug" and v.shown["index"] == int(cand.a[j]) and v.shown["reference"] == int(cand.b[j])
    assert v.shown["debug_overlap"] == pytest.approx(cand.overlap[j], abs=1e-9)
    # A reference pair opens reference a as the query and b as the reference.
    for j in (int(np.argmax(refs.overlap)), int(np.argmin(refs.overlap))):
        v.set_mode("distance vs overlap")
        v.live.open_point(1, j)
        assert v.shown["query"] == tv.texture.database.paths[refs.a[j]] and v.shown["reference"] == int(refs.b[j])
        assert v.shown["debug_overlap"] == pytest.approx(refs.overlap[j], abs=1e-9)
    assert refs.overlap.max() > 0 and refs.overlap.min() == 0
    v.set_position(0)  # a change of query leaves the pair
    assert not v.shown["override"]


def test_live_query_of_a_dataset_image_and_of_an_upload(viewer, sample):
    import cv2

    from groundret.formats import read_retrievals

    v = viewer
    v.set_method("bow")
    tex = v.view.texture("wood").texture
    seq = tex.sequences["test"]
    batch = read_retrievals(sample["bow"]).blocks[("wood", "test")]
    centre = np.array([tex.image_size[0] / 2, tex.image_size[1] / 2, 1.0])
    for i in (2, 9):
        v.live.run_dataset_image("test", i)
        live = v.shown["live"]
        assert live["candidates"] == list(batch[seq.paths[i]].references)   # the batch stage's top k
        assert v.shown["override"] and v.shown["candidates"] == live["candidates"]
        assert live["success"] and live["translation_error_mm"] < 4.8       # localized where the image was taken
        np.testing.assert_allclose([live["x_px"], live["y_px"]], (seq.poses[i] @ centre)[:2], atol=2.0)
        assert v.shown["recall"] == pytest.approx(v.view.query_view("bow", "wood", v.view.texture("wood").queries.index(("test", seq.paths[i]))).recall)
    # An uploaded file (PNG bytes, colour): no truth, the same pose.
    ok, png = cv2.imencode(".png", cv2.cvtColor(tex.load_image(seq.paths[9]), cv2.COLOR_GRAY2BGR))
    v.live.run_upload("mine.png", png.tobytes())
    live = v.shown["live"]
    assert live["query"] == "mine.png" and live["success"] and np.isnan(live["translation_error_mm"])
    np.testing.assert_allclose([live["x_px"], live["y_px"]], (seq.poses[9] @ centre)[:2], atol=2.0)
    np.testing.assert_allclose(np.array(v.shown["estimate"]) @ centre, seq.poses[9] @ centre, atol=2.0)
    assert "nan" not in v.map.info.content and "no true pose to check it" in v.map.info.content
    v.set_mode("matches")  # the matches view explains the live query too
    assert v.shown["matches"]["inliers"] == live["inliers"] > 0
    live_query_shown = v.shown["query"]
    v.live.run_upload("junk.png", b"not an image")  # one line naming the upload; the query shown stays
    assert v.shown["live"]["error"] == "junk.png: not an image OpenCV can read"
    assert v.live.live_info.content == "**live query failed**: junk.png: not an image OpenCV can read"
    assert v.shown["query"] == live_query_shown
    v.live.run_upload("empty.png", b"")
    assert v.shown["live"]["error"] == "empty.png: empty file (0 bytes)"
    v.set_method("random")  # a method with no retriever says so
    v.live.run_dataset_image("test", 0)
    assert "live queries need a dml or bow" in v.shown["live"]["error"]


def test_render_at_a_reference_pose_gives_that_reference(sample):
    from groundret.data.dataset import load_texture
    from groundviz.draw_query import render_at_pose

    tex = load_texture(sample["data"] / "wood")
    for i in (0, len(tex.database) // 2):
        image, covered = render_at_pose(tex, tex.database.poses[i])
        assert covered == 1.0
        np.testing.assert_array_equal(image, tex.load_image(tex.database.paths[i]))


def test_a_query_drawn_on_the_map_is_localized_where_it_was_drawn(viewer):
    from types import SimpleNamespace

    from groundret.geometry import rigid as g2

    v = viewer
    v.set_method("bow")
    tex = v.view.texture("wood").texture
    w, h = tex.image_size
    pose = tex.sequences["test"].poses[4]
    centre = g2.apply(pose, np.array([[w / 2, h / 2]]))[0]
    heading = centre + pose[:2, :2] @ np.array([60.0, 0.0])

    def click(xy):  # a ray straight down onto map point xy, as the browser sends it
        v.on_map_click(SimpleNamespace(ray_origin=tuple(v.state.frame.world(xy, 5.0)), ray_direction=(0.0, 0.0, -1.0)))

    click(centre)  # drawing off: a click selects a reference
    assert v.shown.get("drawn") is None and v.state.reference is not None
    v.live.draw.value = True
    click(centre)
    np.testing.assert_allclose(v.shown["drawn"]["centre"], centre, atol=1e-6)
    click(heading)
    drawn, live = v.shown["drawn"], v.shown["live"]
    np.testing.assert_allclose(np.array(drawn["pose"]), pose, atol=1e-6)
    assert drawn["covered"] > 0.99 and v.shown["query"] == "drawn" and v.shown["override"]
    assert live["success"] and live["translation_error_mm"] < 4.8
    np.testing.assert_allclose([live["x_px"], live["y_px"]], centre, atol=2.0)
    assert float(v.live.angle.value) == pytest.approx(g2.angle_deg(pose), abs=0.06)
    # The same point twice: the angle box's angle. Far off the map: refused, in the panel.
    far = tex.database.poses[:, :2, 2].max(0) + 10 * np.array([w, h])
    click(far)
    click(far)
    assert "on the map" in v.shown["live"]["error"] and "live query failed" in v.live.live_info.content
    v.live.draw.value = False
