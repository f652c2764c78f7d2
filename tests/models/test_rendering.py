"""Volume rendering of the frustum (mononerd.models.rendering)."""

from __future__ import annotations

import torch

from mononerd.models.frustum import (
    pixel_extent,
    plane_layout,
)


def test_other_view_of_the_own_camera_is_the_own_view(tiny_data):
    """Rendering the left frustum from the left camera through sample_frustum gives
    the own-view rendering (the samples land on the frustum's own grid points)."""
    from mononerd.geometry import Camera
    from mononerd.models.rendering import render_other_view, render_own_view
    from mononerd.ops import sdf_to_density

    torch.manual_seed(0)
    B, D, h, w = 1, 5, 4, 6
    P2 = torch.tensor([[[50.0, 0, 10.0, 0.0], [0, 50.0, 6.0, 0], [0, 0, 1.0, 0]]],
                      dtype=torch.float64)
    t = torch.linspace(2.0, 12.0, D + 1, dtype=torch.float64)[None]
    rgb = torch.rand(B, 3, D, h, w, dtype=torch.float64)
    sdf = torch.randn(B, D, h, w, dtype=torch.float64)
    beta = torch.tensor(0.5, dtype=torch.float64)
    camera = Camera(P2, P3=P2)
    own_rgb, own_depth = render_own_view(rgb, sdf, beta, t, camera, 4)
    size, dr = pixel_extent(h, w, 4), plane_layout(1, D, 2.0, 12.0, False).depth_range
    density = sdf_to_density(sdf, beta)[:, None]
    o_rgb, o_depth = render_other_view(rgb, density, t, camera, size, dr, 4)
    torch.testing.assert_close(o_rgb, own_rgb, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(o_depth, own_depth, rtol=1e-9, atol=1e-9)
