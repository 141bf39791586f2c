"""The map in a real embedded Milvus Lite: `groundret index` and `retrieve --index-uri` give the
same RETRIEVALS.tsv as in-process search, a killed index resumes to the same collection, and
what cannot be searched honestly is refused with one line."""
from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
NETVLAD = REPO / "assets" / "models" / "dml_netvlad_demo.pt"
CNN = REPO / "assets" / "models" / "dml_cnn_demo.pt"


def _rows(uri: Path) -> dict[int, tuple]:
    """Every row of the default collection: id -> (texture, image, row, pose, vector)."""
    from groundret.nn.vector_db import DEFAULT_COLLECTION, MapCollection

    col = MapCollection.open(str(uri), DEFAULT_COLLECTION)
    try:
        recs = col._query('texture != ""', ["id", "texture", "image", "row", "x", "y", "theta", "vector"])
    finally:
        col.close()  # Milvus Lite: one process at a time
    return {int(r["id"]): (r["texture"], r["image"], int(r["row"]), (r["x"], r["y"], r["theta"]),
                           np.asarray(r["vector"], np.float32).tobytes()) for r in recs}


@pytest.mark.parametrize("model", [None, NETVLAD, "cnn-flat"], ids=["shipped-regions", "netvlad-variants", "cnn-flat"])
def test_milvus_lite_retrievals_equal_in_process_search(run_cli, tiny_data, tmp_path, model):
    """Every vector form (the shipped compact model's 50 region vectors a reference, NetVLAD's
    sharp and blurred variants with their penalties, one whole-image vector): the engine's
    RETRIEVALS.tsv is byte for byte the in-process one, and the collection holds every
    reference's m rows with its pose."""
    from groundret.data.dataset import load_dataset

    extra = [] if model is None else ["--model", CNN, "--regions", "0"] if model == "cnn-flat" else ["--model", model]
    uri = tmp_path / "maps.db"
    run = run_cli("groundret", "index", tiny_data, "--uri", uri, "--textures", "wood", *extra)
    assert run.code == 0, run.stderr
    assert "references added" in run.stderr
    base = ["retrieve", tiny_data, "--method", "dml", "--k", "6", "--textures", "wood", *extra]
    local = run_cli("groundret", *base, "--out", tmp_path / "local.tsv")
    engine = run_cli("groundret", *base, "--index-uri", uri, "--out", tmp_path / "engine.tsv")
    assert local.code == 0 and engine.code == 0, (local.stderr, engine.stderr)
    want = (tmp_path / "local.tsv").read_text()
    assert len(want.splitlines()) > 60
    assert (tmp_path / "engine.tsv").read_text() == want
    texture = load_dataset(tiny_data, ["wood"]).textures["wood"]
    rows = _rows(uri)
    m = {None: 50, NETVLAD: 2, "cnn-flat": 1}[model]
    assert len(rows) == len(texture.database) * m
    first = texture.database.paths[3]
    pose = texture.database.poses[3]
    got = [v for v in rows.values() if v[1] == first and v[2] == 0][0]
    assert got[0].split("@")[0] == "wood" and np.allclose(got[3][:2], (pose[0, 2], pose[1, 2]))
    assert ("@" in got[0]) == (model != NETVLAD)  # whitened rows are kept under the floor and its whitening


