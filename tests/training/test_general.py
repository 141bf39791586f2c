"""One cnn model for every floor: trained on several floors at once, used on floors it never saw,
adapted to a new floor from its map alone (``groundret train --from-map``)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _new_floor(tiny_data: Path, root: Path, source: str, name: str, keep_training: bool = True) -> Path:
    """A dataset holding one copy of ``source`` under a name no model has seen; without its
    training sequence where ``keep_training`` is False (a floor that has only been mapped)."""
    dst = root / name
    shutil.copytree(tiny_data / source, dst)
    if not keep_training:
        for path in ("train", "train.test", "train.txt"):
            target = dst / path
            shutil.rmtree(target) if target.is_dir() else target.unlink()
        (dst / "splits.json").write_text(json.dumps({"train": [], "test": ["test"]}))
    return root


def _r0(run_cli, data: Path, tsv: Path, out: Path) -> float:
    res = run_cli("groundret", "evaluate", data, tsv, "--out", out)
    assert res.code == 0, res.stderr
    return json.loads((out / "report.json").read_text())["mean"]["recall"]["0"]


@pytest.fixture(scope="module")
def two_floor_model(tiny_data, tmp_path_factory):
    """A model for every floor trained on two tiny floors (carpet, wood) together, and its card."""
    from groundret.models.dense_cnn import dense_conf
    from groundret.training import dense

    out = tmp_path_factory.mktemp("general") / "general.pt"
    dense.main(dense_conf(wide_augment=True, warmup_val_every=60), tiny_data, out, ["carpet", "wood"], threads=2,
               card=out.with_suffix(".json"), max_steps=180)
    return out


def test_a_model_trained_on_two_floors_retrieves_on_a_third_it_never_saw(tiny_data, tmp_path, run_cli, two_floor_model):
    from groundret.models.checkpoint import load_model, read_checkpoint

    card = json.loads(two_floor_model.with_suffix(".json").read_text())
    assert card["trained_on"] == ["carpet", "wood"] and card["config"]["heads"] == ["*"]
    history = read_checkpoint(two_floor_model)["history"]["*"]
    assert history["floors"] == ["carpet", "wood"] and history["steps"] == 180
    # the batches mixed the floors: validation is over both, each floor's own under "floors"
    assert set(history["val"][-1]["floors"]) == {"carpet", "wood"}
    assert load_model(two_floor_model).model.trained_on == ["carpet", "wood"]
    data = _new_floor(tiny_data, tmp_path / "new", "concrete", "hall_b7")
    got = {}
    for method, extra in (("dml", ["--model", two_floor_model]), ("random", ["--seed", "3"])):
        tsv = tmp_path / f"{method}.tsv"
        res = run_cli("groundret", "retrieve", data, "--method", method, "--k", "3", "--out", tsv, *extra)
        assert res.code == 0, res.stderr
        got[method] = _r0(run_cli, data, tsv, tmp_path / f"ev_{method}")
    # measured: 0.90 against random's 0.50 (16 queries, 16 references, k = 3)
    assert got["dml"] > got["random"] + 0.2, got


def test_from_map_raises_recall_on_a_floor_with_no_training_sequence(tiny_data, tmp_path, run_cli, two_floor_model):
    data = _new_floor(tiny_data, tmp_path / "mapped", "concrete", "dock_3", keep_training=False)
    out, card = tmp_path / "adapted.pt", tmp_path / "adapted.json"
    res = run_cli("groundret", "train", data, "--from-map", "--init", two_floor_model, "--steps", "240",
                  "--set", "val_every=80", "--threads", "2", "--out", out, "--card", card)
    assert res.code == 0, res.stderr
    info = json.loads(card.read_text())
    assert info["data"]["from_map"] and info["trained_on"] == ["dock_3"]
    assert info["validation"]["*"]["kept"]["step"] > 0, info["validation"]
    r0 = {}
    for name, model in (("start", two_floor_model), ("adapted", out)):
        tsv = tmp_path / f"{name}.tsv"
        res = run_cli("groundret", "retrieve", data, "--method", "dml", "--model", model, "--k", "3", "--out", tsv)
        assert res.code == 0, res.stderr
        r0[name] = _r0(run_cli, data, tsv, tmp_path / f"ev_{name}")
    # the test sequence: never read by the adaptation (measured 0.90 -> 0.98)
    assert r0["adapted"] > r0["start"], r0
    # the adapted model is this floor's learned local feature too (localize --feature-model)
    res = run_cli("groundret", "localize", data, "--all", "--feature", "learned", "--feature-model", out,
                  "--out", tmp_path / "loc")
    assert res.code == 0, res.stderr
    summary = json.loads((tmp_path / "loc" / "localization.json").read_text())
    assert summary["conf"]["feature"]["model"] == str(out)
    assert summary["mean"]["success_rate"] >= 0.75, summary["mean"]  # measured: 16 of 16


def test_retrieve_with_the_shipped_default_on_an_unknown_floor_name(tiny_data, tmp_path, run_cli):
    data = _new_floor(tiny_data, tmp_path / "site", "wood", "warehouse_9_aisle_4")
    got = {}
    for method in ("dml", "random"):
        tsv = tmp_path / f"{method}.tsv"
        res = run_cli("groundret", "retrieve", data, "--method", method, "--k", "3", "--out", tsv)
        assert res.code == 0, res.stderr
        rows = tsv.read_text().splitlines()
        assert len(rows) == 1 + 3 * 16 and rows[1].startswith("warehouse_9_aisle_4\t")
        got[method] = _r0(run_cli, data, tsv, tmp_path / f"ev_{method}")
    assert got["dml"] > got["random"], got


def test_from_map_refuses_a_map_without_two_overlapping_references(tiny_data, tmp_path, run_cli):
    from groundret.data.pose_files import read_pose_file, write_pose_file

    data = _new_floor(tiny_data, tmp_path / "sparse", "tiles", "corridor", keep_training=False)
    floor = data / "corridor"
    refs = read_pose_file(floor / "database.txt")
    keep = [0, len(refs.paths) - 1]  # opposite corners of the 4 x 4 grid: no overlap
    write_pose_file(floor / "database.txt", [refs.paths[i] for i in keep], np.asarray(refs.poses)[keep])
    out = tmp_path / "m.pt"
    res = run_cli("groundret", "train", data, "--from-map", "--out", out, "--steps", "5")
    res.assert_input_error("database.txt", "at least two references overlap")
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()


def test_a_resumed_shared_run_continues_as_the_uninterrupted_one(tiny_data):
    """``train_floors`` saves its state (weights, Adam, generator, step, kept model); a run
    resumed from a state saved at step 20 ends with the weights of the run that went on."""
    import torch

    from groundret.data.dataset import load_dataset
    from groundret.models.dense_cnn import dense_conf
    from groundret.training.dense_loop import train_floors
    from groundret.training.dense_data import dense_data

    torch.set_num_threads(1)
    conf = dense_conf(clusters=8, warmup_val_every=15, val_fraction=0.3)
    ds = load_dataset(tiny_data, ["carpet", "wood"])
    tds = [dense_data(ds.textures[n], (64, 48), conf.val_fraction) for n in ("carpet", "wood")]
    saved = {}

    def save(progress: dict) -> None:
        saved[progress["step"]] = progress

    whole, hist = train_floors(tds, ["carpet", "wood"], conf, None, lambda m: None, max_steps=40, save=save, save_every_s=0)
    assert 20 in saved and hist["steps"] == 40
    resumed, hist2 = train_floors(tds, ["carpet", "wood"], conf, None, lambda m: None, max_steps=40, progress=saved[20])
    assert hist2["steps"] == 40 and [v["step"] for v in hist2["val"]] == [v["step"] for v in hist["val"]]
    assert hist2["kept"] == hist["kept"]
    for key, value in whole.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[key], value, rtol=1e-5, atol=1e-6, msg=key)


def test_a_view_at_a_references_pose_is_that_reference_and_views_straddle_the_map(tiny_data):
    from groundret.data.dataset import load_dataset
    from groundret.data.images import texture_images
    from groundret.geometry.overlap import overlap_matrix
    from groundret.training.map_views import map_views, render_views

    texture = load_dataset(tiny_data, ["tiles"]).textures["tiles"]
    size = (80, 60)
    store = texture_images(texture, size)
    refs = store.pixels[store.rows(texture.database.paths)]
    poses = np.asarray(texture.database.poses, float)
    scale = texture.image_size[0] / size[0]
    got, covered = render_views(refs, poses, poses[[5]], texture.image_size, scale)
    assert covered[0] == 1.0
    np.testing.assert_array_equal(got[0], refs[5])  # the same pose reads the same pixels (the reference overlaps itself most)
    # a view half a footprint to the right of reference 5 shows reference 5's right half on its left
    # half (read from reference 5 alone: half the view covered); with the whole map, all of it
    shifted = poses[5] @ np.array([[1, 0, texture.image_size[0] / 2], [0, 1, 0], [0, 0, 1.0]])
    got, covered = render_views(refs[[5]], poses[[5]], shifted[None], texture.image_size, scale)
    half = size[0] // 2
    assert covered[0] == pytest.approx(0.5, abs=1.0 / size[0])
    np.testing.assert_allclose(got[0][:, :half - 1].astype(float), refs[5][:, half:-1].astype(float), atol=1.0)
    got, covered = render_views(refs, poses, shifted[None], texture.image_size, scale)
    assert covered[0] == 1.0
    views, vposes = map_views(refs, poses, texture.image_size, scale, 12, np.random.default_rng(0))
    assert views.shape == (12, 60, 80) and vposes.shape == (12, 3, 3)
    ov = overlap_matrix(vposes, poses, texture.image_size).toarray()
    assert (ov > 0).sum(1).min() >= 1 and ((ov > 0).sum(1) >= 2).mean() > 0.5  # most views straddle references


def test_unseen_benchmark_table_is_made_of_its_evaluations(tiny_data, tmp_path, run_cli):
    """``groundret benchmark --unseen`` on two tiny families: every cell of its table is the
    figure of the evaluation report it names."""
    data = tmp_path / "two"
    data.mkdir()
    for name in ("carpet", "wood"):
        shutil.copytree(tiny_data / name, data / name)
    out = tmp_path / "unseen"
    res = run_cli("groundret", "benchmark", data, "--unseen", "--out", out, "--train-minutes", "0.03",
                  "--from-map-minutes", "0.01,0.02", "--per-floor-minutes", "0.01", "--threads", "2")
    assert res.code == 0, res.stderr
    table = json.loads((out / "unseen.json").read_text())
    assert table["columns"] == ["generalized", "unwhitened", "from-map-0.01", "from-map-0.02", "per-floor", "bow", "bow-improved", "random"]
    floors = table["groups"]["data"]["floors"]
    assert set(floors) == {"carpet", "wood"}
    for floor, cells in floors.items():
        for column in table["columns"]:
            report = json.loads((out / "evaluation" / f"data-{floor}-{column}" / "report.json").read_text())
            assert cells[column]["recall"]["0"] == pytest.approx(report["textures"][floor]["recall"]["0"])
            assert cells[column]["failures"] == report["textures"][floor]["failures"]
    # the leave-one-out model of carpet never saw carpet
    card = json.loads((out / "models" / "without-carpet.json").read_text())
    assert card["trained_on"] == ["wood"]
    md = (out / "unseen.md").read_text()
    assert "| generalized |" in md and "| carpet |" in md
    assert (out / "command.txt").read_text().startswith("groundret benchmark ")


def test_from_map_stopped_by_ctrl_c_resumes_where_it_stopped(tiny_data, tmp_path, run_cli, stop_cli_when,
                                                             two_floor_model):
    import signal

    from groundret.models.checkpoint import read_checkpoint

    data = _new_floor(tiny_data, tmp_path / "mapped", "carpet", "lab_2", keep_training=False)
    out = tmp_path / "adapted.pt"
    args = ["train", data, "--from-map", "--init", two_floor_model, "--steps", "30", "--set", "val_every=10",
            "--threads", "2", "--out", out]
    stopped = stop_cli_when("groundret", args, lambda lines: any("step 10 " in ln for ln in lines), signal.SIGINT)
    stopped.assert_interrupted("groundret train", "--resume")
    partial = out.with_name(out.name + ".partial")
    assert partial.exists() and not out.exists()
    res = run_cli("groundret", *args, "--resume")
    assert res.code == 0, res.stderr
    resumed_at = [ln for ln in res.stderr.splitlines() if "resuming at step" in ln]
    assert resumed_at and int(resumed_at[0].split("resuming at step ")[1].split()[0]) >= 10, res.stderr
    history = read_checkpoint(out)["history"]["*"]
    assert history["steps"] == 30 and [v["step"] for v in history["val"]][-3:] == [10, 20, 30]
    assert not partial.exists()


def test_several_folders_name_their_floors_and_init_must_be_a_model_for_every_floor(tiny_data, tmp_path, run_cli):
    from groundret.models.checkpoint import load_model

    other = tmp_path / "site_b"
    other.mkdir()
    shutil.copytree(tiny_data / "wood", other / "wood")
    out = tmp_path / "two.pt"
    res = run_cli("groundret", "train", tiny_data, other, "--textures", "wood", "--steps", "4", "--set", "val_every=2",
                  "--threads", "2", "--out", out)
    assert res.code == 0, res.stderr
    assert load_model(out).model.trained_on == [f"{tiny_data.name}/wood", "site_b/wood"]
    res = run_cli("groundret", "train", tiny_data, "--textures", "nowhere", "--steps", "4", "--out", tmp_path / "x.pt")
    res.assert_input_error("nowhere")
    per_floor = ROOT / "assets" / "models" / "dml_cnn_demo.pt"
    res = run_cli("groundret", "train", tiny_data, "--from-map", "--init", per_floor, "--out", tmp_path / "y.pt")
    res.assert_input_error("dml_cnn_demo.pt", "--init needs a cnn model for every floor")
    assert not (tmp_path / "y.pt").exists()
