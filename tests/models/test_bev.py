"""BEV backbone: parameter count, shapes, channel order, the transposed-conv sizes."""

import pytest
import torch
import torch.nn.functional as F

from mononerd.models.bev import BEVBackbone, height_compression

pytestmark = pytest.mark.usefixtures("one_thread")


def _count(m):
    return sum(p.numel() for p in m.parameters() if p.requires_grad)


def test_parameter_count_kitti():
    assert _count(BEVBackbone(160, 64, gn=True)) == 830_976
    assert _count(BEVBackbone(160, 64, gn=False)) == 830_976  # BN has the same affine params


def test_authors_parameter_names():
    names = set(dict(BEVBackbone(160).named_parameters()))
    assert "rpn3d_conv2.0.0.weight" in names and "rpn3d_conv2.0.1.weight" in names
    for k in range(1, 7):
        assert any(n.startswith(f"rpn3d_conv3.conv{k}.") for n in names)
    convs = [m for m in BEVBackbone(160).modules()
             if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    assert len(convs) == 7 and all(c.bias is None for c in convs)


def test_height_compression_channel_order():
    v = torch.randn(2, 3, 4, 5, 6)
    flat = height_compression(v)
    assert flat.shape == (2, 12, 5, 6)
    for c in range(3):
        for z in range(4):
            torch.testing.assert_close(flat[:, c * 4 + z], v[:, c, z])


@pytest.mark.parametrize("size", [(8, 12), (7, 9), (5, 6), (1, 1), (2, 3), (13, 4)])
def test_any_size(size):
    torch.manual_seed(0)
    m = BEVBackbone(32 * 2, 32, gn=True)
    x = torch.randn(2, 32, 2, *size)
    out = m(x)
    assert out.shape == (2, 32, *size)
    torch.testing.assert_close(m(height_compression(x)), out)


def test_divisible_by_4_matches_output_padding_1():
    """For sizes divisible by 4 the hourglass is the authors' (transposed convs with
    output_padding=1, called without output_size)."""
    torch.manual_seed(0)
    m = BEVBackbone(64, 32, gn=True).eval()
    x = torch.randn(1, 64, 8, 12)
    hg = m.rpn3d_conv3
    y = m.rpn3d_conv2(x)
    pre = F.relu(hg.conv2(hg.conv1(y)))
    post = F.relu(hg.conv5(hg.conv4(hg.conv3(pre))) + pre)
    ref = hg.conv6(post)
    torch.testing.assert_close(m(x), ref)


def test_gradients_flow():
    m = BEVBackbone(16, 32, gn=False)
    x = torch.randn(2, 8, 2, 5, 7, requires_grad=True)
    m(x).square().mean().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert all(p.grad is not None for p in m.parameters())


def test_rejects_wrong_channels():
    with pytest.raises(ValueError, match="C\\*Z = 160"):
        BEVBackbone(160)(torch.randn(1, 32, 4, 8, 8))
