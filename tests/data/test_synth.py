"""The procedural ground-texture generator (``groundret synth``)."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from groundret.data.dataset import load_dataset
from groundret.data.synth.textures import FAMILIES
from groundret.data.synth.presets import PRESETS
from groundret.data.synth.generate import generate, plan_texture
from groundret.data.synth.capture import capture
from groundret.data.synth.presets import resolve
from groundret.data.synth.textures import render_patch, texture_salt
from groundret.data.synth.world import Camera, make_grid, pose_matrix

TINY = PRESETS["tiny"]


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- layout
def test_tiny_writes_all_six_textures_in_spec_layout(tiny_data):
    assert sorted(p.name for p in tiny_data.iterdir()) == sorted(FAMILIES)
    for name in FAMILIES:
        root = tiny_data / name
        for f in ("database.txt", "calibration.json", "splits.json", "train.test", "train.txt", "test.test", "test.txt"):
            assert (root / f).is_file(), f
        assert json.loads((root / "calibration.json").read_text()) == {"mm_per_px": 200 / 160}
        assert json.loads((root / "splits.json").read_text()) == {"train": ["train"], "test": ["test"]}
        lines = (root / "database.txt").read_text().splitlines()
        assert len(lines) == 2 * 16
        assert lines[0] == "database/000000.png" and len(lines[1].split()) == 9
        assert len((root / "test.test").read_text().split()) == 16
        assert len((root / "train.test").read_text().split()) == 30
        assert not list(root.rglob("*.tmp"))
        img = cv2.imread(str(root / "database" / "000003.png"), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint8 and img.shape == (120, 160)


def test_reading_back_gives_the_poses_written(tiny_data):
    ds = load_dataset(tiny_data)
    assert sorted(ds.textures) == sorted(FAMILIES)
    for name, tex in ds.textures.items():
        plan = plan_texture(TINY, name, 0)
        assert tex.image_size == (160, 120)
        assert tex.mm_per_px == pytest.approx(1.25)
        assert list(tex.database.paths) == plan.database_paths
        np.testing.assert_allclose(tex.database.poses, plan.database_poses, rtol=0, atol=1e-9)
        for seq in plan.sequences:
            got = tex.sequences[seq.spec.name]
            assert list(got.paths) == seq.paths
            assert got.is_test == (seq.spec.split == "test")
            np.testing.assert_allclose(got.poses, seq.poses, rtol=0, atol=1e-9)
        # poses are rigid, image pixel scale = map pixel scale
        r = tex.database.poses[:, :2, :2]
        np.testing.assert_allclose(np.einsum("nij,nkj->nik", r, r), np.broadcast_to(np.eye(2), r.shape), atol=1e-12)


def test_same_seed_same_bytes_different_seed_different_bytes(tiny_data, tmp_path):
    again = generate(tmp_path / "again", preset="tiny", textures=["tiles"], seed=0, jobs=2)
    assert _digest(again / "tiles") == _digest(tiny_data / "tiles")
    other = generate(tmp_path / "other", preset="tiny", textures="tiles", seed=1)
    a, b = _digest(other / "tiles"), _digest(tiny_data / "tiles")
    images = [k for k in a if k.endswith(".png")]
    assert len(images) == 62
    assert all(a[k] != b[k] for k in images)
    assert a["database.txt"] != b["database.txt"]


# ----------------------------------------------------------------------------- the world
@pytest.mark.parametrize("family", FAMILIES)
def test_world_is_one_function_of_map_coordinates(family):
    """A block and a sub-block of it, rendered separately, hold the same pixels."""
    salt = texture_salt(0, family)
    big = render_patch(family, salt, -37, 1200, 150, 110, 1.25)
    small = render_patch(family, salt, -37 + 41, 1200 + 23, 60, 50, 1.25)
    np.testing.assert_allclose(small, big[23:73, 41:101], atol=2e-4)
    far = render_patch(family, salt, 10_000_000, -5_000_000, 60, 50, 1.25)
    assert far.std() > 0.01 and not np.allclose(far, small, atol=0.05)


def _shared_correlation(tex, a: int, b: int, pose_b=None) -> tuple[float, float]:
    """Warp reference a into reference b's image with the poses; correlation where both see."""
    w, h = tex.image_size
    pa, pb = tex.database.poses[a], tex.database.poses[b] if pose_b is None else pose_b
    m = np.linalg.inv(pa) @ pb                        # b pixel -> a pixel
    s = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    warp = (np.linalg.inv(s) @ m @ s)[:2]            # pixel-centre convention of cv2
    ia = tex.load_image(tex.database.paths[a]).astype(np.float32)
    ib = tex.load_image(tex.database.paths[b]).astype(np.float32)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    wa = cv2.warpAffine(ia, warp, (w, h), flags=flags)
    valid = cv2.warpAffine(np.ones_like(ia), warp, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
    valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    return float(np.corrcoef(wa[valid], ib[valid])[0, 1]), float(valid.mean())


def test_overlapping_references_show_the_same_ground(tiny_data):
    ds = load_dataset(tiny_data)
    for name, tex in ds.textures.items():
        corr, frac = _shared_correlation(tex, 0, 1)          # row neighbours
        assert frac > 0.2, name
        assert corr > 0.8, (name, corr)
        corr, _ = _shared_correlation(tex, 0, 7)             # next row, driven backwards: 7 is above 0
        assert corr > 0.8, (name, corr)
        # the same check against a wrong pose finds no agreement
        wrong = tex.database.poses[1] @ np.array([[1, 0, 9.0], [0, 1, -7.0], [0, 0, 1]])
        corr, _ = _shared_correlation(tex, 0, 1, pose_b=wrong)
        assert corr < 0.6, (name, corr)


def test_sift_finds_many_keypoints_in_every_family(tiny_data):
    sift = cv2.SIFT_create()
    ds = load_dataset(tiny_data)
    for name, tex in ds.textures.items():
        counts = [len(sift.detect(tex.load_image(p), None)) for p in tex.database.paths[:4]]
        # 160x120 is a quarter of the demo's pixels; the demo resolution has hundreds
        assert min(counts) >= 30, (name, counts)


def test_queries_overlap_the_map(tiny_data):
    from shapely.geometry import Polygon

    ds = load_dataset(tiny_data)
    w, h = 160, 120
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    for name, tex in ds.textures.items():
        refs = [Polygon((p @ corners)[:2].T) for p in tex.database.poses]
        covered = refs[0].union(refs[1])
        for r in refs[2:]:
            covered = covered.union(r)
        for seq in tex.sequences.values():
            best = []
            for pose in seq.poses:
                q = Polygon((pose @ corners)[:2].T)
                assert q.intersection(covered).area / q.area > 0.75, name
                best.append(max(q.intersection(r).area for r in refs) / q.area)
            assert min(best) > 0.2 and np.mean(best) > 0.4, (name, seq.name)
            # consecutive frames are ~60 mm apart (a chord of the path: less in turns)
            c = seq.poses[:, :2, :2] @ np.array([w / 2, h / 2]) + seq.poses[:, :2, 2]
            step = np.hypot(*np.diff(c, axis=0).T) * tex.mm_per_px
            assert 0.7 * 60 < step.min() and step.max() < 60.01 and np.median(step) > 57


def test_query_paths_are_smooth_and_inside_the_map():
    """Demo-sized maps (poses only): headings change smoothly, every frame sees the map."""
    demo = PRESETS["demo"]
    for name in ("carpet", "wood"):
        plan = plan_texture(demo, name, 3)
        cam = plan.camera
        lo = plan.database_poses[:, :2, 2].min(0) - 1
        for seq in plan.sequences:
            theta = np.unwrap(np.arctan2(seq.poses[:, 1, 0], seq.poses[:, 0, 0]))
            assert np.abs(np.diff(theta)).max() < math.radians(35), seq.spec.name
            centres = (seq.poses[:, :2, :2] @ np.array([cam.width / 2, cam.height / 2]) + seq.poses[:, :2, 2]) * cam.mm_per_px
            size = np.array(plan.grid.size_mm)
            assert (centres > 99).all() and (centres < size - 99).all()
            assert len(np.unique(np.round(centres / 50), axis=0)) > 0.8 * len(centres)  # it moves
        assert (lo > -10).all()


# ----------------------------------------------------------------------------- conditions
def test_conditions_change_the_image_deterministically():
    family, salt = "tiles", texture_salt(0, "tiles")
    cam = Camera(160, 120)
    pose = pose_matrix(400.0, 300.0, 0.7, cam)
    shots = {c: capture(family, salt, pose, 160, 120, c, seed=5, travel_in_image=0.3)
             for c in ("normal", "otherday", "night", "occlusion", "blur")}
    for c, img in shots.items():
        assert img.dtype == np.uint8 and img.shape == (120, 160)
        assert np.array_equal(img, capture(family, salt, pose, 160, 120, c, seed=5, travel_in_image=0.3)), c
    normal = shots["normal"].astype(np.float32)
    assert not np.array_equal(shots["normal"], capture(family, salt, pose, 160, 120, "normal", seed=6))  # noise
    for c in ("otherday", "night", "occlusion", "blur"):
        assert np.abs(shots[c].astype(np.float32) - normal).mean() > 2.0, c
    # night: vignetting, corners much darker than the centre
    night = shots["night"].astype(np.float32)
    assert night[:15, :15].mean() < 0.6 * night[50:70, 70:90].mean()
    # blur: less detail along the direction of travel than across it
    def energy(img, angle):
        k = np.array([[-1.0, 1.0]])
        m = cv2.getRotationMatrix2D((80, 60), -math.degrees(angle), 1.0)
        r = cv2.warpAffine(img.astype(np.float32), m, (160, 120))[30:90, 40:120]
        return float(np.abs(cv2.filter2D(r, -1, k)).mean())
    assert energy(shots["blur"], 0.3) < 0.7 * energy(shots["normal"], 0.3)


def test_training_sequences_mix_conditions(tiny_data):
    meta = json.loads((tiny_data / "wood" / "synth.json").read_text())
    conds = meta["sequences"]["train"]["conditions"]
    assert len(conds) == 30 and len(set(conds)) >= 2
    assert meta["sequences"]["test"]["condition"] == "normal"


# ----------------------------------------------------------------------------- presets and scale
def test_preset_sizes():
    cam = Camera(640, 480)
    mg = resolve("microgps")
    counts = {}
    for name in FAMILIES:
        size = mg.size_of(name)
        plan_grid = plan_texture(mg, name, 0).grid
        counts[name] = plan_grid.count
        assert plan_grid.count == pytest.approx(size.references, rel=0.04), name
        assert plan_grid.area_m2 == pytest.approx(size.area_m2, rel=0.06), name
        assert 0.2 <= plan_grid.overlap <= 0.6
    assert min(counts.values()) < 2100 and max(counts.values()) > 3950
    demo = make_grid(2.5, PRESETS["demo"].overlap, Camera(320, 240))
    assert 150 <= demo.count <= 400 and 0.2 <= demo.overlap <= 0.45
    assert sum(s.frames for s in PRESETS["microgps"].sequences if s.name == "test") == 500
    assert cam.mm_per_px == pytest.approx(200 / 640)


def test_warehouse_plans_a_large_map_from_poses_only():
    wh = resolve("warehouse")
    plan = plan_texture(wh, "concrete", 0)
    assert 35_000 <= plan.grid.count <= 45_000
    assert plan.grid.area_m2 == pytest.approx(1000, rel=0.03)
    assert plan.database_poses.nbytes < 4e6
    # the far corner of the map renders like anywhere else
    far = plan.database_poses[-1]
    img = capture("concrete", plan.salt, far, 160, 120, "normal", seed=1)
    assert img.std() > 3


def test_overrides(tmp_path):
    p = resolve("demo", textures="wood,carpet", resolution="200x150", area_m2=0.3, jobs=1)
    assert p.textures == ("wood", "carpet") and p.resolution == (200, 150) and p.jobs == 1
    plan = plan_texture(p, "wood", 0)
    assert plan.grid.area_m2 == pytest.approx(0.3, rel=0.35)
    assert plan.camera.mm_per_px == pytest.approx(1.0)


# ----------------------------------------------------------------------------- command line
def test_cli_bad_arguments_are_one_line_errors(run_cli, tmp_path):
    res = run_cli("groundret", "synth", tmp_path / "x", "--preset", "tiny", "--textures", "carpet,marble")
    res.assert_input_error("marble")
    res = run_cli("groundret", "synth", tmp_path / "x", "--preset", "tiny", "--resolution", "640by480")
    res.assert_input_error("640by480")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    res = run_cli("groundret", "synth", blocker, "--preset", "tiny")
    res.assert_input_error(str(blocker))
    res = run_cli("groundret", "synth", blocker / "sub", "--preset", "tiny")
    res.assert_input_error("sub")
    assert not (tmp_path / "x").exists()


def test_cli_writes_a_texture(run_cli, tmp_path):
    res = run_cli("groundret", "synth", tmp_path / "d", "--preset", "tiny", "--textures", "concrete",
                  "--area-m2", "0.1", "--seed", "3")
    assert res.code == 0, res.stderr
    tex = load_dataset(tmp_path / "d").textures["concrete"]
    assert len(tex.database.paths) >= 4 and set(tex.sequences) == {"train", "test"}


def test_generator_digest_follows_the_generator_source(tmp_path):
    """Benchmark datasets are cached under a key holding this digest: code that draws other
    worlds must not reuse worlds drawn by older code."""
    import shutil

    from groundret.data.synth.generate import generator_digest

    package = Path(generator_digest.__code__.co_filename).parent
    copy = tmp_path / "synth"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert generator_digest(copy) == generator_digest()
    (copy / "textures.py").write_text((copy / "textures.py").read_text() + "\n# changed\n")
    assert generator_digest(copy) != generator_digest()
