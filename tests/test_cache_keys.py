"""Cache keys hold everything that made an entry: the inputs, the library versions and the code."""
from __future__ import annotations

import hashlib

import numpy as np


def test_environment_names_the_numerical_libraries():
    from groundret.cache import environment

    env = environment()
    assert env["python"] and env["machine"]
    assert {"numpy", "torch", "scipy", "faiss-cpu"} <= set(env["libraries"])
    assert any(name.startswith("opencv") for name in env["libraries"])
    assert env["libraries"]["numpy"] == np.__version__


def test_code_files_follow_imports_transitively_and_nothing_else():
    from groundret.cache import code_files

    files = code_files("groundret.retrieval.bow")
    # bow -> local_features (the SIFT extraction whose output it caches), imported packages included
    assert {"groundret.retrieval.bow", "groundret.models.local_features", "groundret.cache", "groundret", "groundret.models"} <= set(files)
    assert all(path.is_file() for path in files.values())
    assert "groundviz.viewer" not in files and not any(m.startswith("groundret.training") for m in files)
    # function-level imports count: the trainer imports the losses inside a function
    assert "groundret.training.losses" in code_files("groundret.training.netvlad")


def test_code_digest_is_the_digest_of_those_files():
    from groundret.cache import code_digest, code_files

    files = code_files("groundret.data.images")
    digest = hashlib.sha256()
    for name in sorted(files):
        digest.update(name.encode() + b"\0" + files[name].read_bytes() + b"\0")
    assert code_digest("groundret.data.images") == digest.hexdigest()[:32]
    assert code_digest("groundret.data.images") != code_digest("groundret.retrieval.bow")


def test_entry_key_holds_the_inputs_the_environment_and_the_computing_code():
    from groundret.cache import code_digest, entry_key, environment, make_key

    def compute() -> dict:
        return {}

    key = entry_key("inputs", compute)
    assert key == make_key(entry="inputs", environment=environment(), code=code_digest(__name__))
    assert key != entry_key("other inputs", compute)
    from groundret.io import read_text_lines

    assert entry_key("inputs", read_text_lines) != key  # the same inputs computed by other code: another entry


def test_cached_arrays_trust_only_an_entry_of_the_same_full_key(tmp_path):
    from groundret.cache import cached_arrays, entry_key

    calls = []

    def compute() -> dict:
        calls.append(1)
        return {"a": np.arange(4)}

    first = cached_arrays("k", "in", compute, root=tmp_path)
    again = cached_arrays("k", "in", compute, root=tmp_path)
    assert len(calls) == 1 and np.array_equal(first["a"], again["a"])
    (path,) = (tmp_path / "k").glob("*.npz")
    assert path.stem == entry_key("in", compute)
    with np.load(path) as data:
        assert str(data["__key__"]) == path.stem


def test_prune_deletes_the_least_recently_used_entries_down_to_the_limit(tmp_path):
    import os

    from groundret.cache import prune

    sizes = {"a": 100, "b": 200, "c": 300, "d": 400}
    paths = {}
    for age, (name, size) in enumerate(sizes.items()):  # a oldest ... d newest
        path = tmp_path / ("x" if name in "ab" else "y") / f"{name}.npz"
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(b"\0" * size)
        os.utime(path, (1000 + age, 1000 + age))
        paths[name] = path
    (tmp_path / "x" / "other.txt").write_bytes(b"\0" * 5000)  # not an entry: never counted nor deleted
    assert prune(tmp_path, limit=10_000) == []
    # 1,000 bytes over a 650 limit: a, b and c go (oldest first), the kept c is skipped
    assert prune(tmp_path, keep=paths["b"], limit=650) == [paths["a"], paths["c"]]
    assert sorted(p.name for p in tmp_path.glob("*/*")) == ["b.npz", "d.npz", "other.txt"]
    assert prune(tmp_path, limit=0) == [paths["b"], paths["d"]]


