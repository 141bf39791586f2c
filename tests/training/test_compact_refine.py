"""The projection's refinement by distillation (groundret/training/compact_refine.py): its
distances and targets against literal loops, that it recovers a ranking the PCA loses, that the
overlap target corrects a ranking the full embedding gets wrong, that it keeps the best
validated step, and that no step is no change."""
from __future__ import annotations

import numpy as np
import pytest

from groundret.models.compact import fit_projection
from groundret.training.compact_refine import RefineConf, distillation_target, full_squared_distances, refine, temperature


def _nuisance_problem(seed: int = 0):
    """16-d embeddings in 2 blocks of 8: the queries vary a lot in dims 0-3, where every reference
    is the same, so those dims shift all of a query's distances alike and the ranking is set by
    dims 4-7 (each query is a reference plus a little noise there). A 4-d PCA of queries and
    references keeps dims 0-3: the ranking is lost."""
    rng = np.random.default_rng(seed)
    refs = np.zeros((60, 16))
    refs[:, 4:8] = rng.normal(size=(60, 4))
    refs[:, 8:] = 0.05 * rng.normal(size=(60, 8))
    owner = rng.integers(0, 60, 200)
    queries = refs[owner] + np.concatenate([10.0 * rng.normal(size=(200, 4)), 0.1 * rng.normal(size=(200, 12))], 1)
    return queries.astype(np.float32), refs.astype(np.float32), owner


def _top_agreement(proj, queries, refs, k=5) -> float:
    full = np.argsort(((queries[:, None] - refs[None]) ** 2).sum(-1), 1)[:, :k]
    pq, pr = proj.apply(queries), proj.apply(refs)
    projected = np.argsort(((pq[:, None] - pr[None]) ** 2).sum(-1), 1)[:, :k]
    return float(np.mean([len(set(a) & set(b)) / k for a, b in zip(full, projected)]))


def test_full_distances_and_temperature_against_literal_loops():
    rng = np.random.default_rng(1)
    q, v1, v2 = rng.normal(size=(5, 6)), rng.normal(size=(7, 6)), rng.normal(size=(7, 6))
    pen = np.array([0.0, 0.3])
    got = full_squared_distances(q, [v1, v2], pen).numpy()
    for i in range(5):
        for j in range(7):
            want = min(sum((q[i, d] - v1[j, d]) ** 2 for d in range(6)) + 0.0,
                       sum((q[i, d] - v2[j, d]) ** 2 for d in range(6)) + 0.3)
            assert got[i, j] == pytest.approx(want, rel=1e-4, abs=1e-4)
    spreads = sorted(sorted(row)[2] - sorted(row)[0] for row in got.tolist())
    # the median of the 5 queries' spreads of their 3 nearest, times the fraction
    assert temperature(full_squared_distances(q, [v1, v2], pen), 3, 0.5) == pytest.approx(0.5 * spreads[2], rel=1e-5)


