"""The position-aware frustum and the plane layout (mononerd.models.frustum)."""

from __future__ import annotations

import pytest
import torch

from mononerd.models.frustum import (
    PositionAwareFrustum,
    pixel_extent,
    plane_boundaries,
    plane_layout,
    qkv_frustum_reference,
)


def test_pixel_extent_and_plane_layout():
    size = pixel_extent(80, 312, 4)
    assert size == (317.0, 1245.0)  # column j at u = 4 j: (W_img - 1) / (w - 1) = 4
    torch.manual_seed(0)
    for jitter in (False, True):
        t, s, (z0, z1) = plane_layout(3, 72, 2.0, 59.6, jitter)
        assert z0 == 2.0 and z1 == pytest.approx(2.0 + 57.6 * 71 / 72)  # plane k at k/72
        assert t.shape == (3, 73) and s.shape == (3, 72)
        torch.testing.assert_close(s, (t[:, :-1] - 2.0) / 57.6)  # normalised plane depths
        if not jitter:
            assert torch.equal(t[0], 2.0 + 57.6 * torch.linspace(0, 1, 73))


def test_reduced_qkv_equals_the_naive_formulation():
    torch.manual_seed(0)
    m = PositionAwareFrustum(6).double()
    feat = torch.randn(2, 6, 3, 5, dtype=torch.float64, requires_grad=True)
    s = plane_boundaries(2, 7, jitter=True)[:, :-1].double()
    fast = m(feat, s)
    naive = qkv_frustum_reference(feat, s, m.to_q, m.to_k, m.to_v)
    assert fast.shape == (2, 6, 7, 3, 5)
    torch.testing.assert_close(fast, naive, rtol=1e-12, atol=1e-14)
    g = torch.randn_like(fast)
    params = [feat, *m.parameters()]
    ga = torch.autograd.grad(fast, params, g, retain_graph=True, allow_unused=True)
    gb = torch.autograd.grad(naive, params, g)
    for a, b in zip(ga, gb):
        a = torch.zeros_like(b) if a is None else a  # Wq[:, :2] and b_q cancel: zero gradient
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_cat_lifting_and_plane_jitter():
    torch.manual_seed(0)
    m = PositionAwareFrustum(4, "cat")
    out = m(torch.randn(2, 4, 3, 5), plane_boundaries(2, 6, False)[:, :-1])
    assert out.shape == (2, 4, 6, 3, 5)
    s = plane_boundaries(64, 8, jitter=True)
    base = torch.linspace(0, 1, 9)
    half = 0.5 / 8
    assert ((s - base).abs() <= half + 1e-7).all() and (s >= 0).all() and (s <= 1).all()
    assert not torch.equal(s[0], s[1])  # one draw per batch item
    assert torch.equal(plane_boundaries(2, 8, jitter=False)[0], base)
