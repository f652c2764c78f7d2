"""The representation half of MonoNeRD: backbone, frustum, fields, rendering, voxels,
rendering losses; configs and ablations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import freeze_norm_stats, make_batch, select, tiny_config

from mononerd.config import config_to_dict, load_config, shipped_configs
from mononerd.models import MonoNeRD, Representation, count_parameters
from mononerd.models.backbone import Neck, ResNet, load_torchvision_resnet
from mononerd.models.frustum import (
    PositionAwareFrustum,
    pixel_extent,
    plane_boundaries,
    plane_layout,
    qkv_frustum_reference,
)
from mononerd.models.losses import ssim

# --------------------------------------------------------------------------- configs


def test_shipped_configs_load():
    names = shipped_configs()
    for want in ("kitti", "waymo", "synthetic", "ablations/table3_a", "ablations/table3_g",
                 "ablations/table4_cat"):
        assert want in names
    for name in names:
        cfg = load_config(name)
        assert cfg.source.endswith(".yaml")
    k = load_config("kitti")
    fr = k.model.frustum
    assert (fr.num_planes, fr.near, fr.far) == (72, 2.0, 59.6)
    assert (k.model.voxel.x, k.model.voxel.y, k.model.voxel.z) == ((2.0, 59.6), (-30.4, 30.4),
                                                                   (-3.0, 1.0))
    assert k.data.classes == ("Car", "Pedestrian", "Cyclist")
    w = load_config("waymo")
    assert w.model.voxel.y == (-25.6, 25.6) and w.model.frustum.num_planes == 72  # from base
    assert load_config("ablations/table4_cat").model.frustum.lifting == "cat"
    a = load_config("ablations/table3_a")
    assert not a.model.fields.enabled and a.model.loss.sdf == 0.0


def test_config_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: kitti\nmodel:\n  frustum:\n    num_plane: 3\n")
    with pytest.raises(ValueError, match=r"bad\.yaml.*unknown key 'model\.frustum\.num_plane'"):
        load_config(bad)
    bad.write_text("model:\n  frustum:\n    num_planes: many\n")
    with pytest.raises(ValueError, match=r"model\.frustum\.num_planes must be an integer"):
        load_config(bad)
    bad.write_text("model:\n  ops_backend: gpu\n")
    with pytest.raises(ValueError, match=r"ops_backend must be one of auto, torch, cpp, triton"):
        load_config(bad)
    bad.write_text("train:\n  betas: [0.9]\n")
    with pytest.raises(ValueError, match=r"train\.betas must be a list of 2 items"):
        load_config(bad)
    with pytest.raises(FileNotFoundError, match="nonexistent"):
        load_config("nonexistent")
    # overrides and a relative base
    (tmp_path / "child.yaml").write_text("base: ./parent.yaml\ntrain: {epochs: 3}\n")
    (tmp_path / "parent.yaml").write_text("base: kitti\ntrain: {lr: 0.5}\n")
    cfg = load_config(tmp_path / "child.yaml", **{"train.seed": 4})
    assert (cfg.train.epochs, cfg.train.lr, cfg.train.seed) == (3, 0.5, 4)
    # a config round-trips through its dict (checkpoints store it)
    from mononerd.config import config_from_dict
    assert config_from_dict(config_to_dict(cfg)) == cfg


# --------------------------------------------------------------------------- sizes


def test_parameter_counts_match_the_authors(capsys):
    """The authors' KITTI model, counted by instantiating their modules (reference notes)."""
    counts = count_parameters(MonoNeRD(load_config("kitti")))
    print(counts)
    assert counts == {"backbone": 4_006_720, "neck": 378_400, "frustum": 2_240, "f1": 83_905,
                      "f2": 2_592, "beta": 1, "voxel_conv": 27_680, "bev": 830_976,
                      "head": 183_368, "total": 5_515_882}
    cat = count_parameters(MonoNeRD(load_config("ablations/table4_cat")))
    assert cat["frustum"] == (3 * 32 + 32) + (32 * 32 + 32) + (64 * 32 * 27 + 32)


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


def test_frustum_extent_maps_pixels_and_planes():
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


# --------------------------------------------------------------------------- backbone


