"""The C4 group convolutions of the cnn family's trunk: equivariance to quarter turns, checked
against the definition (turn the input, compare with the turned output), and what they see
that radially symmetric kernels cannot."""
import pytest

torch = pytest.importorskip("torch")

from groundret.models.c4_conv import c4_layers, invariant_magnitudes  # noqa: E402
from groundret.models.dense_cnn import DenseNetVlad, dense_conf  # noqa: E402


def turned(x, quarters=1):
    return torch.rot90(x, quarters, dims=(2, 3))


def shifted(features, by=1):
    """C4 features (B, C * 4, H, W) with the orientation axis rolled by ``by``."""
    b, c4, h, w = features.shape
    return features.view(b, c4 // 4, 4, h, w).roll(by, dims=2).view(b, c4, h, w)


def test_lift_and_group_convolutions_turn_with_the_input_and_shift_the_orientations():
    lift, group, _ = c4_layers()
    torch.manual_seed(0)
    a, b = lift(1, 3, 5, 1, 2), group(3, 2, 3, 1, 2, dilation=2)
    x = torch.randn(2, 1, 19, 19)

    def net(v):
        return b(torch.relu(a(v)))

    y = net(x)
    for quarters in (1, 2, 3):
        assert torch.allclose(net(turned(x, quarters)), shifted(turned(y, quarters), quarters), atol=1e-5)
    # the other direction of the shift is not what the layers do: the check can fail
    assert not torch.allclose(net(turned(x)), shifted(turned(y), -1), atol=1e-2)


def test_invariant_magnitudes_ignore_a_cyclic_shift_of_the_orientations_only():
    torch.manual_seed(1)
    f = torch.randn(2, 12, 5, 7)
    m = invariant_magnitudes(f)
    assert m.shape == (2, 9, 5, 7)
    for by in (1, 2, 3):
        assert torch.allclose(invariant_magnitudes(shifted(f, by)), m, atol=1e-6)
    swapped = f.view(2, 3, 4, 5, 7)[:, :, [0, 2, 1, 3]].reshape(2, 12, 5, 7)  # not a rotation of the axis
    assert not torch.allclose(invariant_magnitudes(swapped), m, atol=1e-3)


def test_c4_trunk_descriptors_turn_with_the_image_exactly_on_a_symmetric_grid():
    """33 x 33 input: both stride-2 layers sample a grid that a quarter turn maps onto itself."""
    torch.manual_seed(2)
    net = DenseNetVlad(dense_conf(c4=True, width=16, dim=8, clusters=4)).eval()
    x = torch.rand(1, 1, 33, 33)
    with torch.no_grad():
        d = net.dense(x)
        assert d.shape == (1, 8, 9, 9)
        for quarters in (1, 2, 3):
            assert torch.allclose(net.dense(turned(x, quarters)), turned(d, quarters), atol=1e-5)
            assert torch.allclose(net(turned(x, quarters)), net(x), atol=1e-5)


def test_c4_trunk_tells_a_pattern_from_its_mirror_image_where_radial_kernels_cannot():
    """Radially symmetric kernels are mirror symmetric too, so the radial trunk gives a mirrored
    image the mirrored descriptors; the C4 trunk sees directions and tells them apart."""
    torch.manual_seed(3)
    x = torch.rand(1, 1, 33, 33)
    mirrored = torch.flip(x, dims=(3,))
    for c4, differs in ((False, False), (True, True)):
        net = DenseNetVlad(dense_conf(c4=c4, width=16, dim=8, clusters=4)).eval()
        with torch.no_grad():
            gap = (net.dense(mirrored) - torch.flip(net.dense(x), dims=(3,))).abs().max().item()
        assert (gap > 1e-2) is differs, (c4, gap)
