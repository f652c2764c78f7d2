"""Rendering losses (mononerd.models.losses): SSIM."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mononerd.models.losses import ssim


def _ssim_direct(x: np.ndarray, y: np.ndarray, window=11, sigma=1.5) -> np.ndarray:
    """Per-pixel SSIM by explicit zero-padded windows (an independent computation)."""
    r = window // 2
    g = np.exp(-((np.arange(window) - r) ** 2) / (2 * sigma**2))
    w2 = np.outer(g, g) / g.sum() ** 2
    H, W = x.shape
    xp, yp = np.pad(x, r), np.pad(y, r)
    out = np.zeros_like(x)
    for i in range(H):
        for j in range(W):
            a, b = xp[i : i + window, j : j + window], yp[i : i + window, j : j + window]
            mx, my = (w2 * a).sum(), (w2 * b).sum()
            vx = (w2 * a * a).sum() - mx**2
            vy = (w2 * b * b).sum() - my**2
            cxy = (w2 * a * b).sum() - mx * my
            c1, c2 = 0.01**2, 0.03**2
            num = (2 * mx * my + c1) * (2 * cxy + c2)
            out[i, j] = num / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return out


def test_ssim_against_a_direct_computation():
    rng = np.random.default_rng(0)
    x = rng.random((2, 3, 13, 17))
    y = np.clip(x + 0.2 * rng.standard_normal(x.shape), 0, 1)
    m = ssim(torch.from_numpy(x), torch.from_numpy(y), reduction="none")
    assert m.shape == x.shape
    ref = np.stack([np.stack([_ssim_direct(x[b, c], y[b, c]) for c in range(3)]) for b in range(2)])
    np.testing.assert_allclose(m.numpy(), ref, rtol=1e-10, atol=1e-12)
    assert float(ssim(torch.from_numpy(x), torch.from_numpy(y))) == pytest.approx(ref.mean())
    one = ssim(torch.from_numpy(x), torch.from_numpy(x))
    assert float(one) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="reduction"):
        ssim(torch.from_numpy(x), torch.from_numpy(y), reduction="sum")