@pytest.mark.parametrize("training", [False, True])
def test_neck_kept_pixels_equal_full_resolution(training):
    torch.manual_seed(0)
    resnet = ResNet(8, (8, 16, 16, 16), (1, 1, 1, 1), (1, 2, 1, 1), (1, 1, 2, 4)).double()
    neck = Neck((3, 8, 16, 16, 16), 4, ((8, 8), (4, 4), (2, 2), (1, 1)), (8, 8), 8).double()
    for p in neck.parameters():  # non-trivial affine norms
        p.data.add_(0.1 * torch.randn_like(p))
    resnet.train(training)
    neck.train(training)
    image = torch.randn(2, 3, 32, 64, dtype=torch.float64, requires_grad=True)
    stages = resnet(image)
    fast = neck(image, stages)
    full = neck.forward_full_resolution(image, stages)
    assert fast.shape == full.shape == (2, 8, 8, 16)
    torch.testing.assert_close(fast, full, rtol=1e-10, atol=1e-12)
    g = torch.randn_like(fast)
    grads_fast = torch.autograd.grad(fast, [image, *neck.parameters()], g, retain_graph=True)
    grads_full = torch.autograd.grad(full, [image, *neck.parameters()], g)
    for a, b in zip(grads_fast, grads_full):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)


def test_pretrained_resnet_loading(tmp_path):
    torch.manual_seed(0)
    tv = ResNet(64, (64, 128, 256, 512), (3, 4, 6, 3), (1, 2, 2, 2), (1, 1, 1, 1))
    state = tv.state_dict()
    state["fc.weight"] = torch.zeros(1000, 512)  # torchvision also has fc.*
    path = tmp_path / "resnet34.pth"
    torch.save(state, path)
    ours = ResNet()
    report = load_torchvision_resnet(ours, str(path))
    assert "conv1.weight" in report["loaded"] and "layer2.3.conv2.weight" in report["loaded"]
    assert "layer2.0.downsample.0.weight" in report["loaded"]
    assert not any(k.startswith(("layer3", "layer4")) for k in report["loaded"])
    assert any(k.startswith("layer3") for k in report["skipped"])
    torch.testing.assert_close(ours.layer1[0].conv1.weight, tv.layer1[0].conv1.weight)
    # through the config: the engine's build_model loads it, the model itself does not
    from mononerd.engine.model import build_model, load_pretrained_backbone

    cfg = load_config("kitti", **{"model.backbone.pretrained": str(path)})
    rep = Representation(cfg.model)
    assert not torch.equal(rep.backbone.resnet.conv1.weight, tv.conv1.weight)
    model = build_model(cfg)
    torch.testing.assert_close(model.representation.backbone.resnet.conv1.weight,
                               tv.conv1.weight)
    assert load_pretrained_backbone(model, cfg)["loaded"] == report["loaded"]
    with pytest.raises(ValueError, match="has no representation.backbone.resnet"):
        load_pretrained_backbone(torch.nn.Linear(1, 1), cfg)
    # not a state dict
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pth is not a torch state-dict file"):
        load_torchvision_resnet(ResNet(), str(tmp_path / "junk.pth"))
    torch.save({"a": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="not a torchvision ResNet state dict"):
        load_torchvision_resnet(ResNet(), str(tmp_path / "other.pth"))


# --------------------------------------------------------------------------- frustum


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


# --------------------------------------------------------------------------- SSIM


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


# --------------------------------------------------------------------------- whole representation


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
    for k in ("volume", "rgb", "depth"):
        assert _rel(oa[k], ob[k]) <= 1e-4, k
    for k in oa["losses"]:
        assert _rel(oa["losses"][k], ob["losses"][k]) <= 1e-4, k
    for x, y in zip(ga, gb):
        assert (x is None) == (y is None)
        if x is not None:
            assert _rel(x, y) <= 1e-4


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


def test_neck_subsampling_matches_authors_nearest():
    """nearest x0.25 keeps rows/columns 0, 4, 8, ... (what the fast path assumes)."""
    x = torch.arange(2 * 8 * 12, dtype=torch.float32).reshape(1, 2, 8, 12)
    torch.testing.assert_close(F.interpolate(x, scale_factor=0.25, mode="nearest"),
                               x[:, :, ::4, ::4])


def test_info_params_command(capsys):
    from mononerd.cli import main

    assert main(["info", "--params", "kitti", "--json"]) == 0
    import json

    counts = json.loads(capsys.readouterr().out)
    assert counts["total"] == 5_515_882 and counts["neck"] == 378_400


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