def test_a_map_changed_after_indexing_is_written_again_under_its_new_whitening(run_cli, tiny_data, tmp_path):
    """A map's whitening depends on its references. After one is dropped, index writes the floor's
    rows again under the new whitening (never topping up rows whitened the old way), and the
    engine answers as in-process search does on the new map."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(tiny_data / "wood", data / "wood")
    uri = tmp_path / "maps.db"
    assert run_cli("groundret", "index", data, "--uri", uri).code == 0
    listing = data / "wood" / "database.txt"
    lines = listing.read_text().splitlines()
    listing.write_text("\n".join(lines[2:]) + "\n")  # the first reference (its path and pose lines) gone
    again = run_cli("groundret", "index", data, "--uri", uri)
    kept = (len(lines) - 2) // 2
    assert again.code == 0 and f" {kept} references added" in again.stderr, again.stderr
    base = ["retrieve", data, "--method", "dml", "--k", "5"]
    assert run_cli("groundret", *base, "--out", tmp_path / "local.tsv").code == 0
    assert run_cli("groundret", *base, "--index-uri", uri, "--out", tmp_path / "engine.tsv").code == 0
    assert (tmp_path / "engine.tsv").read_text() == (tmp_path / "local.tsv").read_text()
    floors = {v[0] for v in _rows(uri).values()}
    assert len(floors) == 2 and all(f.startswith("wood@") for f in floors)  # the old floor's rows are another floor


def test_a_killed_index_resumes_to_the_same_collection(run_cli, stop_cli_when, tiny_data, tmp_path):
    """SIGKILL after the first floor's rows are written; the rerun adds only the rest, and the
    collection equals one built in a single run (every id, pose and vector)."""
    killed, fresh = tmp_path / "killed.db", tmp_path / "fresh.db"
    args = ["index", tiny_data, "--uri", killed, "--model", CNN, "--regions", "0"]
    stopped = stop_cli_when("groundret", args, lambda lines: any("references written" in ln for ln in lines),
                            sig=signal.SIGKILL)
    assert stopped.code == -signal.SIGKILL
    partial = _rows(killed)
    again = run_cli("groundret", *args)
    assert again.code == 0, again.stderr
    whole = run_cli("groundret", "index", tiny_data, "--uri", fresh, "--model", CNN, "--regions", "0")
    assert whole.code == 0, whole.stderr
    want = _rows(fresh)
    assert 0 < len(partial) < len(want)
    assert _rows(killed) == want
    added = int(again.stderr.split(" references added")[0].rsplit(" ", 1)[-1])
    assert added == len(want) - len(partial)  # only what was missing
    rerun = run_cli("groundret", *args)
    assert " 0 references added" in rerun.stderr


def test_what_the_engine_cannot_search_honestly_is_refused(run_cli, tiny_data, tmp_path):
    uri = tmp_path / "maps.db"
    assert run_cli("groundret", "index", tiny_data, "--uri", uri, "--textures", "wood").code == 0
    out = tmp_path / "r.tsv"
    base = ["retrieve", tiny_data, "--method", "dml", "--k", "3", "--out", out]
    # a collection built by another model
    run_cli("groundret", *base, "--textures", "wood", "--model", NETVLAD, "--index-uri", uri).assert_input_error(
        "built by model dml_general_compact.pt", "not by dml_netvlad_demo.pt")
    # ... and the same refusal when indexing into it with that model
    run_cli("groundret", "index", tiny_data, "--uri", uri, "--model", NETVLAD).assert_input_error("built by model")
    # a floor it does not hold
    run_cli("groundret", *base, "--textures", "concrete", "--index-uri", uri).assert_input_error(
        "lacks", "of concrete", "run groundret index again")
    # no such database, a file that is not one, an unreachable server
    run_cli("groundret", *base, "--index-uri", tmp_path / "none.db").assert_input_error("none.db", "no such vector database")
    (tmp_path / "file.db").write_text("x")
    run_cli("groundret", *base, "--index-uri", tmp_path / "file.db").assert_input_error("not a Milvus Lite database")
    run_cli("groundret", *base, "--index-uri", "http://127.0.0.1:9").assert_input_error("http://127.0.0.1:9", "cannot reach Milvus")
    # a Milvus Lite file held open by another process
    from groundret.nn.vector_db import DEFAULT_COLLECTION, MapCollection

    held = MapCollection.open(str(uri), DEFAULT_COLLECTION)
    try:
        run_cli("groundret", *base, "--textures", "wood", "--index-uri", uri, process=True).assert_input_error(
            "in use by another process")
    finally:
        held.close()
    assert not out.exists() and not (tmp_path / "none.db").exists()
    again = run_cli("groundret", "index", tiny_data, "--uri", uri, "--textures", "wood")  # released: open again
    assert again.code == 0 and " 0 references added" in again.stderr


def test_index_on_a_local_ray_cluster_of_two_workers_writes_the_same_collection_and_store(run_cli, tiny_data, tmp_path):
    """`groundret index --ray --ray-workers 2`: the references embedded a batch a Ray task and
    their features extracted a part a task give the collection (every id, pose and vector, bit
    for bit) and the feature store (every part's arrays) of one process."""
    import h5py

    args = ["index", tiny_data, "--model", CNN, "--regions", "0", "--textures", "wood,concrete"]
    one = run_cli("groundret", *args, "--uri", tmp_path / "one.db", "--feature-store", tmp_path / "one")
    fanned = run_cli("groundret", *args, "--uri", tmp_path / "ray.db", "--feature-store", tmp_path / "ray",
                     "--ray", "--ray-workers", "2")
    assert one.code == 0 and fanned.code == 0, (one.stderr, fanned.stderr)
    want = _rows(tmp_path / "one.db")
    assert len(want) == 32 and _rows(tmp_path / "ray.db") == want
    parts = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("part-*.h5"))
    assert parts and parts == sorted(p.relative_to(tmp_path / "ray") for p in (tmp_path / "ray").rglob("part-*.h5"))
    for rel in parts:
        with h5py.File(tmp_path / "one" / rel) as a, h5py.File(tmp_path / "ray" / rel) as b:
            for name in ("keypoints", "descriptors", "offsets", "images"):
                assert np.array_equal(a[name][:], b[name][:]), (rel, name)


