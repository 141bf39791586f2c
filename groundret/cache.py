"""Content-keyed caches: a cached file is trusted only if its key covers everything that made it.

A caller keys an entry by its inputs (dataset fingerprint, checkpoint hash, preprocessing,
parameters: ``make_key``); ``cached_arrays`` adds what made the numbers besides the inputs:
the versions of Python and of the numerical libraries (``environment``) and a digest of the
code that computed them (``code_digest``: the module of the ``compute`` function and every
project module it imports, transitively). Files are written atomically and durably and carry
their full key, which is checked on load, so a killed run, a changed input, an upgraded
library or edited code never leaves anything trusted.

The cache is bounded: after each write the least recently used entries (by modification time,
which a hit refreshes) are deleted until all of them together are at most ``cache_limit_bytes``:
``$GROUNDRET_CACHE_MAX_GB`` where set, else what leaves ``MIN_FREE_FRACTION`` of the cache's
disk free (so the limit scales with the machine). The entry just written is kept whatever its
size. A deleted entry only costs its recomputation.
"""
from __future__ import annotations

import ast
import contextlib
import functools
import hashlib
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from groundret.io import atomic_save_npz

# Distributions whose code computes cached numbers (absent ones are left out of the key).
LIBRARIES = ("numpy", "scipy", "torch", "torchvision", "opencv-contrib-python-headless", "opencv-python-headless",
             "opencv-python", "faiss-cpu", "scikit-learn", "pillow", "shapely", "rerun-sdk")
# Top-level packages of this project: their imports are followed by ``code_digest``.
PROJECT_PACKAGES = ("groundret", "groundviz")
_ROOT = Path(__file__).resolve().parent.parent
MIN_FREE_FRACTION = 0.05  # of the cache's file system, kept free by pruning (no $GROUNDRET_CACHE_MAX_GB)


def cache_root() -> Path:
    """``$GROUNDRET_CACHE`` or ``~/.cache/groundret``."""
    env = os.environ.get("GROUNDRET_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "groundret"


def cache_limit_bytes(root: Path, used: int) -> int:
    """The most bytes the entries under ``root`` may take, ``used`` being what they take now:
    ``$GROUNDRET_CACHE_MAX_GB`` (GB of 1e9 bytes) where it is a number >= 0, else ``used`` plus the
    free space above MIN_FREE_FRACTION of the file system."""
    import shutil

    with contextlib.suppress(ValueError):
        gb = float(os.environ.get("GROUNDRET_CACHE_MAX_GB", ""))
        if gb >= 0:
            return int(gb * 1e9)
    disk = shutil.disk_usage(root)
    return max(0, used + disk.free - int(MIN_FREE_FRACTION * disk.total))


def prune(root: Path, keep: Path | None = None, limit: int | None = None) -> list[Path]:
    """Delete the least recently used entries (``*.npz`` one folder below ``root``, oldest
    modification time first) until the rest total at most ``limit`` bytes (None:
    ``cache_limit_bytes``); ``keep`` is never deleted. Returns the deleted paths, oldest first."""
    entries = []
    for path in Path(root).glob("*/*.npz"):
        try:
            st = path.stat()
        except OSError:  # deleted meanwhile by another process
            continue
        entries.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in entries)
    limit = cache_limit_bytes(Path(root), total) if limit is None else limit
    deleted = []
    for _, size, path in sorted(entries, key=lambda e: e[0]):
        if total <= limit:
            break
        if keep is not None and path == keep:
            continue
        try:
            path.unlink()
        except OSError:
            continue
        total -= size
        deleted.append(path)
    return deleted


