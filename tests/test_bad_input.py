"""The catalogue of bad input, end to end through the command line (README: "Bad input").

Every case: exit status 2, one line on stderr naming the file (and line where there is one)
and what is wrong, no traceback, and no output file left behind.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

TEX = "carpet"


def _retrieve(run_cli, data: Path, out: Path, *extra: str):
    method = [] if "--method" in extra else ["--method", "random"]
    return run_cli("groundret", "retrieve", data, *method, "--textures", TEX, "--out", out, *extra)


def _set(path: Path, content: bytes | str) -> None:
    path.write_bytes(content if isinstance(content, bytes) else content.encode())


def _first_ref(data: Path) -> Path:
    rel = (data / TEX / "database.txt").read_text().splitlines()[0]
    return data / TEX / rel


def _first_query(data: Path) -> Path:
    rel = (data / TEX / "test.test").read_text().splitlines()[0]
    return data / TEX / rel


# (id, damage(data) -> None, fragments expected in the one stderr line)
DATA_CASES = [
    ("pose-truncated", lambda d: _set(d / TEX / "database.txt", (d / TEX / "database.txt").read_text().splitlines()[0] + "\n"),
     ["database.txt:1:", "odd number"]),
    ("pose-empty", lambda d: _set(d / TEX / "database.txt", ""), ["database.txt", "empty"]),
    ("pose-non-utf8", lambda d: _set(d / TEX / "database.txt", b"\xff\xfe\x00garbage\n"), ["database.txt:1:", "UTF-8"]),
    ("pose-wrong-count", lambda d: _set(d / TEX / "database.txt", "database/000000.png\n1 0 0 0 1 0 0 0\n"), ["database.txt:2:", "8 numbers"]),
    ("pose-seven-numbers", lambda d: _set(d / TEX / "database.txt", "database/000000.png\n1 0 0 0 1 0 0\n"),
     ["database.txt:2:", "7 numbers", "expected 9"]),
    ("pose-word", lambda d: _set(d / TEX / "database.txt", "database/000000.png\n1 0 x 0 1 0\n"), ["database.txt:2:", "non-number 'x'"]),
    ("pose-degenerate", lambda d: _set(d / TEX / "database.txt", "database/000000.png\n1 2 0 2 4 0 0 0 1\n"),
     ["database.txt:2:", "degenerate"]),
    ("pose-nan", lambda d: _set(d / TEX / "database.txt", "database/000000.png\n1 0 nan 0 1 0 0 0 1\n"), ["database.txt:2:", "non-finite"]),
    ("pose-inf", lambda d: _set(d / TEX / "database.txt", "database/000000.png\n1 0 0 0 1 inf\n"), ["database.txt:2:", "non-finite"]),
    ("pose-duplicate", lambda d: _set(d / TEX / "database.txt", "database/000000.png\n1 0 0 0 1 0\n" * 2), ["database.txt:3:", "twice"]),
    ("pose-escape", lambda d: _set(d / TEX / "database.txt", "../../etc/passwd\n1 0 0 0 1 0\n"), ["database.txt:1:", "leaves the texture folder"]),
    ("pose-absolute", lambda d: _set(d / TEX / "database.txt", "/etc/passwd\n1 0 0 0 1 0\n"), ["database.txt:1:", "is absolute"]),
    ("sequence-pose-missing", lambda d: _set(d / TEX / "test.txt", "\n".join((d / TEX / "test.txt").read_text().splitlines()[:2]) + "\n"),
     ["test.txt", "has no pose"]),
    ("test-list-empty", lambda d: _set(d / TEX / "test.test", ""), ["test.test", "empty"]),
    ("test-list-non-utf8", lambda d: _set(d / TEX / "test.test", b"test/\xff.png\n"), ["test.test:1:", "UTF-8"]),
    ("calibration-broken", lambda d: _set(d / TEX / "calibration.json", "{\"mm_per_px\": "), ["calibration.json:1:", "invalid JSON"]),
    ("calibration-zero", lambda d: _set(d / TEX / "calibration.json", "{\"mm_per_px\": 0}"), ["calibration.json", "positive"]),
    ("splits-unknown", lambda d: _set(d / TEX / "splits.json", "{\"test\": [\"nosuch\"]}"), ["splits.json", "nosuch"]),
    ("image-missing", lambda d: _first_ref(d).unlink(), ["database/000000.png", "missing"]),
    ("image-zero-bytes", lambda d: _set(_first_ref(d), b""), ["database/000000.png", "0 bytes"]),
    ("image-unreadable", lambda d: _set(_first_ref(d), b"GIF89a not an image"), ["database/000000.png", "unreadable"]),
    ("image-other-size", lambda d: cv2.imwrite(str(_first_query(d)), np.zeros((10, 12), np.uint8)), ["test/000000.png: image is 12x10", "160x120", "must share one size"]),
    ("image-16-bit", lambda d: cv2.imwrite(str(_first_ref(d)), np.zeros((120, 160), np.uint16)), ["database/000000.png", "8-bit"]),
]


@pytest.mark.parametrize("case,damage,fragments", DATA_CASES, ids=[c[0] for c in DATA_CASES])
def test_bad_dataset_input(run_cli, tiny_copy, tmp_path, case, damage, fragments):
    damage(tiny_copy)
    out = tmp_path / "out" / "r.tsv"
    _retrieve(run_cli, tiny_copy, out).assert_input_error(*fragments)
    assert not out.exists()
    assert not out.parent.exists() or not any(out.parent.iterdir())  # no temporary file left either


def test_color_images_are_read_as_gray(run_cli, tiny_data, tiny_copy, tmp_path):
    """A reference and a query stored as 3-channel colour images are read as the gray images they
    were made from: the reader gives the same pixels, and a method that reads pixels (BoW)
    retrieves exactly as on the gray original."""
    from groundret.data.dataset import load_gray
    from groundret.formats import read_retrievals

    for path in (_first_ref(tiny_copy), _first_query(tiny_copy)):
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).ndim == 3  # really colour on disk
        assert np.array_equal(load_gray(path), img)
    runs = {}
    for name, data in (("gray", tiny_data), ("colour", tiny_copy)):
        res = _retrieve(run_cli, data, tmp_path / f"{name}.tsv", "--method", "bow")
        assert res.code == 0, res.stderr
        runs[name] = {(t, s, q): (r.references, r.distances.tolist())
                      for (t, s), block in read_retrievals(tmp_path / f"{name}.tsv").blocks.items() for q, r in block.items()}
    assert runs["colour"] == runs["gray"] and runs["gray"]


@pytest.mark.parametrize("args,fragments", [
    (["--k", "0"], ["--k must be a positive integer"]),
    (["--k", "-3"], ["--k must be a positive integer"]),
    (["--sequence", "nosuch"], ["no sequence named 'nosuch'"]),
], ids=["k-zero", "k-negative", "unknown-sequence"])
def test_bad_arguments(run_cli, tiny_data, tmp_path, args, fragments):
    out = tmp_path / "r.tsv"
    _retrieve(run_cli, tiny_data, out, *args).assert_input_error(*fragments)
    assert not out.exists()


def test_unknown_texture(run_cli, tiny_data, tmp_path):
    out = tmp_path / "r.tsv"
    run_cli("groundret", "retrieve", tiny_data, "--method", "random", "--textures", "lino", "--out", out) \
        .assert_input_error("no texture named 'lino'")
    assert not out.exists()


def test_bow_refuses_a_combined_feature_type(run_cli, tiny_data, tmp_path):
    """sift+learned is tried part by part by localize; BoW's one vocabulary has no such thing."""
    out = tmp_path / "r.tsv"
    run_cli("groundret", "retrieve", tiny_data, "--method", "bow", "--bow-feature", "sift+learned", "--textures", TEX,
            "--out", out).assert_input_error("unknown feature type 'sift+learned'", "only localize")
    assert not out.exists() and not list(tmp_path.iterdir())


