"""``--backbone cnn`` (dense CNN descriptors + NetVLAD head) and best-checkpoint keeping for every family."""
from __future__ import annotations

import numpy as np

from dml_world import IMAGE_WH, make_dataset, make_world, pose, render


# ----------------------------------------------------------------------------- the geometry of the InfoNCE
def test_correspondences_point_at_the_same_ground_in_both_images():
    from groundret.training.dense_data import correspondences

    world = make_world(5)
    tq, tr = pose(200.0, 150.0, 0.6), pose(212.0, 141.0, -0.4)
    img_q, img_r = render(world, tq), render(world, tr)
    h, w = (IMAGE_WH[1] + 3) // 4, (IMAGE_WH[0] + 3) // 4
    idx, pts = correspondences(tq, tr, (h, w), 1.0, None, IMAGE_WH)
    assert len(idx) > 20
    # grid point (i, j) is input pixel centre (4 j + 0.5, 4 i + 0.5): pixel index (4 i, 4 j)
    iq, jq = np.divmod(idx, w)
    vq = img_q[4 * iq, 4 * jq]
    ur, vr = pts[:, 0] * 4, pts[:, 1] * 4  # reference pixel index coordinates (column, row)
    import cv2

    vr_img = cv2.remap(img_r, ur.astype(np.float32)[None], vr.astype(np.float32)[None], cv2.INTER_LINEAR)[0]
    assert np.abs(vq - vr_img).mean() < 2.0
    # Not trivially true: the same grid points of the reference show other ground.
    assert np.abs(vq - img_r[4 * iq, 4 * jq]).mean() > 5 * np.abs(vq - vr_img).mean()


