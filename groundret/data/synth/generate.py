"""Procedural ground-texture datasets in the Micro-GPS layout (``groundret synth``).

    from groundret.data.synth.generate import generate
    generate(Path("data"), preset="demo", textures=["concrete", "wood"], seed=3)

The world of each texture is a deterministic function of map coordinates
(``textures.render_patch``); every image renders its own footprint from it, so maps of any
size stream to disk with only poses held in memory. Same seed, same bytes.

Per texture it writes (SPEC section 1): ``database/NNNNNN.png`` and ``database.txt`` (a
lawn-mower reference grid), ``<seq>/NNNNNN.png``, ``<seq>.test`` and ``<seq>.txt`` for each
query sequence, ``calibration.json``, ``splits.json``, and ``synth.json`` (how it was made:
preset, seed, grid, per-frame capture conditions). Images are written atomically and the
pose files last (after a sync of the images), ``database.txt`` very last, so an interrupted
run never leaves a ``database.txt`` that lists a missing image. A rerun of an interrupted
run keeps the textures and the whole images it finished (``resume``): the same bytes as one run.
"""
from __future__ import annotations

import os
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from groundret.errors import InputError
from groundret.io import sync_filesystem
from groundret.data.synth.presets import PRESET_NAMES, PRESETS, Preset, SequenceSpec, resolve
from groundret.data.synth.capture import mixed_conditions
from groundret.data.synth.primitives import stable_seed
from groundret.data.synth.resume import Progress, plan_key
from groundret.data.synth.textures import FAMILIES, texture_salt
from groundret.data.synth.world import Camera, Grid, make_grid, overlap_for_count, query_poses, reference_poses

__all__ = ["generate", "plan_texture", "FAMILIES", "PRESETS", "PRESET_NAMES", "TexturePlan"]


@dataclass
class SequencePlan:
    spec: SequenceSpec
    paths: list[str]
    poses: np.ndarray            # (N, 3, 3)
    conditions: list[str]
    travel: np.ndarray           # direction of travel, map frame, radians


@dataclass
class TexturePlan:
    """Everything about one texture except its pixels: poses, paths, conditions."""

    name: str
    salt: int
    seed: int
    camera: Camera
    grid: Grid
    database_paths: list[str]
    database_poses: np.ndarray   # (N, 3, 3)
    database_travel: np.ndarray
    sequences: list[SequencePlan]

    @property
    def image_count(self) -> int:
        return len(self.database_paths) + sum(len(s.paths) for s in self.sequences)

    def jobs(self, root: Path) -> Iterator[tuple]:
        """(abs path, pose, condition, image seed, travel in image) for every image."""
        groups = [("database", self.database_paths, self.database_poses, ["normal"] * len(self.database_paths),
                   self.database_travel)]
        groups += [(s.spec.name, s.paths, s.poses, s.conditions, s.travel) for s in self.sequences]
        for kind, paths, poses, conditions, travel in groups:
            headings = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
            for i, rel in enumerate(paths):
                yield (str(root / rel), poses[i], conditions[i], stable_seed(self.seed, self.name, kind, i),
                       float(travel[i] - headings[i]))


def plan_texture(preset: Preset, texture: str, seed: int) -> TexturePlan:
    """The poses and conditions of one texture (cheap; no pixels)."""
    camera = Camera(*preset.resolution)
    size = preset.size_of(texture)
    overlap = preset.overlap if size.references is None else overlap_for_count(size.area_m2, size.references, camera)
    area = preset.area_override if preset.area_override is not None else size.area_m2
    grid = make_grid(area, overlap, camera)
    map_rng = np.random.default_rng(stable_seed(seed, texture, "map"))
    db_poses, db_travel = reference_poses(grid, camera, map_rng, preset.jitter_mm, preset.jitter_deg)
    width = max(6, len(str(grid.count - 1)))
    db_paths = [f"database/{i:0{width}d}.png" for i in range(grid.count)]
    sequences = []
    for spec in preset.sequences:
        rng = np.random.default_rng(stable_seed(seed, texture, "sequence", spec.name))
        poses, travel = query_poses(grid, camera, rng, spec.frames, preset.step_mm)
        conditions = mixed_conditions(rng, spec.frames) if spec.condition == "mixed" else [spec.condition] * spec.frames
        w = max(6, len(str(spec.frames - 1)))
        paths = [f"{spec.name}/{i:0{w}d}.png" for i in range(spec.frames)]
        sequences.append(SequencePlan(spec, paths, poses, conditions, travel))
    return TexturePlan(texture, texture_salt(seed, texture), seed, camera, grid, db_paths, db_poses, db_travel, sequences)


