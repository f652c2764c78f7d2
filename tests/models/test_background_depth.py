"""The rendered depth's background: the constant far plane (the authors',
``model.render.background_depth: far``) or the last, jittered, plane boundary."""

from __future__ import annotations

import pytest
import torch
from conftest import make_batch, tiny_config

from mononerd.config import load_config
from mononerd.geometry import Camera
from mononerd.models import Representation
from mononerd.models import representation as rep_module
from mononerd.models.rendering import render_own_view


def test_empty_frustum_renders_the_background_depth():
    B, D, h, w = 2, 4, 3, 5
    rgb = torch.rand(B, 3, D, h, w)
    sdf = torch.full((B, D, h, w), 50.0)          # far outside every surface: no density
    t = torch.tensor([[2.0, 5.0, 9.0, 13.0, 17.5], [2.0, 6.0, 9.5, 12.0, 16.0]])
    camera = Camera(torch.tensor([[50.0, 0, 10, 0], [0, 50.0, 6, 0], [0, 0, 1, 0]]).expand(B, 3, 4))
    beta = torch.tensor(0.01)
    _, far = render_own_view(rgb, sdf, beta, t, camera, 4, 1.0, "torch", bg_depth=18.0)
    _, last = render_own_view(rgb, sdf, beta, t, camera, 4, 1.0, "torch")
    torch.testing.assert_close(far, torch.full_like(far, 18.0))
    torch.testing.assert_close(last[0], torch.full_like(last[0], 17.5))
    torch.testing.assert_close(last[1], torch.full_like(last[1], 16.0))


@pytest.mark.parametrize("mode", ["far", "last_boundary"])
def test_representation_passes_the_configured_background(mode, tiny_data, monkeypatch,
                                                         one_thread):
    cfg = tiny_config(**{"model.render.background_depth": mode})
    seen = []
    real = rep_module.render_own_view

    def spy(*args, **kwargs):
        seen.append(args[8] if len(args) > 8 else kwargs.get("bg_depth"))
        return real(*args, **kwargs)

    monkeypatch.setattr(rep_module, "render_own_view", spy)
    model = Representation(cfg.model).train()
    model(make_batch(cfg, tiny_data))
    assert seen == [cfg.model.frustum.far if mode == "far" else None]


def test_defaults():
    assert load_config("kitti").model.render.background_depth == "far"
    assert load_config("synthetic").model.render.background_depth == "last_boundary"
    with pytest.raises(ValueError, match="background_depth must be one of far, last_boundary"):
        load_config("kitti", **{"model.render.background_depth": "sky"})