def test_correspondences_drop_the_filled_corners_of_a_rotated_query():
    from groundret.training.augment import augmented_pose
    from groundret.training.dense_data import correspondences

    tq = pose(200.0, 150.0, 0.0)
    wh = np.array([IMAGE_WH], float)
    _, rotated = augmented_pose(tq[None], wh, np.array([False]), np.array([0.6]))
    frame = np.linalg.solve(tq, rotated[0])
    grid = ((IMAGE_WH[1] + 3) // 4, (IMAGE_WH[0] + 3) // 4)
    all_idx, _ = correspondences(rotated[0], tq, grid, 1.0, None, IMAGE_WH)
    kept, _ = correspondences(rotated[0], tq, grid, 1.0, frame, IMAGE_WH)
    assert 0 < len(kept) < grid[0] * grid[1] and set(kept) <= set(all_idx)


def test_dense_infonce_is_low_for_matching_and_chance_for_unrelated_descriptors():
    import math

    import torch
    import torch.nn.functional as F

    from groundret.training.losses import dense_infonce

    torch.manual_seed(0)
    a = F.normalize(torch.randn(64, 16), dim=1)
    assert float(dense_infonce(a, a, 0.05)) < 0.01
    b = F.normalize(torch.randn(64, 16), dim=1)
    assert abs(float(dense_infonce(a, b, 10.0)) - math.log(64)) < 0.05


# ----------------------------------------------------------------------------- the kept checkpoint
def test_best_keeper_keeps_the_best_validated_state_and_ties_go_later():
    import torch

    from groundret.training.best import BestKeeper

    keeper = BestKeeper()
    recalls = [(0.4, 0.5, 3), (0.6, 0.5, 2), (0.5, 0.9, 0), (0.6, 0.4, 1), (float("nan"), 1.0, 0), (0.6, 0.5, 2)]
    for step, (r0, r20, fail) in enumerate(recalls):
        w = torch.full((2,), float(step))
        keeper.offer(step, {"R0": r0, "R20": r20, "failures": fail}, {"w": w})
        w += 100.0  # the trainer goes on changing its weights: the kept copy must not follow
    assert keeper.step == 5 and torch.equal(keeper.state["w"], torch.full((2,), 5.0))
    assert keeper.summary() == {"step": 5, "R0": 0.6, "R20": 0.5, "failures": 2}
    again = BestKeeper.from_dict(keeper.to_dict())
    assert again.step == 5 and torch.equal(again.state["w"], keeper.state["w"])


def test_cnn_family_keeps_the_weights_of_its_best_validated_step(tmp_path):
    """An image-CNN run validated at every step keeps the weights of the best step: the same
    weights as a run stopped at that step (training is deterministic)."""
    from groundret.models.checkpoint import read_checkpoint
    from groundret.training.best import better_or_equal
    from groundret.training.cnn import main

    data = make_dataset(tmp_path / "data")
    small = {"input_size": [32, 24], "batch_size": 16, "val_every": 1, "threads": 1, "lr": 3e-3}
    main({**small, "steps": 8}, data, tmp_path / "long.pt")
    raw = read_checkpoint(tmp_path / "long.pt")
    val = raw["history"]["val"]
    assert [v["step"] for v in val] == list(range(9))  # step 0 included
    best = val[0]
    for v in val[1:]:
        best = v if better_or_equal(v, best) else best
    assert raw["history"]["kept"]["step"] == best["step"] and raw["history"]["kept"]["R0"] == best["R0"]
    # never worse than the start on validation
    assert better_or_equal(raw["history"]["kept"], val[0])
    main({**small, "steps": max(best["step"], 1)}, data, tmp_path / "short.pt")
    short = read_checkpoint(tmp_path / "short.pt")
    weights = short.get("resume_model", short["model"]) if best["step"] > 0 else None
    if weights is None:  # step 0 won: the kept weights are the initial ones, which moved in training
        assert any(not np.array_equal(raw["model"][k].numpy(), raw["resume_model"][k].numpy()) for k in raw["model"])
        return
    for key in raw["model"]:
        assert np.array_equal(raw["model"][key].numpy(), weights[key].numpy()), key


# ----------------------------------------------------------------------------- the cnn family learns
def test_cnn_training_on_tiny_lowers_the_loss_and_raises_held_out_recall(tiny_data, tmp_path, run_cli):
    """Trained on two tiny textures with the defaults (the InfoNCE alone, no joint phase), the
    cnn family beats its own untrained start on their test sequences (never seen in training
    or validation), keeps its best validated step, and retrieval reads its checkpoint.

    Training on 2 CPU threads is not bit-reproducible from process to process, and a tiny
    texture has 16 test queries: so the recall is pooled over two textures, and 30 % of the
    training sequence validates. 400 steps: with the joint phase of the default before (200
    of them joint) the validation rose on both textures in 6 of 6 runs at 400 steps, in 1
    of 5 at 200."""
    import json

    from groundret.data.dataset import load_dataset
    from groundret.data.images import texture_images
    from groundret.geometry.overlap import overlap_matrix
    from groundret.models.checkpoint import load_model, read_checkpoint
    from groundret.models.dense_cnn import dense_conf
    from groundret.training import dense, dense_head
    from groundret.training.best import better_or_equal
    from groundret.training.dense_data import dense_data
    from groundret.training.netvlad import _recall0

    out, card = tmp_path / "cnn.pt", tmp_path / "cnn.json"
    size, names = (64, 48), ["coarse_asphalt", "wood"]
    conf = dense_conf(steps=400, warmup_val_every=100, references=8, val_fraction=0.3)
    assert conf.warmup == 1.0
    dense.main(conf, tiny_data, out, names, threads=2, card=card, size=size, per_floor=True)
    cards = json.loads(card.read_text())["validation"]
    model, history = load_model(out).model, read_checkpoint(out)["history"]
    recall = {"untrained": [], "trained": []}
    # validation rose and a trained step was kept: over the two textures (a texture's held-out tail
    # is 9 queries here; on one machine wood's stayed below its start, 0.689 -> 0.667, and kept step 0)
    assert np.mean([cards[n]["kept"]["R0"] for n in names]) > np.mean([cards[n]["start"]["R0"] for n in names]), cards
    assert any(cards[n]["kept"]["step"] > 0 for n in names), cards
    for name in names:
        hist = cards[name]
        assert hist["kept"]["R0"] >= hist["start"]["R0"]  # never ends below its start
        assert hist["warmup_steps"] == history[name]["warmup_steps"] == hist["steps"] == 400  # the InfoNCE all the way
        # validated at the start, every 100 steps (the head fitted to that step first) and at the end;
        # the kept step is the best of those validations
        vals = history[name]["val"]
        assert [v["step"] for v in vals] == [0, 100, 200, 300, 400]
        best = vals[0]
        for v in vals[1:]:
            best = v if better_or_equal(v, best) else best
        assert hist["kept"]["step"] == best["step"] and hist["kept"]["R0"] == best["R0"]
        # the loss went down: the InfoNCE of the last third of the steps below the first third's
        losses = np.array([l[3] for l in history[name]["loss"]])
        third = len(losses) // 3
        assert np.nanmean(losses[-third:]) < np.nanmean(losses[:third]), losses
        texture = load_dataset(tiny_data, [name]).textures[name]
        td = dense_data(texture, size, conf.val_fraction)
        store = texture_images(texture, size)
        seq = texture.sequences[texture.test_sequences[0]]
        truth = overlap_matrix(np.asarray(seq.poses), texture.database.poses, texture.image_size)
        for kind, net in (("untrained", dense.initial_model(td, conf, np.random.default_rng([conf.seed, 23]))),
                          ("trained", model.for_texture(name))):
            recall[kind].append(_recall0(dense_head.embed(net, store.pixels[store.rows(seq.paths)]),
                                         dense_head.embed(net, store.pixels[store.rows(texture.database.paths)]), truth, 5)["R0"])
    # held out twice over (the test sequences: neither trained on nor used to pick the kept step);
    # measured: 0.594 -> 0.769 in three runs with the C4 trunk (0.606 -> 0.69-0.76 with the radial one; 2 x 16 queries,
    # k = 5; concrete, not used here, did not gain on its 16 with the radial trunk)
    assert np.mean(recall["trained"]) > np.mean(recall["untrained"]) + 0.03, recall
    raw = json.loads(json.dumps(load_model(out).config))
    assert raw["backbone"] == "cnn" and raw["input_size"] == list(size)
    res = run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", out, "--textures", "wood",
                  "--k", "3", "--out", tmp_path / "r.tsv")
    assert res.code == 0, res.stderr
    assert len((tmp_path / "r.tsv").read_text().splitlines()) == 1 + 3 * len(seq.paths) * len(texture.test_sequences)
    bad = run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", out, "--textures", "carpet",
                  "--out", tmp_path / "w.tsv")
    bad.assert_input_error("cnn.pt", "no network for texture 'carpet'")