def test_engine_threshold_search_is_the_literal_best_pair_top_k(tmp_path):
    """A real Milvus Lite collection of 300 references x 4 clustered rows: the engine search
    (neighbour lists deepened only where they bound the answer) gives each query's exact top k by
    best pair, ties to the lower index, as a literal loop over every pair finds it; for k from 1
    to past the map's size, and queries far from every row (whose lists are exhausted)."""
    from types import SimpleNamespace

    from groundret.nn.vector_db import CollectionInfo, MapCollection
    from groundret.retrieval.methods.dml import engine_references

    rng = np.random.default_rng(7)
    n, m, d = 300, 4, 16
    centres = rng.normal(size=(20, d))
    rows = (centres[rng.integers(0, 20, n)][:, None, :] + 0.4 * rng.normal(size=(n, m, d))).astype(np.float32)
    paths = [f"r{i:03d}.png" for i in range(n)]
    info = CollectionInfo(model_sha256="0" * 64, model="test", form="regions", rows_per_reference=m, dim=d)
    col = MapCollection.open(str(tmp_path / "t.db"), "t", want=info, create=True)
    try:
        poses = np.repeat(np.eye(3)[None], n, axis=0)
        col.write("floor", paths, poses, rows)
        col.flush()
        texture = SimpleNamespace(name="floor", database=SimpleNamespace(paths=paths))
        vectors = SimpleNamespace(rows_per_reference=m, engine_floor="floor", query_rows=lambda q: np.asarray(q, np.float32))
        refs = engine_references(texture, vectors, col)
        near = rows[rng.integers(0, n, 6), :3] + 0.3 * rng.normal(size=(6, 3, d))
        far = 40.0 + 0.1 * rng.normal(size=(2, 3, d))  # every row of the map far away: lists deepen to the end
        queries = np.concatenate([near, far]).astype(np.float32)  # 3 rows a query
        r64 = rows.astype(np.float64)
        best = [[min(float(np.linalg.norm(a - b)) for a in q for b in r64[j]) for j in range(n)]
                for q in queries.astype(np.float64)]
        for k in (1, 5, 30, n + 5):
            dist, idx = refs.search(queries, k)
            assert idx.shape == dist.shape == (len(queries), min(k, n))
            for b, di, ii in zip(best, dist, idx):
                literal = sorted(range(n), key=lambda j: (b[j], j))[:min(k, n)]
                assert ii.tolist() == literal
                np.testing.assert_allclose(di, [b[j] for j in literal], rtol=1e-9, atol=1e-9)
        assert refs.search(queries[:0], 5)[1].shape == (0, 5)
    finally:
        col.close()
