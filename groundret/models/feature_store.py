"""Reference local features on disk, read by reference: an HDF5 feature store.

Localization matches a query against its candidates' keypoints only; at a million references
(about 128 KB of SIFT a reference) the whole map's features do not fit in memory. The store
keeps them on disk, in HDF5 (``h5py``, as hloc keeps its features), and ``read(texture, refs)``
reads just those references, so memory is bounded by the candidates, not the map.

Layout of a store folder::

    store.json                        what it holds: per entry, the feature settings (FeatureConf.key())
    <entry>/<floor>/part-00000.h5     references 0 .. PART-1 of that floor, in the map's order
    <entry>/<floor>/part-00001.h5     ...

A part holds ``keypoints`` (n, 4) float32 (x, y, response, angle as ``Extractor`` gives them),
``descriptors`` (n, D), ``offsets`` (PART + 1,) int64 and ``images`` (its references' paths, checked
against the map when read: a store of another map is refused). Each part is written whole to a
temporary file and renamed into place (fsynced): a killed run leaves whole parts, and a rerun
writes only the missing ones. Asking a store for feature settings it was not made with is one
``InputError`` line naming both.
"""
from __future__ import annotations

import hashlib
import json
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np

from groundret.errors import InputError
from groundret.models.local_features import FeatureConf, FeatureSet

PART = 256  # references a part file
STORE_VERSION = 1
INDEX_FILE = "store.json"


def entry_of(conf: FeatureConf) -> str:
    """The folder name of one feature setting's entry."""
    text = json.dumps(conf.key(), sort_keys=True)
    return "features-" + hashlib.blake2b(text.encode(), digest_size=8).hexdigest()


def _floor_folder(texture: str) -> str:
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in texture)[:48]
    return f"{safe}-{hashlib.blake2b(texture.encode(), digest_size=4).hexdigest()}"


class FeatureStore:
    """A feature store folder; thread-safe reads (one open file a part, kept)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._open: dict[Path, Any] = {}
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ index
    def entries(self) -> dict[str, dict]:
        """entry folder -> its feature settings, as store.json lists them ({} for a new store)."""
        path = self.root / INDEX_FILE
        if not path.exists():
            if self.root.exists() and any(self.root.iterdir()):
                raise InputError(self.root, f"not a feature store (no {INDEX_FILE}); give a new or empty folder")
            return {}
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(path, f"cannot read the feature store's index ({exc})") from None
        if not isinstance(obj, dict) or obj.get("version") != STORE_VERSION or not isinstance(obj.get("entries"), dict):
            raise InputError(path, f"not a groundret feature store of version {STORE_VERSION}")
        return obj["entries"]

    def register(self, conf: FeatureConf) -> str:
        """Add ``conf``'s entry to the store's index (before its parts are written); its name."""
        from groundret.io import atomic_write_json

        entries = self.entries()
        name = entry_of(conf)
        if name not in entries:
            entries[name] = conf.key()
            atomic_write_json(self.root / INDEX_FILE, {"version": STORE_VERSION, "entries": entries})
        return name

    def entry(self, conf: FeatureConf) -> str:
        """The entry of ``conf``; an InputError naming what the store holds where it lacks it."""
        entries = self.entries()
        name = entry_of(conf)
        if name not in entries:
            held = "; ".join(json.dumps(v, sort_keys=True) for v in entries.values()) or "nothing"
            raise InputError(self.root, f"this feature store holds features of other settings ({held}), not "
                                        f"{json.dumps(conf.key(), sort_keys=True)}; build it with these settings "
                                        "(groundret index --feature-store)")
        return name

    def _part_path(self, entry: str, texture: str, part: int) -> Path:
        return self.root / entry / _floor_folder(texture) / f"part-{part:05d}.h5"

    # ------------------------------------------------------------------ writing
    def missing_parts(self, conf: FeatureConf, texture: Any) -> list[int]:
        """The parts of ``texture``'s references not yet stored with ``conf``."""
        entry = entry_of(conf)
        parts = range((len(texture.database) + PART - 1) // PART)
        return [p for p in parts if not self._part_path(entry, texture.name, p).exists()]

    def write(self, conf: FeatureConf, texture: Any, extract: Callable[[list[str]], FeatureSet] | None = None,
              parts: list[int] | None = None, progress: Callable[[int, int], None] | None = None) -> int:
        """Store the features of ``texture``'s references with ``conf`` (only the missing parts,
        or ``parts``); ``extract(paths) -> FeatureSet`` (default: extracted here, uncached).
        Returns the references written."""
        from groundret.models.local_features import extract_images

        entry = self.register(conf)
        todo = self.missing_parts(conf, texture) if parts is None else parts
        extract = extract or (lambda paths: extract_images(texture.load_image, paths, conf, desc=f"{conf.name} {texture.name}"))
        paths = list(texture.database.paths)
        written = 0
        for i, part in enumerate(todo):
            names = paths[part * PART:(part + 1) * PART]
            self.write_part(entry, texture.name, part, names, extract(names))
            written += len(names)
            if progress is not None:
                progress(i + 1, len(todo))
        return written

    def write_part(self, entry: str, texture: str, part: int, images: list[str], fs: FeatureSet) -> Path:
        """One part file, written whole (a temporary file fsynced and renamed into place)."""
        import h5py

        from groundret.io import atomic_path

        path = self._part_path(entry, texture, part)
        with atomic_path(path, synced=True) as tmp:
            with h5py.File(tmp, "w") as f:
                f.create_dataset("keypoints", data=np.asarray(fs.keypoints, np.float32))
                f.create_dataset("descriptors", data=np.asarray(fs.descriptors))
                f.create_dataset("offsets", data=np.asarray(fs.offsets, np.int64))
                f.create_dataset("images", data=np.array(images, dtype=h5py.string_dtype()))
        return path

    # ------------------------------------------------------------------ reading
    def _file(self, path: Path) -> Any:
        import h5py

        with self._lock:
            if path not in self._open:
                if not path.exists():
                    raise InputError(self.root, f"lacks {path.relative_to(self.root)} (run groundret index --feature-store again)")
                self._open[path] = h5py.File(path, "r")
            return self._open[path]

    def read(self, conf: FeatureConf, texture: Any, refs: np.ndarray) -> FeatureSet:
        """The features of references ``refs`` (R',) of ``texture``, in that order."""
        entry = self.entry(conf)
        paths = texture.database.paths
        kps, descs, counts = [], [], [0]
        for r in np.asarray(refs, np.int64):
            part, local = divmod(int(r), PART)
            f = self._file(self._part_path(entry, texture.name, part))
            if f["images"][local].decode() != paths[r]:
                raise InputError(self.root, f"its features of {texture.name} are of another map (reference {r} is "
                                            f"{f['images'][local].decode()!r}, not {paths[r]!r}); build a new store")
            a, b = f["offsets"][local:local + 2]
            kps.append(f["keypoints"][a:b])
            descs.append(f["descriptors"][a:b])
            counts.append(int(b - a))
        if not kps:
            return FeatureSet(np.zeros((0, 4), np.float32), np.zeros((0, 128), np.float32), np.zeros(1, np.int64))
        return FeatureSet(np.concatenate(kps), np.concatenate(descs), np.cumsum(counts).astype(np.int64))

    def disk_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.root.rglob("*.h5"))

    def close(self) -> None:
        with self._lock:
            for f in self._open.values():
                f.close()
            self._open.clear()
