"""The overlap loss against a hand computation and a literal loop."""
from __future__ import annotations

import math

import numpy as np
import pytest


def test_overlap_loss_hand_computed():
    import torch

    from groundret.losses import overlap_loss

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

    from groundret.losses import overlap_loss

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

    from groundret.losses import overlap_loss

    assert float(overlap_loss(torch.zeros(0, 4), torch.zeros(0, 4), torch.zeros(0))) == 0.0
    with pytest.raises(ValueError):
        overlap_loss(torch.zeros(3, 4), torch.zeros(3, 5), torch.zeros(3))
    with pytest.raises(ValueError):
        overlap_loss(torch.zeros(3, 4), torch.zeros(3, 4), torch.zeros(2))
