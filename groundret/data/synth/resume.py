"""Resuming an interrupted ``groundret synth``: what it finished is kept, the rest is drawn.

While a run is unfinished, ``OUT/.synth-progress.json`` (``Progress``) holds for each texture
it started the key of that texture's plan (``plan_key``: every path, pose, condition and seed,
and a digest of the generator's code) and whether the texture is finished. A rerun keeps a
finished texture of the same key as it is, and in a started one every image that is there and
whole; a texture started under another key (or by no recorded run) first loses its images, so
that an image of another world is never kept. The file goes when the whole run is finished,
so a finished dataset holds only the SPEC layout.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from groundret.io import atomic_write_json, fsync_folder

MARKER = ".synth-progress.json"
_PNG_HEAD = b"\x89PNG\r\n\x1a\n"
_PNG_TAIL = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the empty IEND chunk every PNG ends with


def plan_key(plan: Any, generator: str) -> str:
    """A digest of everything that decides the bytes of a texture's files (a ``TexturePlan``)."""
    digest = hashlib.sha256()
    groups = [("database", plan.database_paths, plan.database_poses, plan.database_travel, None)]
    groups += [(s.spec.name, s.paths, s.poses, s.travel, s.conditions) for s in plan.sequences]
    digest.update(json.dumps({"generator": generator, "name": plan.name, "salt": plan.salt, "seed": plan.seed,
                              "camera": [plan.camera.width, plan.camera.height]}).encode())
    for name, paths, poses, travel, conditions in groups:
        digest.update(json.dumps([name, list(paths), conditions]).encode())
        for array in (poses, travel):
            digest.update(np.ascontiguousarray(array, np.float64).tobytes())
    return digest.hexdigest()[:32]


def whole_png(path: Path) -> bool:
    """The file begins and ends as a PNG does (cheap; images are renamed into place whole, but
    a power cut can still truncate a file that was not synced)."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(len(_PNG_HEAD))
            if handle.seek(0, 2) < len(_PNG_HEAD) + len(_PNG_TAIL):
                return False
            handle.seek(-len(_PNG_TAIL), 2)
            return head == _PNG_HEAD and handle.read() == _PNG_TAIL
    except OSError:
        return False


class Progress:
    """``OUT/.synth-progress.json``: ``{"textures": {name: {"key", "finished"}}}`` (module doc)."""

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.path = self.out / MARKER
        try:
            textures = json.loads(self.path.read_text(encoding="utf-8"))["textures"]
            self.textures = {str(n): {"key": str(t["key"]), "finished": bool(t["finished"])} for n, t in textures.items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            self.textures = {}  # none, or unreadable: nothing is trusted

    def _save(self) -> None:
        atomic_write_json(self.path, {"textures": self.textures})

    def finished(self, name: str, key: str) -> bool:
        """Texture ``name`` was finished under ``key`` by an interrupted run (its ``database.txt``,
        written last, is there)."""
        return self.textures.get(name) == {"key": key, "finished": True} and (self.out / name / "database.txt").is_file()

    def start(self, root: Path, plan: Any, key: str) -> set[str]:
        """Prepare ``root`` for ``plan``; returns the images (absolute paths) to keep, not draw.

        Removes what an earlier run left that this one would not overwrite or list: the pose
        files (``database.txt`` first: it marks a finished texture), a killed writer's temporary
        files and images outside the plan, and every image when no run recorded here drew
        this plan.
        """
        same = self.textures.get(plan.name, {}).get("key") == key
        (root / "database.txt").unlink(missing_ok=True)
        for seq in plan.sequences:
            (root / f"{seq.spec.name}.test").unlink(missing_ok=True)
            (root / f"{seq.spec.name}.txt").unlink(missing_ok=True)
        planned = set(plan.database_paths) | {p for s in plan.sequences for p in s.paths}
        for folder in ["database"] + [s.spec.name for s in plan.sequences]:
            d = root / folder
            d.mkdir(exist_ok=True)
            for f in d.iterdir():
                leftover = f.name.startswith(".") and f.name.endswith(".tmp")
                if leftover or (f.suffix == ".png" and (not same or f"{folder}/{f.name}" not in planned)):
                    f.unlink(missing_ok=True)
        self.textures[plan.name] = {"key": key, "finished": False}
        self._save()  # durable, and after the removals above
        return {str(root / rel) for rel in planned if same and whole_png(root / rel)}

    def finish(self, name: str) -> None:
        """Texture ``name`` is complete (its pose files written)."""
        self.textures[name]["finished"] = True
        self._save()

    def close(self) -> None:
        """The whole run is finished: the record goes."""
        self.path.unlink(missing_ok=True)
        fsync_folder(self.out)