def test_missing_dataset(run_cli, tmp_path):
    _retrieve(run_cli, tmp_path / "nowhere", tmp_path / "r.tsv").assert_input_error("nowhere", "not found")


def test_k_larger_than_the_map_is_clipped_with_a_warning(run_cli, tiny_data, tmp_path):
    out = tmp_path / "r.tsv"
    result = _retrieve(run_cli, tiny_data, out, "--k", "100000")
    assert result.code == 0 and "larger than the map" in result.stderr
    from groundret.data.dataset import load_dataset
    from groundret.formats import read_retrievals

    dataset = load_dataset(tiny_data)
    blocks = read_retrievals(out).blocks
    assert {t for t, _ in blocks} == {TEX}
    refs = sorted(dataset.textures[TEX].database.paths)
    for block in blocks.values():  # clipped to the whole map: every reference once
        assert block and all(sorted(r.references) == refs for r in block.values())
    assert f"{TEX}: k = 100000 is larger than the map ({len(refs)} references); using k = {len(refs)}" in result.stderr


def test_unwritable_output(run_cli, tiny_data, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    _retrieve(run_cli, tiny_data, blocker / "r.tsv").assert_input_error("file", "cannot create output folder")


# ----------------------------------------------------------------------------- RETRIEVALS.tsv
@pytest.fixture
def good_tsv(run_cli, tiny_data, tmp_path) -> Path:
    out = tmp_path / "good.tsv"
    assert _retrieve(run_cli, tiny_data, out, "--k", "3").code == 0
    return out


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


TSV_CASES = [
    ("empty", lambda p: _set(p, ""), ["empty"]),
    ("bad-header", lambda p: _set(p, "query\trank\n"), [":1:", "bad header"]),
    ("non-utf8", lambda p: _set(p, (_lines(p)[0] + "\n").encode() + b"\xff\n"), [":2:", "UTF-8"]),
    ("wrong-columns", lambda p: _set(p, "\n".join(_lines(p)[:2] + ["carpet\ttest\tx"]) + "\n"), [":3:", "6 tab-separated"]),
    ("nan-distance", lambda p: _set(p, "\n".join(_lines(p)[:1] + [_lines(p)[1].rsplit("\t", 1)[0] + "\tnan"]) + "\n"), [":2:", "not finite"]),
    ("duplicate-rank", lambda p: _set(p, "\n".join(_lines(p)[:2] + [_lines(p)[1]]) + "\n"), [":3:", "duplicate rank"]),
    ("missing-rank", lambda p: _set(p, "\n".join(_lines(p)[:1] + _lines(p)[2:]) + "\n"), [":2:", "missing rank"]),
    ("truncated", lambda p: _set(p, "\n".join(_lines(p)[:1])[: len(_lines(p)[0])] + "\n"), ["no rows"]),
    ("unknown-query", lambda p: _set(p, "\n".join([_lines(p)[0]] + [ln.replace("test/", "test/x") for ln in _lines(p)[1:]]) + "\n"),
     ["query", "not listed"]),
]


@pytest.mark.parametrize("case,damage,fragments", TSV_CASES, ids=[c[0] for c in TSV_CASES])
def test_bad_retrievals_file(run_cli, tiny_data, good_tsv, tmp_path, case, damage, fragments):
    damage(good_tsv)
    out = tmp_path / "report"
    run_cli("groundret", "evaluate", tiny_data, good_tsv, "--out", out).assert_input_error("good.tsv", *fragments)
    assert not (out / "report.json").exists()


def test_corrupt_checkpoint_is_one_line(run_cli, tiny_data, tmp_path):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"PK\x03\x04 this is not a checkpoint")
    out = tmp_path / "r.tsv"
    run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", bad, "--textures", TEX, "--out", out) \
        .assert_input_error("model.pt: not a readable groundret checkpoint")
    assert not out.exists()