# ----------------------------------------------------------------------------- workers
def _tune_allocator() -> None:
    """Keep freed image-sized buffers in the heap instead of unmapping them (glibc).

    Rendering allocates and frees many arrays of a few hundred kB; by default glibc maps
    and unmaps each, and the page faults cost more system time than the rendering itself.
    """
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 64 << 20)   # M_MMAP_THRESHOLD
        libc.mallopt(-1, 256 << 20)  # M_TRIM_THRESHOLD
        libc.mallopt(-2, 64 << 20)   # M_TOP_PAD
    except (OSError, AttributeError):
        pass


def _exit_with_parent(parent: int) -> None:
    """A worker must not outlive the run (a killed parent leaves no orphans behind)."""
    import signal
    import threading
    import time

    try:
        import ctypes

        ctypes.CDLL("libc.so.6").prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG (Linux)
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _init_worker(parent: int) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # see _submit
    import cv2

    _exit_with_parent(parent)
    cv2.setNumThreads(1)
    _tune_allocator()
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Encode a PNG and put it in place atomically (temporary file, then rename).

    Unlike ``groundret.io.write_image`` it does not fsync each image (that costs ~20 ms an
    image, more than rendering it): a killed run leaves whole images or none, and ``generate``
    syncs the filesystem once per texture before the pose files that list them.
    """
    import cv2

    path = Path(path)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise InputError(path, "could not encode image")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as handle:
            handle.write(buf.tobytes())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise InputError(path, f"cannot write image ({exc.strerror or exc})") from None


def _submit(pool: ProcessPoolExecutor, *call: object) -> object:
    """``pool.submit(*call)``, with SIGINT blocked while it may start a worker.

    Ctrl-C reaches the terminal's whole process group; the parent stops the run and the
    workers finish their chunk. A worker inherits the blocked signal from its first
    instruction on (a Ctrl-C during its start-up would print a traceback), until
    ``_init_worker`` ignores it; in the parent a Ctrl-C of that moment waits, never lost.
    """
    import signal

    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        return pool.submit(*call)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _render_chunk(texture: str, salt: int, width: int, height: int, chunk: Sequence[tuple]) -> int:
    from groundret.data.synth.capture import capture

    for path, pose, condition, seed, travel in chunk:
        write_png(path, capture(texture, salt, pose, width, height, condition, seed, travel))
    return len(chunk)


def _chunks(items: Iterable[tuple], size: int) -> Iterator[list[tuple]]:
    chunk: list[tuple] = []
    for item in items:
        chunk.append(item)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


# ----------------------------------------------------------------------------- output
def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(out, "output exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(out, f"cannot create output folder ({exc.strerror or exc})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise InputError(out, "output folder is not writable")
    probe = out / f".groundret-synth-probe-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise InputError(out, f"output folder is not writable ({exc.strerror or exc})") from None


def _finish_texture(root: Path, plan: TexturePlan, preset: Preset) -> None:
    from groundret.data.pose_files import write_image_list, write_pose_file
    from groundret.io import atomic_write_json

    for seq in plan.sequences:
        write_pose_file(root / f"{seq.spec.name}.txt", seq.paths, seq.poses)
        write_image_list(root / f"{seq.spec.name}.test", seq.paths)
    atomic_write_json(root / "calibration.json", {"mm_per_px": plan.camera.mm_per_px})
    atomic_write_json(root / "splits.json", {
        "train": [s.spec.name for s in plan.sequences if s.spec.split == "train"],
        "test": [s.spec.name for s in plan.sequences if s.spec.split == "test"]})
    atomic_write_json(root / "synth.json", {
        "generator": "groundret synth", "preset": preset.name, "seed": plan.seed, "family": plan.name,
        "resolution": [plan.camera.width, plan.camera.height], "mm_per_px": plan.camera.mm_per_px,
        "footprint_mm": list(plan.camera.footprint_mm),
        "grid": {"nx": plan.grid.nx, "ny": plan.grid.ny, "step_mm": [plan.grid.step_x_mm, plan.grid.step_y_mm],
                 "size_mm": list(plan.grid.size_mm), "area_m2": plan.grid.area_m2, "overlap": plan.grid.overlap},
        "query_step_mm": preset.step_mm,
        "sequences": {s.spec.name: {"split": s.spec.split, "condition": s.spec.condition, "frames": len(s.paths),
                                    "conditions": s.conditions if s.spec.condition == "mixed" else None}
                      for s in plan.sequences},
    }, indent=None)
    write_pose_file(root / "database.txt", plan.database_paths, plan.database_poses)  # last


def generator_digest(folder: Path | None = None) -> str:
    """A digest of the generator's own source files (``folder``: this package): the same
    preset and seed drawn by other code is another world, so caches of generated data key
    on this too."""
    import hashlib

    digest = hashlib.sha256()
    for path in sorted(Path(folder or Path(__file__).parent).glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


def generate(out: Path | str, preset: str = "tiny", textures=None, seed: int = 0, **overrides) -> Path:
    """Generate a synthetic dataset under ``out`` and return ``out``.

    ``textures``: names or a comma-separated string (default: the preset's). Overrides:
    ``resolution`` ("WxH" or (W, H)), ``area_m2`` (per texture), ``jobs`` (processes),
    ``progress`` (bool; default: a bar when stderr is a terminal).
    """
    out = Path(out)
    progress = overrides.pop("progress", None)
    try:
        seed = int(seed)
    except (TypeError, ValueError):
        raise InputError(None, f"--seed {seed!r}: must be an integer") from None
    if seed < 0:
        raise InputError(None, f"--seed {seed}: must be zero or positive")
    p = resolve(preset, textures=textures, **overrides)
    _prepare_out(out)
    plans = [plan_texture(p, name, seed) for name in p.textures]
    total = sum(pl.image_count for pl in plans)
    show = sys.stderr.isatty() if progress is None else bool(progress)
    from tqdm import tqdm

    _tune_allocator()
    try:  # the small matrix products of the noise are fastest on one thread
        from threadpoolctl import threadpool_limits

        limits = threadpool_limits(1)
    except ImportError:
        limits = None
    bar = tqdm(total=total, unit="img", disable=not show, desc="synth", dynamic_ncols=True)
    pool = None
    try:
        if p.jobs > 1:
            import multiprocessing

            pool = ProcessPoolExecutor(max_workers=p.jobs, mp_context=multiprocessing.get_context("spawn"),
                                       initializer=_init_worker, initargs=(os.getpid(),))
        generator = generator_digest()
        progress_file = Progress(out)
        for plan in plans:
            root = out / plan.name
            key = plan_key(plan, generator)
            if progress_file.finished(plan.name, key):
                print(f"synth: {plan.name}: kept, finished by an interrupted run", file=sys.stderr, flush=True)
                bar.update(plan.image_count)
                continue
            root.mkdir(parents=True, exist_ok=True)
            kept = progress_file.start(root, plan, key)
            if kept:
                print(f"synth: {plan.name}: kept {len(kept)} of {plan.image_count} images from an interrupted run",
                      file=sys.stderr, flush=True)
                bar.update(len(kept))
            todo = (job for job in plan.jobs(root) if job[0] not in kept)
            bar.set_description(f"synth {plan.name}")
            w, h = plan.camera.width, plan.camera.height
            if pool is None:
                for chunk in _chunks(todo, 16):
                    bar.update(_render_chunk(plan.name, plan.salt, w, h, chunk))
            else:
                pending: set = set()
                for chunk in _chunks(todo, 16):
                    pending.add(_submit(pool, _render_chunk, plan.name, plan.salt, w, h, chunk))
                    if len(pending) >= 4 * p.jobs:   # bounded: never more than a few chunks queued
                        done, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for f in done:
                            bar.update(f.result())
                for f in pending:
                    bar.update(f.result())
            sync_filesystem(root)  # the images are on the disk before the pose files that list them
            _finish_texture(root, plan, p)
            progress_file.finish(plan.name)
        progress_file.close()
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
        if limits is not None:
            limits.restore_original_limits()
    return out
