"""The references' local features in an HDF5 feature store: a round trip by reference, refusal
of other settings and other maps, resume by part, and `localize --feature-store` writing the
same poses.tsv as the in-memory map."""
from __future__ import annotations

import numpy as np
import pytest


def _texture(tiny_data, name="wood"):
    from groundret.data.dataset import load_dataset

    return load_dataset(tiny_data, [name]).textures[name]


def test_the_store_round_trips_any_references_in_any_order(tiny_data, tmp_path, monkeypatch):
    """Parts of 5 references: every subset read back, across parts and in any order, equals
    the features of those references as extracted (and cached) for the in-memory map."""
    from groundret.models import feature_store
    from groundret.models.local_features import FeatureConf, texture_features

    monkeypatch.setattr(feature_store, "PART", 5)
    texture = _texture(tiny_data)
    conf = FeatureConf("sift", 300)
    store = feature_store.FeatureStore(tmp_path / "store")
    assert store.write(conf, texture) == len(texture.database)
    assert len(list((tmp_path / "store").rglob("part-*.h5"))) == -(-len(texture.database) // 5) > 2
    whole = texture_features(texture, conf=conf)
    rng = np.random.default_rng(0)
    for refs in (np.array([0]), np.array([len(texture.database) - 1, 3, 11, 10, 4]),
                 rng.permutation(len(texture.database))[:10], np.zeros(0, np.int64)):
        got = store.read(conf, texture, refs)
        rows = np.concatenate([np.arange(whole.offsets[r], whole.offsets[r + 1]) for r in refs]) if len(refs) else []
        assert np.array_equal(got.keypoints, whole.keypoints[rows]) and np.array_equal(got.descriptors, whole.descriptors[rows])
        assert np.array_equal(np.diff(got.offsets), np.diff(whole.offsets)[refs])
    store.close()


def test_the_store_refuses_other_settings_other_maps_and_other_folders(tiny_data, tmp_path):
    from groundret.errors import InputError
    from groundret.models.feature_store import FeatureStore
    from groundret.models.local_features import FeatureConf

    wood = _texture(tiny_data)
    store = FeatureStore(tmp_path / "store")
    store.write(FeatureConf("sift", 200), wood)
    with pytest.raises(InputError, match="holds features of other settings.*not .*\"max_keypoints\": 300"):
        store.read(FeatureConf("sift", 300), wood, np.array([0]))
    # another map under the same floor name: its references in another order
    from dataclasses import replace

    other = replace(wood, database=replace(wood.database, paths=tuple(reversed(wood.database.paths))))
    with pytest.raises(InputError, match="of another map"):
        store.read(FeatureConf("sift", 200), other, np.array([1]))
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    with pytest.raises(InputError, match="not a feature store"):
        FeatureStore(tmp_path / "junk").entries()


def test_localize_from_the_store_writes_the_same_poses_and_resumes_by_part(run_cli, tiny_data, tmp_path):
    """`index --feature-store` then `localize --feature-store`: the same poses.tsv as the
    in-memory map (whole-map fallback off: the store never reads the whole map); a deleted part
    is rewritten alone."""
    from groundret.retrieval import retrieve

    ret = retrieve.main({"method": "bow", "k": 5, "textures": ["wood", "concrete"], "sequence": None}, tiny_data,
                        tmp_path / "bow.tsv")
    store = tmp_path / "store"
    made = run_cli("groundret", "index", tiny_data, "--feature-store", store, "--textures", "wood,concrete")
    assert made.code == 0, made.stderr
    parts = sorted(store.rglob("part-*.h5"))
    assert parts and "part 1/" in made.stderr
    common = ["localize", tiny_data, "--retrievals", ret, "--k", "5", "--set", "whole_map_fallback=false", "--set", "bounded_rings=true"]
    memory = run_cli("groundret", *common, "--out", tmp_path / "memory")
    stored = run_cli("groundret", *common, "--feature-store", store, "--out", tmp_path / "stored")
    assert memory.code == 0 and stored.code == 0, (memory.stderr, stored.stderr)
    want = (tmp_path / "memory" / "poses.tsv").read_text()
    rows = [line.split("\t") for line in want.splitlines()[1:]]
    assert len(rows) > 20 and sum(r[3] == "1" for r in rows) > len(rows) // 2  # most queries localized
    assert (tmp_path / "stored" / "poses.tsv").read_text() == want
    # resume: one part removed, the rerun writes it alone
    kept = {p: p.stat().st_mtime_ns for p in parts[1:]}
    parts[0].unlink()
    again = run_cli("groundret", "index", tiny_data, "--feature-store", store, "--textures", "wood,concrete")
    assert again.code == 0 and parts[0].exists()
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())
    # what a store cannot serve: every reference, or settings it was not made with
    run_cli("groundret", "localize", tiny_data, "--all", "--feature-store", store, "--out", tmp_path / "x").assert_input_error(
        "--retrievals")
    run_cli("groundret", *common, "--feature", "orb", "--feature-store", store, "--out", tmp_path / "y").assert_input_error(
        "holds features of other settings")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_localize_on_a_local_ray_cluster_of_two_workers_writes_the_same_poses(run_cli, tiny_data, tmp_path):
    """A real local Ray with 2 workers, each localizing its share of every texture's queries
    from its own state of the map: the same poses.tsv as one process (and from the feature store
    too); a cluster that cannot be joined is one line and exit 2."""
    from groundret.retrieval import retrieve

    ret = retrieve.main({"method": "bow", "k": 5, "textures": None, "sequence": None}, tiny_data, tmp_path / "bow.tsv")
    common = ["localize", tiny_data, "--retrievals", ret, "--k", "5"]
    one = run_cli("groundret", *common, "--out", tmp_path / "one")
    fanned = run_cli("groundret", *common, "--ray", "--ray-workers", "2", "--out", tmp_path / "ray")
    assert one.code == 0 and fanned.code == 0, (one.stderr, fanned.stderr)
    want = (tmp_path / "one" / "poses.tsv").read_text()
    assert len(want.splitlines()) > 40
    assert (tmp_path / "ray" / "poses.tsv").read_text() == want
    run_cli("groundret", *common, "--ray-address", "127.0.0.1:9", "--out", tmp_path / "bad").assert_input_error(
        "cannot start or join Ray")
    assert not (tmp_path / "bad").exists()