def test_a_cache_hit_is_the_last_entry_pruned_and_the_limit_is_read_from_the_environment(tmp_path, monkeypatch):
    import os
    import shutil

    from groundret.cache import cache_limit_bytes, cached_arrays, entry_key

    def compute() -> dict:
        return {"v": np.zeros(1000)}

    monkeypatch.setenv("GROUNDRET_CACHE_MAX_GB", "1")
    for name in ("a", "b"):
        cached_arrays("k", name, compute, root=tmp_path)
    a, b = (tmp_path / "k" / f"{entry_key(name, compute)}.npz" for name in ("a", "b"))
    size = a.stat().st_size
    os.utime(a, (1000, 1000))  # a older than b
    os.utime(b, (2000, 2000))
    cached_arrays("k", "a", compute, root=tmp_path)  # a hit: a is now the most recently used
    assert a.stat().st_mtime > 2000
    monkeypatch.setenv("GROUNDRET_CACHE_MAX_GB", str(2.5 * size / 1e9))  # room for two entries
    assert cache_limit_bytes(tmp_path, 0) == int(2.5 * size)
    cached_arrays("k", "c", compute, root=tmp_path)  # written, then the least recently used (b) pruned
    c = tmp_path / "k" / f"{entry_key('c', compute)}.npz"
    assert a.exists() and c.exists() and not b.exists()
    monkeypatch.setenv("GROUNDRET_CACHE_MAX_GB", "0")
    cached_arrays("k", "d", compute, root=tmp_path)  # the entry just written is kept whatever the limit
    assert [p.stem for p in (tmp_path / "k").glob("*.npz")] == [entry_key("d", compute)]

    monkeypatch.delenv("GROUNDRET_CACHE_MAX_GB")
    disk = shutil.disk_usage(tmp_path)  # the default: the limit that keeps 5 % of the disk free
    expected = max(0, 10**9 + disk.free - int(0.05 * disk.total))
    assert abs(cache_limit_bytes(tmp_path, 10**9) - expected) < 10**8  # the free space may move meanwhile


def test_a_new_query_sequence_reuses_every_cache_entry_of_the_references(run_cli, tiny_copy, tmp_path):
    """What is computed from the map alone (the references' features and embeddings, BoW, the
    map's whitening) is keyed by the map or by the image files it read: a query sequence added
    to a floor reuses all of it. Only the decoded image store, which holds every image of the
    floor, queries too, is made again. A reference file changed makes its entries again."""
    import os
    import shutil

    cache = tmp_path / "cache"
    env = {"GROUNDRET_CACHE": str(cache)}
    root = tiny_copy / "wood"
    for method in ("dml", "bow"):
        assert run_cli("groundret", "retrieve", tiny_copy, "--method", method, "--textures", "wood", "--k", "3",
                       "--out", tmp_path / f"{method}.tsv", env=env).code == 0
    old = sorted(p for p in cache.rglob("*.npz") if p.parent.name != "images")
    assert len(old) >= 4
    for path in old:
        os.utime(path, (1_000, 1_000))  # a hit makes an entry the most recently used: its time changes
    shutil.copytree(root / "test", root / "test_extra")
    for suffix in (".txt", ".test"):
        shutil.copy(root / f"test{suffix}", root / f"test_extra{suffix}")
    for method in ("dml", "bow"):
        assert run_cli("groundret", "retrieve", tiny_copy, "--method", method, "--textures", "wood", "--k", "3",
                       "--out", tmp_path / f"{method}2.tsv", env=env).code == 0
    assert "wood\ttest_extra\t" in (tmp_path / "dml2.tsv").read_text()
    assert [p for p in old if p.stat().st_mtime == 1_000] == []  # every entry reused
    # a reference image rewritten (the same pixels, a new file): the map's entries are made again
    first = root / "database" / sorted(os.listdir(root / "database"))[0]
    first.write_bytes(first.read_bytes())
    for path in old:
        os.utime(path, (1_000, 1_000))
    assert run_cli("groundret", "retrieve", tiny_copy, "--method", "bow", "--textures", "wood", "--k", "3",
                   "--out", tmp_path / "bow3.tsv", env=env).code == 0
    assert any(p.stat().st_mtime == 1_000 for p in old if "bow" in p.parent.name)
