"""The shared blocks of mononerd.models.layers."""

import torch
from torch import nn

from mononerd.models.layers import (
    NORMALIZER_CLAMP,
    conv_norm,
    deconv_norm,
    init_weights,
    world_mean,
    world_size,
    world_sum,
)


def test_conv_norm_blocks_keep_the_authors_keys_and_sizes():
    block = conv_norm(4, 8, 3, stride=2, gn=True, groups=4)
    assert list(block.state_dict()) == ["0.weight", "1.weight", "1.bias"]
    assert isinstance(block[1], nn.GroupNorm) and block[1].num_groups == 4
    assert block[0].bias is None and block[0].padding == (1, 1)
    assert block(torch.randn(1, 4, 10, 12)).shape == (1, 8, 5, 6)
    dil = conv_norm(4, 4, 3, dilation=2)                       # BatchNorm, size kept
    assert isinstance(dil[1], nn.BatchNorm2d) and dil[0].padding == (2, 2)
    assert dil(torch.randn(1, 4, 7, 9)).shape == (1, 4, 7, 9)
    assert conv_norm(4, 6, 1)(torch.randn(1, 4, 5, 5)).shape == (1, 6, 5, 5)
    up = deconv_norm(4, 2, gn=False)
    assert list(up.state_dict())[:2] == ["0.weight", "1.weight"]
    assert up(torch.randn(1, 4, 5, 6)).shape == (1, 2, 10, 12)


def test_init_weights_and_single_process_reductions():
    torch.manual_seed(0)
    m = nn.Sequential(conv_norm(3, 64, 3, gn=True), nn.Linear(8, 8))
    init_weights(m, channels=8)
    assert torch.equal(m[0][1].weight, torch.ones(64)) and torch.equal(m[1].bias, torch.zeros(8))
    std = float(m[0][0].weight.detach().std())
    assert abs(std - (2.0 / (9 * 64)) ** 0.5) < 0.1 * std
    x = torch.tensor(3.0, requires_grad=True)
    assert world_size() == 1 and world_sum(x) is x          # no process group: unchanged
    mean = world_mean(x)
    assert float(mean) == 3.0 and not mean.requires_grad
    assert NORMALIZER_CLAMP == 10.0
