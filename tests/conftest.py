"""Shared fixtures: one tiny synthetic dataset per test session, and an isolated cache."""
from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Caches go to a per-session temporary folder, never to the user's home."""
    root = tmp_path_factory.getbasetemp() / "cache"
    monkeypatch.setenv("GROUNDRET_CACHE", str(root))
    yield


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """A `tiny` preset dataset with all six textures (read-only by convention: copy to modify)."""
    from groundret.synth import generate

    out = tmp_path_factory.mktemp("tiny") / "data"
    generate(out, preset="tiny", seed=0)
    return out


@pytest.fixture
def tiny_copy(tiny_data, tmp_path) -> Path:
    """A private, writable copy of the tiny dataset for tests that damage it."""
    import shutil

    dst = tmp_path / "data"
    shutil.copytree(tiny_data, dst)
    return dst
