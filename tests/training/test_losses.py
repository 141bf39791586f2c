"""The overlap loss against a hand computation and a literal loop."""
from __future__ import annotations

import math

import numpy as np
import pytest


def test_overlap_loss_hand_computed():
    import torch

    from groundret.training.losses import overlap_loss

    eq = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    er = torch.tensor([[3.0, 4.0], [1.0, 1.0], [0.6, 0.8]])
    o = torch.tensor([0.5, 1.0, 0.0])
    # d = 5, 0, 1 ; targets 1 - o = 0.5, 0, 1 ; losses 4.5^2, 0, 0
    per = overlap_loss(eq, er, o, reduction="none")
    assert per.tolist() == pytest.approx([20.25, 0.0, 0.0], abs=1e-5)
    assert float(overlap_loss(eq, er, o)) == pytest.approx(20.25 / 3, rel=1e-6)
    assert float(overlap_loss(eq, er, o, reduction="sum")) == pytest.approx(20.25, rel=1e-6)


def test_overlap_loss_matches_literal_loop_and_gradients_are_finite():
    import torch

    from groundret.training.losses import overlap_loss

    rng = np.random.default_rng(0)
    eq = torch.tensor(rng.normal(size=(17, 5)), dtype=torch.float64, requires_grad=True)
    er = torch.tensor(rng.normal(size=(17, 5)), dtype=torch.float64)
    er[3] = eq[3].detach()  # identical embeddings: d = 0 must not give NaN gradients
    o = torch.tensor(rng.random(17))
    loss = overlap_loss(eq, er, o)
    e, f = eq.detach(), er.detach()
    literal = 0.0
    for i in range(17):
        d = math.sqrt(sum((float(e[i, j]) - float(f[i, j])) ** 2 for j in range(5)))
        literal += (d - (1 - float(o[i]))) ** 2
    # DISTANCE_EPS moves d = 0 to 1e-6: well inside this tolerance.
    assert float(loss.detach()) == pytest.approx(literal / 17, rel=1e-6)
    loss.backward()
    assert torch.isfinite(eq.grad).all()


def test_overlap_loss_shapes_and_empty_batch():
    import torch

    from groundret.training.losses import overlap_loss

    assert float(overlap_loss(torch.zeros(0, 4), torch.zeros(0, 4), torch.zeros(0))) == 0.0
    with pytest.raises(ValueError):
        overlap_loss(torch.zeros(3, 4), torch.zeros(3, 5), torch.zeros(3))
    with pytest.raises(ValueError):
        overlap_loss(torch.zeros(3, 4), torch.zeros(3, 4), torch.zeros(2))


def _literal_allpairs(e, o, mask, positive_min=0.2):
    """Slow reference: loop over i < j, balance the o >= positive_min group and the rest."""
    b = len(e)
    pos, rest = [], []
    for i in range(b):
        for j in range(i + 1, b):
            if not mask[i][j]:
                continue
            d = math.sqrt(sum((e[i][k] - e[j][k]) ** 2 for k in range(len(e[i]))))
            (pos if o[i][j] >= positive_min else rest).append((d - (1 - o[i][j])) ** 2)
    groups = [g for g in (pos, rest) if g]
    return sum(sum(g) / len(g) for g in groups) / len(groups) if groups else 0.0


def test_allpairs_loss_matches_literal_loop():
    import torch

    from groundret.training.losses import allpairs_overlap_loss

    rng = np.random.default_rng(3)
    b = 9
    e = rng.normal(size=(b, 4))
    o = np.where(rng.random((b, b)) < 0.5, 0.0, rng.random((b, b)))
    o = np.triu(o, 1) + np.triu(o, 1).T
    mask = rng.random((b, b)) < 0.8
    mask = np.triu(mask, 1) | np.triu(mask, 1).T
    emb = torch.tensor(e, requires_grad=True)
    loss = allpairs_overlap_loss(emb, torch.tensor(o), torch.tensor(mask))
    assert float(loss.detach()) == pytest.approx(_literal_allpairs(e.tolist(), o.tolist(), mask.tolist()), rel=1e-9)
    # Unbalanced check: positives weigh as much in total as the (more numerous) rest.
    assert float(allpairs_overlap_loss(emb, torch.tensor(o)).detach()) == pytest.approx(
        _literal_allpairs(e.tolist(), o.tolist(), np.ones((b, b), bool).tolist()), rel=1e-9)
    loss.backward()
    assert torch.isfinite(emb.grad).all()  # the diagonal (d = 0) is never differentiated into NaN


def test_allpairs_loss_one_group_and_empty():
    import torch

    from groundret.training.losses import allpairs_overlap_loss

    e = torch.tensor([[0.0, 0.0], [3.0, 4.0], [0.0, 1.0]])
    o = torch.zeros(3, 3)
    # Only zero-overlap pairs (0,1), (0,2), (1,2): d = 5, 1, sqrt(18); target 1.
    expect = ((5 - 1) ** 2 + 0.0 + (math.sqrt(18) - 1) ** 2) / 3
    assert float(allpairs_overlap_loss(e, o)) == pytest.approx(expect, rel=1e-6)
    assert float(allpairs_overlap_loss(e, o, torch.zeros(3, 3, dtype=torch.bool))) == 0.0
    with pytest.raises(ValueError):
        allpairs_overlap_loss(e, torch.zeros(2, 2))


def test_cross_overlap_loss_matches_literal_loop():
    import torch

    from groundret.training.losses import cross_overlap_loss

    rng = np.random.default_rng(3)
    eq = rng.normal(size=(4, 6))
    er = rng.normal(size=(5, 6))
    o = np.where(rng.random((4, 5)) < 0.4, rng.random((4, 5)), 0.0)
    num = den = 0.0
    for i in range(4):
        for j in range(5):
            w = 3.0 if o[i, j] > 0 else 1.0
            d = math.sqrt(sum((eq[i, t] - er[j, t]) ** 2 for t in range(6)))
            num += w * (d - (1 - o[i, j])) ** 2
            den += w
    got = cross_overlap_loss(torch.tensor(eq), torch.tensor(er), torch.tensor(o), positive_weight=3.0)
    assert float(got) == pytest.approx(num / den, rel=1e-9)
    eq_t = torch.tensor(eq, requires_grad=True)
    cross_overlap_loss(eq_t, torch.tensor(eq), torch.ones(4, 4)).backward()  # d = 0 on the diagonal
    assert torch.isfinite(eq_t.grad).all()


def test_cross_overlap_loss_shapes_and_empty():
    import torch

    from groundret.training.losses import cross_overlap_loss

    assert float(cross_overlap_loss(torch.zeros(0, 3), torch.zeros(2, 3), torch.zeros(0, 2))) == 0.0
    with pytest.raises(ValueError):
        cross_overlap_loss(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2, 2))
    with pytest.raises(ValueError):
        cross_overlap_loss(torch.zeros(2, 3), torch.zeros(3, 3), torch.zeros(3, 2))
