"""Recomputation in the backward (mononerd.models.recompute)."""

from __future__ import annotations

import pytest
import torch
from conftest import make_batch, tiny_config

from mononerd.models import MonoNeRD


def test_recomputed_backbone_is_the_same_function(tiny_data):
    """``model.recompute: [backbone]`` gives the plain model's loss, gradients and
    BatchNorm buffers after a training forward + backward (its blocks run twice)."""
    results = []
    for recompute in ([], ["backbone"]):
        cfg = tiny_config(**{"model.recompute": recompute})
        batch = make_batch(cfg, tiny_data)
        torch.manual_seed(0)
        model = MonoNeRD(cfg).train()
        torch.manual_seed(1)
        loss = model(batch)["loss"]
        loss.backward()
        results.append((loss.detach(), {n: p.grad for n, p in model.named_parameters()},
                        {n: b.clone() for n, b in model.named_buffers()}))
    (l0, g0, b0), (l1, g1, b1) = results
    torch.testing.assert_close(l1, l0, rtol=0, atol=0)
    for n in g0:
        torch.testing.assert_close(g1[n], g0[n], rtol=1e-6, atol=1e-8, msg=n)
    for n in b0:
        torch.testing.assert_close(b1[n], b0[n], rtol=0, atol=0, msg=n)
    with pytest.raises(ValueError, match="model.recompute may list"):
        tiny_config(**{"model.recompute": ["head"]})
