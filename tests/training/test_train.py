"""Training: augmentation truth, data order, exact resume, time budget, DDP with two processes."""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dml_world import IMAGE_WH, make_dataset, make_world, pose, render


@pytest.fixture(scope="module")
def world_data(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("dmlworld") / "data")


SMALL = {"input_size": [32, 24], "batch_size": 16, "val_every": 3, "threads": 1}


# ----------------------------------------------------------------------------- augmentation
def test_warped_image_shows_what_the_augmented_pose_sees():
    import torch

    from groundret.training.augment import augmented_pose, warp_images

    world = make_world(3)
    T = pose(200.0, 150.0, 0.4)
    wh = np.array([IMAGE_WH], float)
    img = torch.from_numpy(render(world, T))[None, None] / 255.0
    for flip, angle in [(False, 0.5), (True, 0.0), (True, -0.7), (False, -0.3)]:
        out = warp_images(img, np.array([flip]), np.array([angle]), wh)[0, 0].numpy() * 255.0
        _, t_aug = augmented_pose(T[None], wh, np.array([flip]), np.array([angle]))
        if flip:
            # A flipped pair lives in the mirrored world: render it there.
            shift = np.array([[1.0, 0, world.shape[1]], [0, 1, 0], [0, 0, 1]])  # map x -> -x, then back into the array
            expect = render(world[:, ::-1].copy(), shift @ t_aug[0])
        else:
            expect = render(world, t_aug[0])
        # Compare where the rotated frame still shows the original image (away from the filled corners).
        h, w = out.shape
        yy, xx = np.mgrid[0:h, 0:w]
        inner = (np.hypot(xx + 0.5 - w / 2, yy + 0.5 - h / 2) < h / 2 - 2)
        err = np.abs(out - expect)[inner]
        assert err.mean() < 2.0, (flip, angle, err.mean())
        # And it is not trivially true: the unaugmented image differs.
        if angle != 0:
            assert np.abs(img[0, 0].numpy() * 255 - expect)[inner].mean() > 5 * err.mean()


def _raster_overlap(q_pose, r_pose, wh, flip, aq, ar, n=200):
    """Literal check: sample the augmented query image's pixels, keep those that show real ground,
    and count those whose ground point is seen (as real ground) by the augmented reference."""
    from groundret.training.augment import augmented_pose

    qf, qa = augmented_pose(q_pose[None], wh[None], np.array([flip]), np.array([aq]))
    rf, ra = augmented_pose(r_pose[None], wh[None], np.array([flip]), np.array([ar]))
    u, v = np.meshgrid((np.arange(n) + 0.5) / n * wh[0], (np.arange(n) + 0.5) / n * wh[1])
    pts = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])

    def inside(p):
        return (p[0] >= 0) & (p[0] <= wh[0]) & (p[1] >= 0) & (p[1] <= wh[1])

    world = qa[0] @ pts
    seen_q = inside(np.linalg.inv(qf[0]) @ world)  # a real pixel of the original query
    in_r = np.linalg.inv(ra[0]) @ world
    seen_r = inside(in_r) & inside(np.linalg.inv(rf[0]) @ world)
    return np.sum(seen_q & seen_r) / np.sum(seen_q)


def test_augmented_overlap_against_raster_count():
    from groundret.training.augment import AugmentParams, augmented_overlap

    rng = np.random.default_rng(1)
    wh = np.array([48.0, 36.0])
    for _ in range(12):
        q = pose(100, 100, rng.uniform(-3, 3))
        r = pose(100 + rng.uniform(-25, 25), 100 + rng.uniform(-20, 20), rng.uniform(-3, 3))
        flip = bool(rng.random() < 0.5)
        aq, ar = rng.uniform(-0.8, 0.8, 2)
        got = augmented_overlap(q[None], r[None], wh[None], AugmentParams(np.array([flip]), np.array([aq]), np.array([ar])))[0]
        assert got == pytest.approx(_raster_overlap(q, r, wh, flip, aq, ar), abs=0.015)


