"""Ctrl-C (SIGINT) and ``kill`` (SIGTERM): every command stops cleanly and a rerun resumes.

``terminate_interrupts`` makes SIGTERM raise ``KeyboardInterrupt`` like Ctrl-C, so that both
end a command the same way (``groundret.cli.guarded``: one line, exit status 130).
``deferred`` holds both signals back over a block whose state must stay whole (an
optimisation step): the first one only sets ``pending``, which the block checks at its safe
points (``check``); one never raised there is raised when the block ends, and a second one
interrupts at once.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from dataclasses import dataclass
from typing import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def terminate_interrupts() -> Iterator[None]:
    """Within the block SIGTERM raises KeyboardInterrupt (main thread only; elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclass
class Pending:
    """Whether an interrupt arrived inside a ``deferred`` block."""

    pending: bool = False

    def check(self) -> None:
        """Raise the held-back interrupt, if any."""
        if self.pending:
            raise KeyboardInterrupt


@contextlib.contextmanager
def deferred() -> Iterator[Pending]:
    """Hold SIGINT and SIGTERM back within the block (see the module doc)."""
    state = Pending()
    if threading.current_thread() is not threading.main_thread():
        yield state  # signals are delivered to the main thread only
        return

    def hold(signum: int, frame: object) -> None:
        if state.pending:  # asked twice: stop now
            raise KeyboardInterrupt
        state.pending = True

    previous = {s: signal.signal(s, hold) for s in SIGNALS}
    try:
        yield state
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    state.check()  # a Ctrl-C that arrived after the block's last check is not lost