def test_cnn_warmup_share_hands_over_to_the_joint_phase(tiny_data, tmp_path):
    """``--warmup 0.5`` (the default before): half the steps on the InfoNCE alone (validated
    every ``warmup_val_every`` steps), then both losses (validated every ``val_every``)."""
    from groundret.models.checkpoint import read_checkpoint
    from groundret.models.dense_cnn import dense_conf
    from groundret.training import dense

    conf = dense_conf(steps=40, warmup=0.5, val_every=10, warmup_val_every=15, references=8, val_fraction=0.3)
    out = dense.main(conf, tiny_data, tmp_path / "cnn.pt", ["wood"], threads=2, size=(64, 48), per_floor=True)
    history = read_checkpoint(out)["history"]["wood"]
    assert history["warmup_steps"] == 20 and history["steps"] == 40
    assert [v["step"] for v in history["val"]] == [0, 15, 20, 30, 40]
    overlap_terms = np.array([[step, ov] for step, _, ov, _ in history["loss"]])
    assert np.isnan(overlap_terms[overlap_terms[:, 0] <= 20, 1]).all()     # the warm-up: the InfoNCE alone
    assert np.isfinite(overlap_terms[overlap_terms[:, 0] > 20, 1]).all()   # then the overlap loss too


def test_every_milestone_is_handed_out_even_one_the_start_ran_past(tiny_data, tmp_path):
    """A milestone earlier than the start's validation takes (a short budget on a loaded machine)
    is still handed out, once, as is one the run ends before; none is handed out twice."""
    from groundret.models.dense_cnn import dense_conf
    from groundret.training import dense

    marks: list[float] = []
    conf = dense_conf(steps=3, warmup=0.0, val_every=10, references=8, val_fraction=0.3)
    dense.main(conf, tiny_data, tmp_path / "cnn.pt", ["wood"], threads=2, size=(64, 48),
               milestones=(1e-6, 2e-6, 3600.0), at_milestone=lambda mark, net: marks.append(mark))
    assert marks == [1e-6, 2e-6, 3600.0]