def test_unrotated_overlap_equals_spec_overlap_and_negatives_stay_zero():
    from groundret.geometry.overlap import overlap_matrix
    from groundret.training.augment import AugmentParams, augmented_overlap

    wh = np.array([[48.0, 36.0]])
    q, r = pose(100, 100, 0.3), pose(120, 110, -0.5)
    spec = overlap_matrix(q[None], r[None], (48, 36)).toarray()[0, 0]
    for flip in (False, True):
        got = augmented_overlap(q[None], r[None], wh, AugmentParams(np.array([flip]), np.zeros(1), np.zeros(1)))[0]
        assert got == pytest.approx(spec, abs=1e-9)
    far = pose(300, 100, 0.0)
    got = augmented_overlap(q[None], far[None], wh, AugmentParams(np.array([True]), np.array([0.7]), np.array([-0.7])))[0]
    assert got == 0.0


def test_allpairs_batch_overlaps_are_the_directed_overlaps_of_each_pair(world_data):
    from groundret.geometry.overlap import overlap_matrix
    from groundret.training.augment import Augment, AugmentParams, augmented_overlap
    from groundret.training.cnn import resolve_conf
    from groundret.training.pair_table import build_data
    from groundret.training.samplers import AllPairsSampler

    conf = resolve_conf({"input_size": [32, 24]}, world_data)
    _, _, table, _ = build_data(conf, world_data)
    sampler = AllPairsSampler(table, group_size=4)
    rows, params = sampler.draw(0, 5, 12, Augment(rotate_deg=40.0))
    assert len(rows) == 12 and np.array_equal(sampler.draw(0, 5, 12, Augment(rotate_deg=40.0))[0], rows)
    idx = np.array([sampler.row_index[int(r)] for r in rows])
    # Flips are shared by every image of a texture (a mirrored world), rotations are per image.
    for t in np.unique(sampler.tex[idx]):
        assert len(set(params.flip[sampler.tex[idx] == t].tolist())) == 1
    o, mask = sampler.overlaps(rows, params)
    assert np.array_equal(o, o.T) and np.all(np.diag(o) == 1.0)
    n_checked = n_pos = 0
    for i in range(12):
        for j in range(i + 1, 12):
            if sampler.tex[idx[i]] != sampler.tex[idx[j]]:
                assert not mask[i, j]
                continue
            pij = AugmentParams(params.flip[[i]], params.angle_q[[i]], params.angle_q[[j]])
            pji = AugmentParams(params.flip[[i]], params.angle_q[[j]], params.angle_q[[i]])
            a = augmented_overlap(sampler.pose[idx[[i]]], sampler.pose[idx[[j]]], sampler.wh[idx[[i]]], pij)[0]
            b = augmented_overlap(sampler.pose[idx[[j]]], sampler.pose[idx[[i]]], sampler.wh[idx[[j]]], pji)[0]
            assert o[i, j] == pytest.approx((a + b) / 2, abs=1e-9)
            n_checked += 1
            n_pos += o[i, j] >= 0.2
    assert n_checked > 0 and n_pos >= 3  # groups bring overlapping images into the batch
    # Without augmentation the batch overlaps are the SPEC overlaps (symmetric for equal footprints).
    rows, params = sampler.draw(0, 6, 8, Augment(enabled=False))
    o, mask = sampler.overlaps(rows, params)
    idx = np.array([sampler.row_index[int(r)] for r in rows])
    for i in range(8):
        for j in range(8):
            if i != j and mask[i, j]:
                wh = tuple(int(v) for v in sampler.wh[idx[i]])
                spec = overlap_matrix(sampler.pose[idx[[i]]], sampler.pose[idx[[j]]], wh).toarray()[0, 0]
                assert o[i, j] == pytest.approx(spec, abs=1e-9)


# ----------------------------------------------------------------------------- data order
def test_batch_ids_visit_every_pair_once_per_epoch_and_repeat():
    from groundret.training.pair_table import batch_ids

    n, b = 23, 5
    stream = np.concatenate([batch_ids(n, 4, p, b) for p in range(0, 10 * b, b)])
    assert sorted(stream[:n].tolist()) == list(range(n))
    assert sorted(stream[n:2 * n].tolist()) == list(range(n))
    assert not np.array_equal(stream[:n], stream[n:2 * n])  # epochs reshuffle
    assert np.array_equal(batch_ids(n, 4, 17, b), stream[17:22])  # a pure function of the position
    assert not np.array_equal(batch_ids(n, 5, 0, b), stream[:5])


