"""Atomic, durable file output: every file the tools write appears whole or not at all, power
cuts included (the file is fsynced before its rename, the folder after it)."""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np

from groundret.errors import InputError


def _prepare_parent(path: Path) -> None:
    created = []
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        created.append(folder)
        folder = folder.parent
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(path.parent, f"cannot create output folder ({exc.strerror or exc})") from None
    if not os.access(path.parent, os.W_OK):
        raise InputError(path, "output folder is not writable")
    for made in reversed(created):  # a new folder's entry in its parent must survive a power cut too
        fsync_folder(made.parent)


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_file(path: str | Path) -> None:
    """Flush a written file's data to the disk (before it is renamed into place)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_folder(folder: str | Path) -> None:
    """Make the entries of ``folder`` (a rename, a new file) durable; a no-op where folders cannot be synced."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems refuse to sync a folder; the rename itself is still atomic
    finally:
        os.close(fd)


def sync_filesystem(folder: str | Path) -> None:
    """Flush every written file of the filesystem holding ``folder`` (``syncfs``; ``sync`` elsewhere).

    One call makes many files durable at once where an fsync each would cost more than
    writing them (``groundret synth``'s images, before the pose files that list them).
    """
    try:
        import ctypes

        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            if ctypes.CDLL(None, use_errno=True).syncfs(fd) == 0:
                return
        finally:
            os.close(fd)
    except (OSError, AttributeError):
        pass
    os.sync()


@contextlib.contextmanager
def atomic_path(path: str | Path, synced: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``. On success the file is fsynced, renamed onto
    ``path`` and the folder fsynced: ``path`` is there whole or not at all, power cuts included.

    ``synced``: the caller fsyncs the temporary file itself.
    """
    path = Path(path)
    _prepare_parent(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_current_umask())  # mkstemp makes 0600; outputs get the usual mode
    try:
        yield tmp_path
        if not synced:
            fsync_file(tmp_path)
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise
    fsync_folder(path.parent)


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", encoding: str | None = "utf-8") -> Iterator[IO[Any]]:
    """Open a temporary file for writing; it replaces ``path`` (durably) when the block ends without error."""
    if "b" in mode:
        encoding = None
    with atomic_path(path, synced=True) as tmp:
        with open(tmp, mode, encoding=encoding) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_write(path, "wb") as handle:
        handle.write(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    with atomic_write(path, "w") as handle:
        handle.write(text)
    return Path(path)


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = 1) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def atomic_save_npz(path: str | Path, **arrays: np.ndarray) -> Path:
    with atomic_write(path, "wb") as handle:
        np.savez(handle, **arrays)
    return Path(path)


def write_image(path: str | Path, image: np.ndarray, params: list[int] | None = None) -> Path:
    """Encode ``image`` by the file suffix (cv2) and write it atomically."""
    import cv2

    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image, params or [])
    if not ok:
        raise InputError(path, "could not encode image")
    return atomic_write_bytes(path, buf.tobytes())


def read_text_lines(path: str | Path) -> list[str]:
    """The lines of a UTF-8 text file (BOM dropped), or an ``InputError`` naming the file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, expected a file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise InputError(path, "not UTF-8 text", line=line) from None
    return text.splitlines()