def test_missing_checkpoint_is_one_line(run_cli, tiny_data, tmp_path):
    out = tmp_path / "r.tsv"
    run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", tmp_path / "none.pt", "--textures", TEX,
            "--out", out).assert_input_error("none.pt: checkpoint not found")
    assert not out.exists()


def test_corrupt_cache_entry_is_recomputed(tiny_data, tmp_path, monkeypatch):
    from groundret.cache import cached_arrays

    monkeypatch.setenv("GROUNDRET_CACHE", str(tmp_path / "cache"))
    first = cached_arrays("demo", "k1", lambda: {"a": np.arange(3)})
    (path,) = (tmp_path / "cache" / "demo").glob("*.npz")
    path.write_bytes(path.read_bytes()[:20])  # a killed writer cannot do this (atomic), a disk can
    again = cached_arrays("demo", "k1", lambda: {"a": np.arange(3) + 1})
    assert np.array_equal(first["a"], np.arange(3)) and np.array_equal(again["a"], np.arange(3) + 1)
    # An intact file with a foreign key is not trusted either.
    cached_arrays("demo", "k2", lambda: {"a": np.ones(1)})
    (other,) = set((tmp_path / "cache" / "demo").glob("*.npz")) - {path}
    shutil.copy(path, other)
    assert np.array_equal(cached_arrays("demo", "k2", lambda: {"a": np.zeros(1)})["a"], np.zeros(1))


