"""``--set NAME=VALUE`` on the command line: one setting of a stage's conf over its preset.

A stage's conf is its defaults, then a named preset, then ``--set`` entries, in that order (as
hloc merges named confs over defaults). ``merge_settings`` parses the entries by the type of
each setting's default and refuses a name the conf does not have.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Callable, Sequence

from groundret.errors import InputError

TRUE = ("true", "1", "yes", "on")
FALSE = ("false", "0", "no", "off")


def parse_value(text: str, default: Any, kind: str = "") -> Any:
    """``text`` parsed as the type of ``default`` (``kind`` "int" or "float" where the default is
    None; "none" or "" give None there). Raises ValueError."""
    low = text.strip().lower()
    if isinstance(default, bool):
        if low in TRUE:
            return True
        if low in FALSE:
            return False
        raise ValueError("expected true or false")
    if isinstance(default, tuple):
        return () if low in ("", "none") else tuple(float(v) for v in text.split(","))
    if isinstance(default, float):
        return float(text)
    if isinstance(default, int):
        return int(text)
    if isinstance(default, str):
        return text.strip()
    if low in ("", "none"):
        return None
    return float(text) if kind == "float" else int(text) if kind == "int" else text.strip()


def merge_settings(base: dict[str, Any], preset: dict[str, Any], entries: list[str], owner: str,
                   parsers: dict[str, Callable[[str], Any]] | None = None,
                   kinds: dict[str, str] | None = None) -> tuple[dict[str, Any], set[str]]:
    """``base`` updated by ``preset``, then by ``entries`` (``"NAME=VALUE"`` strings).

    Args:
        base: every setting with its default (the names ``entries`` may use).
        owner: what the settings belong to, for messages ("--backbone cnn").
        parsers: per setting, a function of the text that replaces ``parse_value``.
        kinds: per setting whose default is None, "int" or "float".
    Returns:
        (the settings, the names ``entries`` set). A malformed entry, an unknown name or a value
        that does not parse is an InputError naming it.
    """
    out = {**base, **preset}
    named: set[str] = set()
    for entry in entries:
        name, sep, text = entry.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name:
            raise InputError(None, f"--set {entry!r}: expected NAME=VALUE")
        if name not in base:
            raise InputError(None, f"--set {name}: not a setting of {owner} (its settings: {', '.join(sorted(base))})")
        try:
            parse = (parsers or {}).get(name)
            out[name] = parse(text) if parse else parse_value(text, base[name], (kinds or {}).get(name, ""))
        except (ValueError, InputError) as exc:
            raise InputError(None, f"--set {name}={text}: {exc}") from None
        named.add(name)
    return out, named


def named_paths(text: str, usage: str, allowed: Sequence[str] | None = None) -> dict[str, Path]:
    """argparse type of a comma-separated list of ``NAME=FILE`` entries -> {NAME: Path(FILE)};
    ``usage`` is the form the error message asks for, ``allowed`` the names taken (None: any)."""
    out: dict[str, Path] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        name, _, path = (s.strip() for s in part.partition("="))
        if not name or not path or (allowed is not None and name not in allowed):
            raise argparse.ArgumentTypeError(f"expected {usage}, got {part!r}")
        out[name] = Path(path)
    return out


def print_settings(values: dict[str, Any]) -> None:
    """``NAME=VALUE`` lines, sorted by name (``--show-settings``)."""
    for name in sorted(values):
        print(f"{name}={values[name]}")
