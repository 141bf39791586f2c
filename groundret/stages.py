"""Resumable stages: a stage runs unless a record says its outputs came from the same inputs.

A ``Stage`` names its outputs and its inputs (dataset fingerprint, parameters, digests of the
files it reads); the key is ``make_key(stage=key_name, **inputs)``. ``Runner`` keeps one record
per finished stage in ``OUT/stages/<stage>.json``: ``{"stage", "key", "seconds", "inputs"}``. A
stage whose outputs all exist and whose record holds the same key is reused. Otherwise
``OUT/stages/<stage>.started`` (``{"stage", "key", "inputs"}``) is written, then the old record
removed, the stage runs, and its record is written once it has finished (the ``.started`` file
goes last), so a killed stage is never trusted. What a killed stage left behind is still
known to be this runner's (``has_record``, ``recorded_key``): a rerun with the same key may
keep the parts it finished, as ``groundret synth`` keeps its images. A changed input re-runs
exactly the stages it affects. Records are written atomically and durably (``groundret.io``).

Used by ``groundret benchmark`` and ``groundviz demo``. The demo's folders from before this
runner kept every key in one file, ``OUT/stages.json`` (``{stage: key}``); ``legacy`` reads it,
and a stage reused from it gets its own record (the old file goes once it is empty).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from groundret.cache import make_key
from groundret.io import atomic_write_json


@dataclass
class Stage:
    """One step: ``action()`` makes ``outputs`` from ``inputs``.

    ``inputs`` values may be zero-argument callables, evaluated when the stage comes up (the
    digest of a file an earlier stage writes). ``key_name`` is the name hashed into the key
    (default ``name``), so that stages of one family (``retrieve-dml``, ``retrieve-bow``) may
    share one, as the demo's keys always have.
    """

    name: str
    outputs: list[Path]
    inputs: dict[str, Any]
    action: Callable[[], object]
    key_name: str | None = None


@dataclass(frozen=True)
class Messages:
    """Progress lines; fields ``{position}``, ``{name}``, ``{outputs}``, ``{seconds}``."""

    start: str = "{position} {name} ..."
    reused: str = "{position} {name}: up to date, reused"
    done: str = "{position} {name}: {seconds:.1f} s"


@dataclass
class Runner:
    """Runs stages one at a time, reusing those whose record matches (see the module doc)."""

    out: Path
    say: Callable[[str], None]
    messages: Messages = Messages()
    legacy: Path | None = None
    times: dict[str, float] = field(default_factory=dict)
    reused: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.legacy = None if self.legacy is None else Path(self.legacy)
        self._legacy: dict[str, str] = {}
        if self.legacy is not None and self.legacy.exists():
            try:
                self._legacy = {str(k): v for k, v in dict(json.loads(self.legacy.read_text(encoding="utf-8"))).items()}
            except (ValueError, TypeError, OSError):
                self._legacy = {}  # an unreadable record trusts nothing: those stages rerun

    def record_path(self, name: str) -> Path:
        return self.out / "stages" / f"{name}.json"

    def started_path(self, name: str) -> Path:
        return self.out / "stages" / f"{name}.started"

    def _read(self, path: Path) -> dict | None:
        try:
            rec = json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, OSError):
            return None
        return rec if isinstance(rec, dict) else None

    def _record(self, name: str) -> dict | None:
        return self._read(self.record_path(name))

    def has_record(self, name: str) -> bool:
        """Whether some run of this runner started stage ``name`` (what it left is this runner's)."""
        return self.recorded_key(name) is not None

    def recorded_key(self, name: str) -> str | None:
        """The key of the last run of stage ``name``, finished or killed (None: never run here)."""
        for path in (self.started_path(name), self.record_path(name)):
            rec = self._read(path)
            if rec is not None and isinstance(rec.get("key"), str):
                return rec["key"]
        return self._legacy.get(name)

    def key(self, stage: Stage) -> str:
        return make_key(stage=stage.key_name or stage.name, **stage.inputs)

    def run(self, stage: Stage, position: str = "") -> bool:
        """Run ``stage`` unless it is up to date; True if it ran."""
        # Keys may hold callables: digests of files an earlier stage has just written.
        stage.inputs = {n: (v() if callable(v) else v) for n, v in stage.inputs.items()}
        key = self.key(stage)
        words = {"position": position, "name": stage.name, "outputs": ", ".join(str(p) for p in stage.outputs)}
        outputs_exist = all(Path(p).exists() for p in stage.outputs)
        rec = self._record(stage.name)
        if outputs_exist and rec is not None and rec.get("key") == key:
            self.times[stage.name] = float(rec.get("seconds", 0.0))
            self.started_path(stage.name).unlink(missing_ok=True)  # killed just after finishing
        elif outputs_exist and rec is None and self._legacy.get(stage.name) == key:
            self._write(stage, key, 0.0)  # carried over from the legacy file
            self.times[stage.name] = 0.0
        else:
            atomic_write_json(self.started_path(stage.name), {"stage": stage.name, "key": key, "inputs": self._inputs(stage)})
            self.record_path(stage.name).unlink(missing_ok=True)  # after: some record always says the outputs are ours
            self._drop_legacy(stage.name)
            self.say(self.messages.start.format(**words, seconds=0.0))
            t0 = time.perf_counter()
            stage.action()
            seconds = time.perf_counter() - t0
            self._write(stage, key, seconds)
            self.times[stage.name] = seconds
            self.say(self.messages.done.format(**words, seconds=seconds))
            return True
        self.reused.append(stage.name)
        self.say(self.messages.reused.format(**words, seconds=self.times[stage.name]))
        return False

    @staticmethod
    def _inputs(stage: Stage) -> Any:
        return json.loads(json.dumps(stage.inputs, default=str))  # as JSON would hash them (Paths as strings)

    def _write(self, stage: Stage, key: str, seconds: float) -> None:
        atomic_write_json(self.record_path(stage.name), {"stage": stage.name, "key": key, "seconds": seconds,
                                                          "inputs": self._inputs(stage)})
        self.started_path(stage.name).unlink(missing_ok=True)  # last: the finished record is in place
        self._drop_legacy(stage.name)

    def _drop_legacy(self, name: str) -> None:
        if self.legacy is None or self._legacy.pop(name, None) is None:
            return
        if self._legacy:
            atomic_write_json(self.legacy, self._legacy)
        else:
            self.legacy.unlink(missing_ok=True)