def test_recall_at_k_against_literal_definition():
    from scipy import sparse

    from groundret.metrics import recall_at_k

    rng = np.random.default_rng(0)
    dense = np.where(rng.random((30, 50)) < 0.1, rng.random((30, 50)), 0.0)
    dense[3] = 0  # a query with nothing relevant
    topk = np.stack([rng.permutation(50)[:7] for _ in range(30)])
    rec, fail = recall_at_k(sparse.csr_matrix(dense), topk, (0, 20, 60))
    for x in (0, 20, 60):
        num = den = 0
        for q in range(30):
            rel = {j for j in range(50) if (dense[q, j] > 0 if x == 0 else dense[q, j] >= x / 100)}
            num += len(rel & set(topk[q].tolist()))
            den += min(7, len(rel))
        assert rec[x] == pytest.approx(num / den)
    assert fail == sum(1 for q in range(30) if not any(dense[q, j] > 0 for j in topk[q]))


# ----------------------------------------------------------------------------- runs
def _state(path):
    from groundret.models.checkpoint import read_checkpoint

    return read_checkpoint(path)


@pytest.mark.parametrize("loss", ["allpairs", "pairs"])
def test_resume_reproduces_the_uninterrupted_run(world_data, tmp_path, loss):
    from groundret.training.cnn import main

    full, half = tmp_path / "full.pt", tmp_path / "half.pt"
    main({**SMALL, "steps": 6, "loss": loss}, world_data, full)
    main({**SMALL, "steps": 3, "loss": loss}, world_data, half)
    mid = _state(half)
    assert mid["step"] == 3
    assert mid["config"]["loss"] == loss
    main({**SMALL, "steps": 6}, world_data, half, resume=True)
    a, b = _state(full), _state(half)
    assert a["step"] == b["step"] == 6 and a["position"] == b["position"] == 6 * 16
    for key in a["model"]:
        assert np.array_equal(a["model"][key].numpy(), b["model"][key].numpy()), key
    for pid, st in a["optimizer"]["state"].items():
        for name, value in st.items():
            assert np.array_equal(np.asarray(value), np.asarray(b["optimizer"]["state"][pid][name])), (pid, name)
    # The run really trained: weights moved from the 3-step state.
    last = [st.get("resume_model", st["model"]) for st in (mid, a, b)]  # "model": the best validated weights
    assert any(not np.array_equal(last[0][k].numpy(), last[1][k].numpy()) for k in a["model"])
    assert all(np.array_equal(last[1][k].numpy(), last[2][k].numpy()) for k in a["model"])
    # Losses logged after the resume equal those of the uninterrupted run.
    assert a["history"]["loss"] == b["history"]["loss"]


def test_resume_refuses_a_different_configuration_or_dataset(world_data, tmp_path):
    from groundret.errors import InputError
    from groundret.training.cnn import main

    out = tmp_path / "c.pt"
    main({**SMALL, "steps": 2}, world_data, out)
    with pytest.raises(InputError, match="backbone"):
        main({**SMALL, "steps": 4, "backbone": "resnet18"}, world_data, out, resume=True)
    with pytest.raises(InputError, match="pairs differ"):
        main({**SMALL, "steps": 4}, world_data / "world0", out, resume=True)


def test_cli_train_with_time_budget_then_resume(world_data, tmp_path, capsys):
    from groundret.cli import run_verbs, VERBS
    from groundret.models.checkpoint import load_model

    out = tmp_path / "m.pt"
    args = [str(world_data), "--out", str(out), "--set", "input_size=32x24", "--set", "batch_size=8", "--threads", "1"]
    assert run_verbs("groundret", VERBS, "", ["train", "--backbone", "smallcnn", *args, "--minutes", "0.02"]) == 0
    first = _state(out)["step"]
    assert first >= 1 and out.exists()
    resume = ["train", "--backbone", "smallcnn", *args, "--resume", "--steps", str(first + 2), "--card", str(tmp_path / "m.json")]
    assert run_verbs("groundret", VERBS, "", resume) == 0
    assert _state(out)["step"] == first + 2
    # the card records the command line given to the dispatcher, not this process's (pytest's) argv
    assert json.loads((tmp_path / "m.json").read_text())["command"] == shlex.join(["groundret", *resume])
    loaded = load_model(out)
    assert loaded.input_size == (32, 24)
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind


def test_cli_bad_options_are_one_line_errors(world_data, tmp_path, capsys):
    from groundret.cli import run_verbs, VERBS

    out = tmp_path / "x.pt"
    assert run_verbs("groundret", VERBS, "", ["train", str(world_data), "--out", str(out), "--weights", str(tmp_path / "none.pth"), "--backbone", "resnet18"]) == 2
    err = capsys.readouterr().err
    assert "none.pth" in err and len(err.strip().splitlines()) == 1
    assert run_verbs("groundret", VERBS, "", ["train", str(world_data), "--backbone", "smallcnn", "--out", str(out), "--set", "input_size=3x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--set input_size=3x: size '3x' must look like WIDTHxHEIGHT" in err[0], err
    assert not out.exists()


def test_curve_png_is_written(world_data, tmp_path):
    from groundret.training.cnn import main

    png = tmp_path / "curve.png"
    main({**SMALL, "steps": 20, "val_every": 10, "curve": str(png)}, world_data, tmp_path / "c.pt")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    hist = _state(tmp_path / "c.pt")["history"]
    assert [v["step"] for v in hist["val"]] == [0, 10, 20]  # step 0: the start is a candidate for the kept model
    assert all(0.0 <= v["R0"] <= 1.0 for v in hist["val"])


@pytest.mark.slow
def test_torchrun_two_cpu_processes(world_data, tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    if not torchrun.exists():
        pytest.skip("torchrun not installed beside the interpreter")
    out = tmp_path / "ddp.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "groundret", "train", str(world_data), "--backbone", "smallcnn",
           "--out", str(out), "--steps", "4", "--set", "input_size=32x24", "--set", "batch_size=8", "--set", "val_every=2", "--threads", "1"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _state(out)["step"] == 4
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["ddp.pt"], files  # rank 0 only, no temporary leftovers


def test_sigkill_mid_run_then_resume_gives_the_uninterrupted_weights(world_data, tmp_path, sigkill_cli_when):
    """A training process killed with SIGKILL leaves its last whole checkpoint; --resume from
    it ends with exactly the weights of a run that was never interrupted."""
    from groundret.training.cnn import main

    steps = 60
    full = tmp_path / "full.pt"
    main({**SMALL, "steps": steps, "val_every": 1000, "checkpoint_every": 2}, world_data, full)

    killed = tmp_path / "killed.pt"
    args = ["train", world_data, "--backbone", "smallcnn", "--out", killed, "--set", "input_size=32x24", "--set", "batch_size=16", "--threads", "1",
            "--steps", steps, "--set", "val_every=1000", "--set", "checkpoint_every=2"]
    # Kill once a checkpoint exists and the run is still going.
    sigkill_cli_when(args, lambda: killed.exists() and _state(killed)["step"] >= 4, timeout=120)
    mid = _state(killed)["step"]
    assert 4 <= mid < steps
    main({**SMALL, "steps": steps, "val_every": 1000, "checkpoint_every": 2}, world_data, killed, resume=True)
    a, b = _state(full), _state(killed)
    assert a["step"] == b["step"] == steps
    for key in a["model"]:
        assert np.array_equal(a["model"][key].numpy(), b["model"][key].numpy()), key


def test_ctrl_c_mid_run_then_resume_gives_the_uninterrupted_weights(world_data, tmp_path, stop_cli_when):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) ends a CNN training with
    one line and exit status 130; the checkpoint it leaves is whole (the step in progress
    finishes first) and --resume ends with the weights of a run that was never stopped."""
    import signal

    from groundret.training.cnn import main

    steps = 60
    full = tmp_path / "full.pt"
    main({**SMALL, "steps": steps, "val_every": 1000, "checkpoint_every": 2}, world_data, full)

    stopped = tmp_path / "stopped.pt"
    args = ["train", world_data, "--backbone", "smallcnn", "--out", stopped, "--set", "input_size=32x24", "--set", "batch_size=16",
            "--threads", "1", "--steps", steps, "--set", "val_every=1000", "--set", "checkpoint_every=2"]
    # Stop once a checkpoint exists and the run is still going.
    result = stop_cli_when("groundret", args, lambda lines: stopped.exists() and _state(stopped)["step"] >= 4,
                           sig=signal.SIGINT, timeout=120)
    result.assert_interrupted()
    mid = _state(stopped)["step"]
    assert 4 <= mid < steps
    main({**SMALL, "steps": steps, "val_every": 1000, "checkpoint_every": 2}, world_data, stopped, resume=True)
    a, b = _state(full), _state(stopped)
    assert a["step"] == b["step"] == steps
    assert a["history"]["loss"] == b["history"]["loss"]
    for key in a["model"]:
        assert np.array_equal(a["model"][key].numpy(), b["model"][key].numpy()), key