def test_head_fit_hands_validation_the_fitted_models_reference_embeddings(tiny_data, monkeypatch):
    """``fit_head`` returns the references' embeddings under the head it fitted (the validation
    after it uses them instead of embedding the map again), also when it reads only a few
    evenly spaced references and training images (``FIT_REFERENCES``, ``FIT_QUERIES``: big maps)."""
    from groundret.data.dataset import load_dataset
    from groundret.models.dense_cnn import dense_conf
    from groundret.training import dense_head as dense
    from groundret.training.dense_data import dense_data

    assert dense._evenly(5, 8).tolist() == [0, 1, 2, 3, 4] and dense._evenly(9, 3).tolist() == [0, 4, 8]
    assert dense._evenly(0, 3).tolist() == []
    texture = load_dataset(tiny_data, ["wood"]).textures["wood"]
    conf = dense_conf(clusters=8)
    td = dense_data(texture, (64, 48), 0.3)
    for refs, queries in ((dense.FIT_REFERENCES, dense.FIT_QUERIES), (3, 4)):
        monkeypatch.setattr(dense, "FIT_REFERENCES", refs)
        monkeypatch.setattr(dense, "FIT_QUERIES", queries)
        net = dense.initial_model(td, conf, np.random.default_rng(0))
        got = dense.fit_head(net, td, conf, np.random.default_rng(1))
        want = dense.embed(net, td.pixels[td.ref_rows])
        assert got.shape == want.shape == (len(td.ref_rows), 8 * conf.dim)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        assert dense.validate(net, td, 5, got) == dense.validate(net, td, 5)