def test_corrupt_or_foreign_cache_entries_through_the_command_line(run_cli, tiny_data, tmp_path):
    """Truncated cache files and files holding another entry are recomputed: the same output, no error."""
    cache = tmp_path / "cache"
    env = {"GROUNDRET_CACHE": str(cache)}
    args = ["retrieve", tiny_data, "--method", "bow", "--textures", TEX, "--k", "3"]
    assert run_cli("groundret", *args, "--out", tmp_path / "a.tsv", env=env).code == 0
    entries = sorted(cache.rglob("*.npz"))
    assert len(entries) >= 2
    first, second = entries[0].read_bytes(), entries[1].read_bytes()
    entries[0].write_bytes(second[: len(second) // 2])  # truncated
    entries[1].write_bytes(first)  # whole, but another entry's
    result = run_cli("groundret", *args, "--out", tmp_path / "b.tsv", env=env)
    assert result.code == 0 and "Traceback" not in result.stderr, result.stderr
    assert (tmp_path / "a.tsv").read_bytes() == (tmp_path / "b.tsv").read_bytes()
    for entry in entries:  # rewritten whole, each under its own key
        with np.load(entry) as data:
            assert str(data["__key__"]) == entry.stem


def test_broken_localization_json_in_the_viewer(run_cli, tiny_data, good_tsv, tmp_path):
    loc = tmp_path / "loc"
    assert run_cli("groundret", "localize", tiny_data, "--retrievals", good_tsv, "--k", "3", "--textures", TEX,
                   "--max-queries", "2", "--out", loc).code == 0
    (loc / "localization.json").write_text('{"textures": ')
    out = tmp_path / "run.rrd"
    run_cli("groundviz", "log", tiny_data, "--retrievals", good_tsv, "--localization", loc, "--out", out) \
        .assert_input_error("localization.json", "invalid JSON")
    assert not out.exists() and not list(tmp_path.glob(".run.rrd*"))


def test_photo_set_and_images_are_one_or_the_other(run_cli, tmp_path):
    """``groundret photos --set`` names scikit-image's photographs; ``--images`` gives others:
    both at once is refused before anything is written."""
    result = run_cli("groundret", "photos", tmp_path / "p", "--set", "ground", "--images", "a=b.png")
    assert result.code == 2 and "not allowed with argument" in result.stderr, result.stderr
    assert not (tmp_path / "p").exists()
