"""The README is user documentation: short, free of machine paths and commit hashes, and every
file it links or names under the repository exists."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MAX_LINES = 400
LINK = re.compile(r"\]\(([^)#\s]+)")
# a path in backticks that starts at one of the repository's own folders or files
NAMED = re.compile(r"`((?:assets|benchmarks|groundret|groundviz|tests)/[\w./-]+|SPEC\.md|Makefile|pyproject\.toml)`")
COMMIT = re.compile(r"\b(?=[a-f]*\d)[0-9a-f]{7,40}\b(?![\w.-])")  # a commit hash, short or full (a word has no digit)


def _readme() -> str:
    return (ROOT / "README.md").read_text()


def missing_files(text: str, root: Path) -> list[str]:
    """The relative links and backticked repository paths of ``text`` that name no file under ``root``."""
    names = {m for m in LINK.findall(text) if "://" not in m} | set(NAMED.findall(text))
    return sorted(n for n in names if not (root / n).exists())


def test_readme_is_short_and_names_no_machine_path_or_commit():
    text = _readme()
    assert len(text.splitlines()) <= MAX_LINES
    assert "/tmp/" not in text and "/work/" not in text and "/root/" not in text
    assert COMMIT.findall(text.replace("0x", "")) == []


def test_every_file_the_readme_links_or_names_exists():
    assert missing_files(_readme(), ROOT) == []


def test_missing_files_finds_a_broken_link_and_a_named_path(tmp_path):
    (tmp_path / "assets").mkdir()
    (tmp_path / "assets" / "a.png").write_bytes(b"")
    text = "![a](assets/a.png) ![b](assets/b.png) [web](https://example.org/x) `groundret/gone.py` `assets/a.png`"
    assert missing_files(text, tmp_path) == ["assets/b.png", "groundret/gone.py"]


def test_commit_pattern_finds_a_hash_and_not_a_word_or_a_file_name():
    assert COMMIT.findall("fixed in 9f2383f, see deadbeef.png and a defaced wall") == ["9f2383f"]