def test_local_standardisation_undoes_a_smooth_gain_and_an_offset():
    """``--local-norm``: the input minus its local mean over its local deviation. A brightness
    offset changes nothing; an LED-spot gain falling to a quarter at the corners (a night frame,
    its texture still above the deviation floor) leaves the result close to the evenly lit one,
    where the whole-image standardisation is far from it; a half turn turns the result."""
    import torch

    from groundret.models.dense_cnn import local_standardize

    rng = np.random.default_rng(0)
    h, w = 96, 128
    tex = torch.from_numpy(rng.random((1, 1, h, w)).astype(np.float32))
    tex = torch.nn.functional.avg_pool2d(tex, 3, 1, 1)                         # grains, not white noise
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    spot = torch.exp(-((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (2 * (0.3 * w) ** 2))
    night = tex * (0.25 + 0.75 * spot)
    sigma = 0.1 * w
    base = local_standardize(tex, sigma)
    assert torch.allclose(local_standardize(tex + 0.2, sigma), base, atol=1e-4)

    def corr(a, b):
        a, b = a.flatten() - a.mean(), b.flatten() - b.mean()
        return float((a @ b) / (a.norm() * b.norm()))

    def whole(x):
        return (x - x.mean()) / x.std()

    assert corr(local_standardize(night, sigma), base) > 0.9   # measured 0.945
    assert corr(whole(night), whole(tex)) < 0.7                # measured 0.596
    assert torch.allclose(local_standardize(torch.rot90(tex, 2, (2, 3)), sigma), torch.rot90(base, 2, (2, 3)), atol=1e-5)


def test_a_checkpoint_from_before_local_norm_c4_and_attention_loads_as_it_was_trained():
    """Checkpoints written before ``local_norm``, ``c4``, ``attention`` and ``regions`` existed
    have no such fields: they load with 0 (the whole image's standardisation), radial kernels,
    unweighted aggregation and whole-image retrieval, as they were trained and evaluated, not
    with today's defaults, and embed exactly as a model built so; a checkpoint that has the
    fields keeps their values."""
    import torch

    from groundret.models.dense_cnn import DenseConf, DenseModel, DenseNetVlad, dense_conf

    assert DenseConf().local_norm > 0 and DenseConf().c4 and DenseConf().attention > 0 and DenseConf().regions > 1
    small = {"width": 4, "dim": 8, "clusters": 4}
    torch.manual_seed(0)
    old_conf = dense_conf(local_norm=0.0, c4=False, attention=0.0, regions=0, **small)
    old = DenseNetVlad(old_conf)
    model = DenseModel({"wood": old}, old_conf, (32, 24))
    config = model.config()
    for field in ("local_norm", "c4", "attention", "regions"):
        del config["dense"][field]
    loaded = DenseModel.from_state(config, model.state_dict())
    assert loaded.conf.local_norm == 0.0 and not loaded.conf.c4 and loaded.conf.attention == 0.0 and loaded.conf.regions == 0
    assert loaded.conf == old_conf
    x = torch.rand(2, 1, 24, 32) * torch.linspace(0.2, 1.0, 32)  # a gain ramp: the two norms differ on it
    with torch.no_grad():
        assert torch.equal(loaded.for_texture("wood")(x), old.eval()(x))
    new = DenseModel({"wood": DenseNetVlad(dense_conf(**small))}, dense_conf(**small), (32, 24))
    again = DenseModel.from_state(new.config(), new.state_dict()).conf
    assert again.local_norm == DenseConf().local_norm and again.c4 and again.attention == DenseConf().attention
    assert again.regions == DenseConf().regions


def test_attention_weighs_each_descriptor_by_its_trunk_response_as_defined():
    """The embedding with ``attention`` p equals a literal NetVLAD over the trunk's descriptors
    where each one's assignments are scaled by (|raw| / mean |raw|)^p; p = 0 is the head with
    every weight 1."""
    import torch
    import torch.nn.functional as F

    from groundret.models.dense_cnn import DenseNetVlad, dense_conf

    torch.manual_seed(3)
    net = DenseNetVlad(dense_conf(width=8, dim=8, clusters=4, attention=2.0)).eval()
    x = torch.rand(2, 1, 24, 32)
    with torch.no_grad():
        raw = net.trunk(x).flatten(2).transpose(1, 2)                       # (B, N, D)
        head = net.head
        expect = []
        for b in range(2):
            length = raw[b].norm(dim=1)
            weight = (length / length.mean()) ** 2
            desc = F.normalize(F.normalize(raw[b], dim=1) @ head.projection, dim=1)
            alpha = float(head.log_alpha.exp())
            blocks = []
            for c in head.centroids:
                logits = torch.stack([-alpha * ((desc - cc) ** 2).sum(1) for cc in head.centroids], 1)
                a = torch.softmax(logits, 1)[:, len(blocks)] * weight
                blocks.append(F.normalize((a[:, None] * (desc - c)).sum(0), dim=0))
            v = torch.cat(blocks)
            v = torch.sign(v) * torch.sqrt(v.abs() + 1e-12)
            expect.append(F.normalize(v, dim=0) * head.log_scale.exp())
        assert torch.allclose(net(x), torch.stack(expect), atol=1e-5)
        d, w = net.dense_and_weight(x)
        assert w.shape == (2, 6, 8) and float(w.std()) > 0.1  # the weights do differ from place to place
        net.attention = 0.0
        assert net.dense_and_weight(x)[1] is None
        assert torch.allclose(net(x), net.aggregate(d, torch.ones_like(w)), atol=1e-6)
