"""The SDF and RGB fields (mononerd.models.fields)."""

from __future__ import annotations

import torch


def test_lean_softplus_equals_softplus():
    from mononerd.models.fields import LeanSoftplus

    x = torch.cat([torch.linspace(-3, 3, 301), torch.tensor([-50.0, 0.0, 0.19, 0.21, 40.0])])
    x = x.double().requires_grad_(True)
    ref = torch.nn.Softplus(beta=100)(x)
    out = LeanSoftplus(100)(x)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    g = torch.randn_like(ref)
    (ga,) = torch.autograd.grad(out, x, g)
    (gb,) = torch.autograd.grad(ref, x, g)
    torch.testing.assert_close(ga, gb, rtol=1e-7, atol=1e-300)
    assert torch.autograd.gradcheck(lambda t: LeanSoftplus(3.0)(t), (x[:50].detach()
                                   .clone().div(10).requires_grad_(),))