def test_distillation_target_against_a_literal_loop():
    import math

    import torch

    rng = np.random.default_rng(2)
    full = rng.uniform(0, 4, size=(4, 5))
    overlap = rng.uniform(0, 1, size=(4, 5)) * (rng.uniform(size=(4, 5)) > 0.5)
    overlap[1] = 0.0  # a query that overlaps no reference: the full ranking alone
    tau, w = 0.7, 0.3
    got = distillation_target(torch.tensor(full), tau, torch.tensor(overlap), w).numpy()
    for i in range(4):
        z = sum(math.exp(-full[i, j] / tau) for j in range(5))
        total = sum(overlap[i])
        for j in range(5):
            soft = math.exp(-full[i, j] / tau) / z
            want = soft if total == 0 else (1 - w) * soft + w * overlap[i, j] / total
            assert got[i, j] == pytest.approx(want, rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(got.sum(1), 1.0, rtol=1e-6)
    plain = distillation_target(torch.tensor(full), tau, None, w).numpy()
    np.testing.assert_allclose(plain, torch.softmax(-torch.tensor(full) / tau, 1).numpy())
    from groundret.errors import InputError

    with pytest.raises(InputError, match="--refine-overlap"):
        RefineConf(steps=1, overlap_weight=1.5).check()


def test_the_overlap_target_corrects_what_the_full_ranking_gets_wrong():
    """16-d embeddings in 2 blocks of 8: in dims 0-7 each query is its true reference (``owner``,
    given by the overlaps), in dims 8-15, of larger spread, it is another reference (a decoy), so
    the full ranking puts the decoy first. Distilling the full ranking keeps the decoy; with the
    overlaps as the target the projection learns to lean on its outputs that read dims 0-7."""
    rng = np.random.default_rng(3)
    refs = np.concatenate([rng.normal(size=(60, 8)), 3.0 * rng.normal(size=(60, 8))], 1).astype(np.float32)
    owner = rng.integers(0, 60, 200)
    decoy = (owner + 1 + rng.integers(0, 59, 200)) % 60
    queries = np.concatenate([refs[owner, :8], refs[decoy, 8:]], 1) + 0.05 * rng.normal(size=(200, 16))
    queries = queries.astype(np.float32)
    overlap = np.zeros((len(queries), len(refs)), np.float32)
    overlap[np.arange(len(queries)), owner] = 0.8
    # 12 outputs: the 8 of most variance read dims 8-15, 4 dims 0-7
    pca = fit_projection(np.concatenate([queries, refs]), 12, blocks=2, power=0.0)
    assert sorted(pca.block_of.tolist()) == [0] * 4 + [1] * 8

    def hits(p) -> float:
        pq, pr = p.apply(queries), p.apply(refs)
        return float(np.mean(np.argmin(((pq[:, None] - pr[None]) ** 2).sum(-1), 1) == owner))

    conf = dict(steps=300, lr=3e-2, batch=32, tau_fraction=1.0)
    distilled, _ = refine(pca, queries, [refs], np.zeros(1), 5, RefineConf(**conf, overlap_weight=0.0), None, log=lambda s: None,
                          overlap=overlap)
    supervised, _ = refine(pca, queries, [refs], np.zeros(1), 5, RefineConf(**conf, overlap_weight=1.0), None,
                           log=lambda s: None, overlap=overlap)
    assert hits(pca) < 0.2 and hits(distilled) < 0.2 and hits(supervised) > 0.8, (hits(pca), hits(distilled), hits(supervised))
    # a step that samples 10 of the 60 references still holds the ones the queries overlap
    sampled, _ = refine(pca, queries, [refs], np.zeros(1), 5, RefineConf(**conf, overlap_weight=1.0, max_refs=10, nearest=2),
                        None, log=lambda s: None, overlap=overlap)
    assert hits(sampled) > 0.8, hits(sampled)


def test_refinement_recovers_the_ranking_the_pca_loses():
    queries, refs, _ = _nuisance_problem()
    pca = fit_projection(np.concatenate([queries, refs]), 4, blocks=2, power=0.0)
    assert set(pca.block_of.tolist()) == {0}  # the nuisance dims' block takes every output
    before = _top_agreement(pca, queries, refs)
    refined, info = refine(pca, queries, [refs], np.zeros(1), 5, RefineConf(steps=300, lr=3e-2, batch=32, tau_fraction=1.0), None, log=lambda s: None)
    after = _top_agreement(refined, queries, refs)
    assert before < 0.3 and after > 0.8, (before, after)
    assert info["kept_step"] == 300 and info["tau"] > 0
    # the outputs still read the blocks the PCA gave them, and the mean is the PCA's
    np.testing.assert_array_equal(refined.block_of, pca.block_of)
    np.testing.assert_array_equal(refined.mean, pca.mean)
    assert refined.components.shape == pca.components.shape


def test_the_best_validated_step_is_kept():
    queries, refs, _ = _nuisance_problem()
    pca = fit_projection(np.concatenate([queries, refs]), 4, blocks=2, power=0.0)
    seen = []

    def validate(p):  # a validation that likes the start best: step 0 must be what comes back
        seen.append(p.components.copy())
        return {"R0": 1.0 if len(seen) == 1 else 0.5, "R20": 0.0, "failures": 0}

    refined, info = refine(pca, queries, [refs], np.zeros(1), 5, RefineConf(steps=100, lr=3e-2, validate_every=25), validate,
                           log=lambda s: None)
    assert info["kept_step"] == 0 and [s for s, _ in info["validation"]] == [0, 25, 50, 75, 100]
    np.testing.assert_allclose(refined.components, pca.components)
    assert not np.allclose(seen[-1], pca.components)  # training did move the components

    def later_better(p, state={"n": 0}):
        state["n"] += 1
        return {"R0": min(state["n"], 3) / 3, "R20": 0.0, "failures": 0}  # best from the third check on: a tie goes later

    refined, info = refine(pca, queries, [refs], np.zeros(1), 5, RefineConf(steps=100, lr=3e-2, validate_every=25), later_better,
                           log=lambda s: None)
    assert info["kept_step"] == 100


def test_no_steps_and_empty_input_change_nothing():
    queries, refs, _ = _nuisance_problem()
    pca = fit_projection(np.concatenate([queries, refs]), 4, blocks=2, power=0.0)
    same, info = refine(pca, queries, [refs], np.zeros(1), 5, RefineConf(steps=0))
    assert same is pca and info["kept_step"] == 0
    same, _ = refine(pca, queries[:0], [refs], np.zeros(1), 5, RefineConf(steps=10))
    assert same is pca
    from groundret.errors import InputError

    with pytest.raises(InputError):
        RefineConf(steps=-1).check()


def test_project_refine_on_tiny_keeps_a_validated_step_and_retrieves(run_cli, tiny_data, tmp_path):
    """`groundret project NETVLAD --refine N` end to end: the card of each texture's projection names
    the steps, the kept step and the held-out validations it chose among; the checkpoint retrieves."""
    import json

    import torch

    from tests.training.test_projection import NETVLAD

    out = tmp_path / "r.pt"
    res = run_cli("groundret", "project", NETVLAD, tiny_data, "--dims", "64", "--power", "0", "--refine", "20",
                  "--refine-overlap", "0.25", "--textures", "concrete", "--out", out, timeout=600)
    assert res.code == 0, res.stderr
    assert "refined 20 steps" in res.stderr + res.stdout
    conf = json.loads(torch.load(out, weights_only=True)["projection_config"])
    refined = conf["entries"]["concrete"]["fit"]["refine"]
    assert refined["steps"] == 20 and refined["tau"] > 0 and refined["overlap_weight"] == 0.25
    steps = [s for s, _ in refined["validation"]]
    assert steps == [0, 20] and refined["kept_step"] in steps
    best = max(refined["validation"], key=lambda sv: (sv[1]["R0"], sv[1]["R20"], -sv[1]["failures"], sv[0]))
    assert refined["kept_step"] == best[0]
    res = run_cli("groundret", "retrieve", tiny_data, "--method", "dml", "--model", out, "--k", 3, "--textures", "concrete",
                  "--out", tmp_path / "r.tsv")
    assert res.code == 0, res.stderr


def test_project_refine_bad_input(run_cli, tiny_data, tmp_path):
    from tests.training.test_projection import DENSE, NETVLAD

    out = tmp_path / "x.pt"
    run_cli("groundret", "project", DENSE, tiny_data, "--refine", "5", "--out", out).assert_input_error("--refine", "NetVLAD")
    run_cli("groundret", "project", NETVLAD, tiny_data, "--refine", "-1", "--out", out).assert_input_error("--refine")
    run_cli("groundret", "project", NETVLAD, tiny_data, "--refine", "5", "--refine-overlap", "1.5",
            "--out", out).assert_input_error("--refine-overlap")
    assert not out.exists()
