"""The Micro-GPS layout reader, on hand-made folders: formats it must read, input it must refuse."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from groundret.data.dataset import load_dataset, load_texture
from groundret.data.pose_files import read_pose_file, write_pose_file
from groundret.errors import InputError

W, H = 64, 48


def _image(seed: int, color: bool = False, size=(W, H), dtype=np.uint8) -> np.ndarray:
    rng = np.random.default_rng(seed)
    top = 255 if dtype == np.uint8 else 65535
    shape = (size[1], size[0], 3) if color else (size[1], size[0])
    return rng.integers(0, top, shape).astype(dtype)


def make_texture(root: Path, name: str = "cs4_hallway_long_packed", n_ref: int = 4, n_query: int = 3,
                 suffix: str = ".png", six_numbers: bool = False, calibration: bool = True) -> Path:
    """A texture folder as the Micro-GPS release lays it out."""
    tex = root / name
    (tex / "database").mkdir(parents=True)
    (tex / "test00").mkdir()
    lines = []
    for i in range(n_ref):
        rel = f"database/frame{i:06d}{suffix}"
        cv2.imwrite(str(tex / rel), _image(i))
        a = np.cos(0.1 * i), -np.sin(0.1 * i), 30.0 * i, np.sin(0.1 * i), np.cos(0.1 * i), 5.0 * i
        nums = list(a) if six_numbers else list(a) + [0, 0, 1]
        lines += [rel, " ".join(f"{v:.17g}" for v in nums)]
    (tex / "database.txt").write_text("\n".join(lines) + "\n")
    queries = []
    for i in range(n_query):
        rel = f"test00/{i:04d}{suffix}"
        cv2.imwrite(str(tex / rel), _image(100 + i))
        queries.append(rel)
    (tex / "test00.test").write_text("\n".join(queries) + "\n")
    write_pose_file(tex / "test00.txt", queries, np.stack([np.eye(3)] * n_query))
    if calibration:
        (tex / "calibration.json").write_text(json.dumps({"mm_per_px": 0.155}))
    return tex


def test_reads_micro_gps_layout(tmp_path):
    make_texture(tmp_path)
    make_texture(tmp_path, "fields_wood_recapture_long_packed", six_numbers=True, suffix=".pgm")
    ds = load_dataset(tmp_path)
    assert sorted(ds.textures) == ["cs4_hallway_long_packed", "fields_wood_recapture_long_packed"]
    tex = ds["cs4_hallway_long_packed"]
    assert tex.image_size == (W, H) and tex.mm_per_px == 0.155
    assert tex.database.paths[1] == "database/frame000001.png"
    assert tex.database.poses.shape == (4, 3, 3)
    np.testing.assert_allclose(tex.database.poses[2, 0, 2], 60.0)
    wood = ds["fields_wood_recapture_long_packed"]
    np.testing.assert_allclose(wood.database.poses[:, 2], [[0, 0, 1]] * 4)  # 6-number lines
    np.testing.assert_allclose(wood.database.poses, tex.database.poses, atol=1e-12)
    assert tex.test_sequences == ["test00"] and tex.sequences["test00"].has_poses
    image = tex.load_image(tex.sequences["test00"].paths[0])
    assert image.dtype == np.uint8 and image.shape == (H, W)


def test_a_single_texture_folder_is_a_dataset(tmp_path):
    tex = make_texture(tmp_path)
    assert list(load_dataset(tex).textures) == [tex.name]


def _luma(bgr: np.ndarray) -> np.ndarray:
    """The ITU-R BT.601 luma of (H, W, 3) BGR, a literal weighted sum."""
    b, g, r = (bgr[..., i].astype(np.float64) for i in range(3))
    return 0.299 * r + 0.587 * g + 0.114 * b


@pytest.mark.parametrize("suffix,alpha", [(".png", False), (".png", True), (".pgm", False), (".jpg", False), (".tif", False)])
def test_image_formats_and_color(tmp_path, suffix, alpha):
    """A color image (BGR, or BGRA with a random alpha) is read as its luma, not as one of its
    channels nor their plain mean; the gray formats as they are."""
    tex = make_texture(tmp_path, suffix=suffix)
    color = _image(0, color=True)
    if alpha:
        color = np.dstack([color, np.random.default_rng(1).integers(0, 256, color.shape[:2]).astype(np.uint8)])
    path = tex / f"database/frame000000{suffix}"
    cv2.imwrite(str(path), color)
    got = load_texture(tex).load_image(f"database/frame000000{suffix}")
    assert got.ndim == 2 and got.dtype == np.uint8
    stored = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # what the file holds (a lossy or gray format's own values)
    if stored.ndim == 2:
        assert np.array_equal(got, stored)
        return
    want = _luma(stored[..., :3])
    assert np.abs(got - want).max() <= 1.0  # rounding
    if suffix == ".jpg":
        return  # its chroma is subsampled: the channels are too alike to tell apart
    for c in range(3):
        assert np.abs(got - stored[..., c].astype(np.float64)).mean() > 20, c
    assert np.abs(got - stored[..., :3].mean(-1)).mean() > 5


def test_pose_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(50, 3, 3))
    paths = [f"database/{i}.png" for i in range(50)]
    write_pose_file(tmp_path / "p.txt", paths, poses)
    back = read_pose_file(tmp_path / "p.txt")
    assert back.paths == tuple(paths)
    assert np.array_equal(back.poses, poses)


def test_missing_calibration_warns_and_defaults(tmp_path, capsys):
    make_texture(tmp_path, calibration=False)
    tex = load_dataset(tmp_path)["cs4_hallway_long_packed"]
    assert tex.mm_per_px == 1.0 and not tex.calibrated
    assert "calibration.json" in capsys.readouterr().err


def test_splits_json_overrides_name_rule(tmp_path):
    tex = make_texture(tmp_path)
    (tex / "splits.json").write_text(json.dumps({"train": ["test00"], "test": []}))
    t = load_texture(tex)
    assert t.train_sequences == ["test00"] and t.test_sequences == []


def _corrupt(tex: Path, file: str, text: str) -> None:
    (tex / file).write_text(text)


BAD_POSE_FILES = [
    ("database/frame000000.png\n1 2 3 4 5 6 7\n", "2", "7 numbers"),
    ("database/frame000000.png\n1 0 0 0 1 nan 0 0 1\n", "2", "non-finite"),
    ("database/frame000000.png\n1 0 0 0 1 inf\n", "2", "non-finite"),
    ("database/frame000000.png\n1 0 x 0 1 0 0 0 1\n", "2", "non-number"),
    ("database/frame000000.png\n1 0 0 0 1 0 0 0 1\ndatabase/frame000001.png\n", "3", "odd number"),
    ("", None, "empty"),
    ("\n\n", None, "empty"),
    ("database/frame000000.png\n1 0 0 0 1 0 0 0 1\ndatabase/frame000000.png\n1 0 0 0 1 0 0 0 1\n", "3", "listed twice"),
    ("../../etc/passwd\n1 0 0 0 1 0 0 0 1\n", "1", "leaves the texture folder"),
    ("/etc/passwd\n1 0 0 0 1 0 0 0 1\n", "1", "absolute"),
    ("database/frame000000.png\n0 0 0 0 0 0 0 0 1\n", "2", "degenerate"),
    ("1 0 0 0 1 0 0 0 1\ndatabase/frame000000.png\n", "1", "expected an image path"),
]


@pytest.mark.parametrize("text,line,fragment", BAD_POSE_FILES)
def test_bad_pose_files_name_file_and_line(tmp_path, text, line, fragment):
    tex = make_texture(tmp_path)
    _corrupt(tex, "database.txt", text)
    with pytest.raises(InputError) as err:
        load_texture(tex)
    message = str(err.value)
    assert "database.txt" in message and fragment in message
    if line:
        assert f"database.txt:{line}:" in message
    assert "\n" not in message


def test_non_utf8_pose_file(tmp_path):
    tex = make_texture(tmp_path)
    (tex / "database.txt").write_bytes(b"database/frame000000.png\n1 0 0 0 1 0 0 0 1\n\xff\xfe\n")
    with pytest.raises(InputError, match=r"database.txt:3: not UTF-8"):
        load_texture(tex)


@pytest.mark.parametrize("damage,fragment", [
    (lambda tex: (tex / "database/frame000002.png").unlink(), "missing"),
    (lambda tex: (tex / "database/frame000002.png").write_bytes(b""), "0 bytes"),
    (lambda tex: (tex / "database/frame000002.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really"), "unreadable"),
    (lambda tex: cv2.imwrite(str(tex / "database/frame000002.png"), _image(2, size=(W + 1, H))), "must share one size"),
    (lambda tex: cv2.imwrite(str(tex / "test00/0001.png"), _image(2, size=(W, H + 2))), "must share one size"),
    (lambda tex: cv2.imwrite(str(tex / "database/frame000002.png"), _image(2, dtype=np.uint16)), "8-bit"),
])
def test_bad_images_name_the_image(tmp_path, damage, fragment):
    tex = make_texture(tmp_path)
    damage(tex)
    with pytest.raises(InputError) as err:
        load_texture(tex)
    msg = str(err.value)
    assert fragment in msg and "\n" not in msg
    # the file named first is the damaged image, not its folder or the first image
    assert err.value.path.endswith("test00/0001.png" if "test00" in err.value.path else "database/frame000002.png"), msg


def test_bad_test_list_and_sequence_poses(tmp_path):
    tex = make_texture(tmp_path)
    _corrupt(tex, "test00.test", "test00/0000.png\ntest00/nope.png\n")
    with pytest.raises(InputError, match="nope.png"):
        load_texture(tex)
    tex2 = make_texture(tmp_path / "b")
    write_pose_file(tex2 / "test00.txt", ["test00/0000.png"], np.eye(3)[None])
    with pytest.raises(InputError, match=r"test00.txt: has no pose for 'test00/0001.png'"):
        load_texture(tex2)


@pytest.mark.parametrize("file,text,fragment", [
    ("calibration.json", "{\"mm_per_px\": -1}", "positive"),
    ("calibration.json", "{\"mm_per_px\": NaN}", "positive"),
    ("calibration.json", "[1, 2]", "JSON object"),
    ("calibration.json", "{not json", "invalid JSON"),
    ("splits.json", "{\"train\": [\"nosuch\"]}", "nosuch"),
    ("splits.json", "{\"train\": [\"test00\"], \"test\": [\"test00\"]}", "both"),
    ("splits.json", "{\"test\": \"test00\"}", "list"),
])
def test_bad_json_files(tmp_path, file, text, fragment):
    tex = make_texture(tmp_path)
    _corrupt(tex, file, text)
    with pytest.raises(InputError) as err:
        load_texture(tex)
    assert file in str(err.value) and fragment in str(err.value)


def test_dataset_level_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_dataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no texture folders"):
        load_dataset(tmp_path / "empty")
    make_texture(tmp_path / "ds")
    with pytest.raises(InputError, match="no texture named 'carpet'"):
        load_dataset(tmp_path / "ds", ["carpet"])


def test_fingerprint_changes_with_an_image(tmp_path):
    tex = make_texture(tmp_path)
    before = load_texture(tex).fingerprint()
    assert load_texture(tex).fingerprint() == before
    cv2.imwrite(str(tex / "database/frame000001.png"), _image(99))
    assert load_texture(tex).fingerprint() != before


def test_images_load_lazily(tmp_path, monkeypatch):
    tex = make_texture(tmp_path, n_ref=30)
    calls = []
    monkeypatch.setattr(cv2, "imdecode", lambda *a, **k: calls.append(1))
    load_texture(tex)
    assert calls == []  # reading a texture decodes no pixels


# ----------------------------------------------------------------------------- properties
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from groundret.data.pose_files import parse_pose_numbers  # noqa: E402

_numbers = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=200, deadline=None)
@given(st.lists(_numbers, min_size=9, max_size=9))
def test_property_nine_numbers_round_trip(values):
    text = " ".join(repr(v) for v in values)
    m = np.asarray(values).reshape(3, 3)
    with np.errstate(all="ignore"):
        det = np.linalg.det(m[:2, :2])
    if abs(det) < 1e-12 or not np.isfinite(det):
        with pytest.raises(InputError, match="degenerate"):
            parse_pose_numbers(text, "p.txt", 7)
    else:
        assert np.array_equal(parse_pose_numbers(text, "p.txt", 7), m)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=60))
def test_property_any_text_parses_or_is_one_line_error(text):
    try:
        m = parse_pose_numbers(text, "p.txt", 3)
    except InputError as exc:
        assert str(exc).startswith("p.txt:3: ") and "\n" not in str(exc)
    else:
        assert m.shape == (3, 3) and np.all(np.isfinite(m))


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=200))
def test_property_any_bytes_as_pose_file(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("p") / "database.txt"
    path.write_bytes(data)
    try:
        listed = read_pose_file(path)
    except InputError as exc:
        assert str(exc).startswith(str(path)) and "\n" not in str(exc)
    else:
        assert listed.poses.shape == (len(listed.paths), 3, 3)