def make_key(**parts: Any) -> str:
    """A stable hash of keyword parts (JSON-serialisable; Paths become strings)."""
    blob = json.dumps(parts, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def file_digest(path: str | Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


@functools.lru_cache(maxsize=None)
def environment() -> dict:
    """Python, the machine type and the installed versions of ``LIBRARIES`` (read from their
    metadata: nothing is imported)."""
    from importlib import metadata

    versions = {}
    for dist in LIBRARIES:
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return {"python": platform.python_version(), "machine": platform.machine(), "libraries": versions}


def _module_file(name: str) -> Path | None:
    """The source file of project module ``name`` (a module or a package), or None."""
    if name.split(".")[0] not in PROJECT_PACKAGES:
        return None
    base = _ROOT.joinpath(*name.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imports(path: Path, name: str) -> set[str]:
    """Project modules ``path`` imports anywhere (function-level imports too), with their packages."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_bytes())):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]  # a name may be a submodule
        for target in targets:
            parts = target.split(".")
            found.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))  # importing a.b runs a too
    return {m for m in found if _module_file(m) is not None}


def code_files(module: str) -> dict[str, Path]:
    """``module`` and every project module it imports, transitively: ``{name: source file}``
    (empty when ``module`` has no source file)."""
    start = _module_file(module)
    if start is None:  # a module outside the project (a test, a script): its own file, then its imports
        file = getattr(sys.modules.get(module), "__file__", None)
        start = Path(file) if file and Path(file).is_file() else None
    if start is None:
        return {}
    seen: dict[str, Path] = {module: start}
    todo = [module]
    while todo:
        name = todo.pop()
        for dep in _imports(seen[name], name):
            if dep not in seen:
                seen[dep] = _module_file(dep)  # type: ignore[assignment]
                todo.append(dep)
    return seen


@functools.lru_cache(maxsize=None)
def code_digest(module: str) -> str:
    """SHA-256 (32 hex digits) of the source of ``code_files(module)``: the code whose change can
    change what ``module`` computes (all of the project's where ``module`` has no file)."""
    files = code_files(module)
    if not files:
        return _whole_project_digest()
    digest = hashlib.sha256()
    for name in sorted(files):
        digest.update(name.encode() + b"\0" + files[name].read_bytes() + b"\0")
    return digest.hexdigest()[:32]


@functools.lru_cache(maxsize=None)
def _whole_project_digest() -> str:
    digest = hashlib.sha256()
    for pkg in PROJECT_PACKAGES:
        for path in sorted((_ROOT / pkg).rglob("*.py")):
            digest.update(path.relative_to(_ROOT).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:32]


def _defining_module(compute: Callable) -> str:
    func = getattr(compute, "func", compute)  # functools.partial
    return getattr(func, "__module__", None) or ""


def entry_key(key: str, compute: Callable) -> str:
    """The full key of a cache entry: the caller's ``key`` of its inputs, the environment and
    the digest of the code of ``compute``."""
    return make_key(entry=key, environment=environment(), code=code_digest(_defining_module(compute)))


def cached_arrays(kind: str, key: str, compute: Callable[[], dict[str, np.ndarray]], root: Path | None = None) -> dict[str, np.ndarray]:
    """Load ``kind/<full key>.npz`` if it is whole and carries that key; else compute, store, return.

    ``key``: the caller's key of the inputs (``make_key``); the full key adds ``entry_key``'s parts.
    """
    full = entry_key(key, compute)
    base = root or cache_root()
    path = base / kind / f"{full}.npz"
    arrays: dict[str, np.ndarray] | None = None
    if path.exists():
        try:
            # The file handle is ours: np.load leaves its own open when a truncated file fails to parse.
            with open(path, "rb") as handle, np.load(handle, allow_pickle=False) as data:
                if str(data["__key__"]) == full:
                    arrays = {k: data[k] for k in data.files if k != "__key__"}
            if arrays is not None:
                with contextlib.suppress(OSError):
                    os.utime(path)  # a hit: most recently used, the last to be pruned
                return arrays
        except Exception:  # a corrupt or foreign file is never trusted: recompute
            pass
    arrays = compute()
    try:
        atomic_save_npz(path, __key__=np.array(full), **arrays)
        prune(base, keep=path)
    except OSError:
        pass  # an unwritable cache only costs time
    return arrays
