"""The whole representation half of MonoNeRD (mononerd.models.representation): shapes,
backends, batches, eval outputs and the ablation configs."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import freeze_norm_stats, make_batch, select, tiny_config

from mononerd.config import load_config
from mononerd.models import MonoNeRD, Representation
from mononerd.models.frustum import (
    pixel_extent,
)


def test_kitti_shapes_at_every_stage():
    """The KITTI config on the meta device (shapes only, no compute)."""
    cfg = load_config("kitti")
    with torch.device("meta"):
        rep = Representation(cfg.model).eval()
        image = torch.empty(1, 3, 320, 1248)
        feat = rep.backbone(image)
        assert feat.shape == (1, 32, 80, 312)
        t, s, depth_range = rep.planes(1, "meta")
        frustum = rep.frustum(feat, s)
        assert frustum.shape == (1, 32, 72, 80, 312)
        sdf, features = rep.sdf_field(frustum)
        assert sdf.shape == (1, 72, 80, 312) and features.shape == (1, 32, 72, 80, 312)
        assert rep.rgb_field(features).shape == (1, 3, 72, 80, 312)
        P2 = torch.empty(1, 3, 4)
        size = pixel_extent(80, 312, 4)
        v = rep.voxels.sample(features, sdf[:, None], P2, size, depth_range, backend="torch")
        assert v.shape == (1, 32, 20, 304, 288)
        assert rep.voxels.pool(rep.voxels.convs(v)).shape == (1, 32, 5, 304, 288)


def _run(model, batch):
    out = model(batch)
    total = sum(out["losses"].values())
    grads = torch.autograd.grad(total, [p for p in model.parameters() if p.requires_grad],
                                allow_unused=True)
    return out, grads


def _rel(x, ref):
    """max |x - ref| / max |ref| (the relative error of a tensor as a whole)."""
    x, ref = x.detach(), ref.detach()
    return float((x - ref).abs().max() / ref.abs().max().clamp_min(1e-12))


def _assert_same_run(run, ref, out_tol: float, grad_tol: float) -> None:
    """``_run`` results ``(out, grads)`` agree: outputs and losses within ``out_tol``,
    every gradient within ``grad_tol`` (relative, :func:`_rel`)."""
    (o, g), (o_ref, g_ref) = run, ref
    for k in ("volume", "rgb", "depth"):
        assert _rel(o[k], o_ref[k]) <= out_tol, k
    for k in o_ref["losses"]:
        assert _rel(o["losses"][k], o_ref["losses"][k]) <= out_tol, k
    for x, y in zip(g, g_ref):
        assert (x is None) == (y is None)
        if x is not None:
            assert _rel(x, y) <= grad_tol


def test_torch_backend_equals_fused_backend(tiny_data):
    cfg_auto = tiny_config(**{"model.frustum.jitter": False})
    cfg_torch = tiny_config(**{"model.frustum.jitter": False, "model.ops_backend": "torch"})
    batch = make_batch(cfg_auto, tiny_data)
    torch.manual_seed(0)
    a = Representation(cfg_auto.model).train()
    torch.manual_seed(0)
    b = Representation(cfg_torch.model).train()
    oa, ga = _run(a, batch)
    ob, gb = _run(b, batch)
    assert set(oa["losses"]) == {"rgb", "depth", "sdf"}
    _assert_same_run((ob, gb), (oa, ga), 1e-4, 1e-4)


def test_channels_last_equals_ncdhw(tiny_data):
    """``model.channels_last``: the 3D stages on channels-last-3d tensors compute the same
    outputs, losses and gradients as on NCDHW (the convs sum in another order), and the
    voxel convs really run channels-last."""
    cfg = tiny_config(**{"model.frustum.jitter": False})
    cfg_cl = tiny_config(**{"model.frustum.jitter": False, "model.channels_last": True})
    batch = make_batch(cfg, tiny_data)
    torch.manual_seed(0)
    a = Representation(cfg.model).train()
    torch.manual_seed(0)
    b = Representation(cfg_cl.model).train()
    seen = []
    b.voxels.convs.register_forward_pre_hook(lambda mod, args: seen.append(
        args[0].is_contiguous(memory_format=torch.channels_last_3d)))
    oa, ga = _run(a, batch)
    ob, gb = _run(b, batch)
    assert seen == [True]
    _assert_same_run((ob, gb), (oa, ga), 1e-5, 1e-4)


def test_batch_of_two_equals_two_batches_of_one(tiny_data):
    """Outputs, losses (the batch loss is the mean of the frames' losses) and gradients.
    BatchNorm uses its running statistics here: in training its batch statistics couple
    the frames by design (the authors train with SyncBN over 4 GPUs)."""
    cfg = tiny_config(**{"model.frustum.jitter": False})
    batch = make_batch(cfg, tiny_data)
    torch.manual_seed(0)
    m = Representation(cfg.model).train()
    freeze_norm_stats(m)
    o2, g2 = _run(m, batch)
    singles = [_run(m, select(batch, i)) for i in range(2)]
    # float32: the convolutions' kernels depend on the batch size, so the two runs round
    # differently (rgb 1.1e-5 on an AMD EPYC without AVX-512, less with it); a frame that
    # leaked into the other would be off by far more
    for k in ("volume", "rgb", "depth"):
        assert _rel(o2[k], torch.cat([s[0][k] for s in singles])) <= 5e-5, k
    for k in o2["losses"]:
        mean = 0.5 * (singles[0][0]["losses"][k] + singles[1][0]["losses"][k])
        assert _rel(o2["losses"][k], mean) <= 1e-5, k
    for g, a, b in zip(g2, singles[0][1], singles[1][1]):
        if g is not None:
            assert _rel(g, 0.5 * (a + b)) <= 1e-4


def test_eval_outputs_and_other_view(tiny_data):
    cfg = tiny_config(**{"data.load_right": True, "model.render.other_view": True,
                         "model.loss.right_rgb": 1.0})
    batch = make_batch(cfg, tiny_data, load_right=True)
    torch.manual_seed(0)
    m = Representation(cfg.model).train()
    out = m(batch)
    assert set(out["losses"]) == {"rgb", "depth", "sdf", "right_rgb"}
    assert all(torch.isfinite(v) for v in out["losses"].values())
    m.eval()
    with torch.no_grad():
        ev = m(batch)
    assert ev["losses"] == {} and ev["bev_density"].shape == (2, 24, 30)
    assert ev["rgb"].shape == (2, 3, 64, 192) and ev["depth"].shape == (2, 64, 192)
    assert float(ev["depth"].max()) <= cfg.model.frustum.far + 1e-4


@pytest.mark.parametrize("name", ["table3_a", "table3_b", "table3_c", "table3_d", "table3_e",
                                  "table3_f", "table3_g", "table4_cat"])
def test_ablation_configs_build_and_step(tiny_data, name):
    cfg = tiny_config(f"ablations/{name}")
    full = load_config(f"ablations/{name}")
    assert cfg.model.fields == full.model.fields and cfg.model.loss == full.model.loss
    batch = make_batch(cfg, tiny_data)
    torch.manual_seed(0)
    model = MonoNeRD(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), 1e-3)
    out = model(batch)
    out["loss"].backward()
    opt.step()
    expect = {n for n, on in (("rgb", cfg.model.loss.rgb), ("depth", cfg.model.loss.depth),
                              ("sdf", cfg.model.loss.sdf)) if on}
    assert set(out["losses"]) == expect | {"cls", "loc", "dir", "iou"}
    assert math.isfinite(float(out["loss"].detach()))
    model.eval()
    with torch.no_grad():
        ev = model(batch)
    assert len(ev["detections"]) == 2
    assert (ev["rgb"] is None) == (not cfg.model.fields.enabled)
