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
