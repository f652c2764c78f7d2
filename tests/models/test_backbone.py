"""Image backbone and neck (mononerd.models.backbone), pretrained ResNet loading."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mononerd.config import load_config
from mononerd.models import Representation
from mononerd.models.backbone import Neck, ResNet, load_torchvision_resnet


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


def test_neck_subsampling_matches_authors_nearest():
    """nearest x0.25 keeps rows/columns 0, 4, 8, ... (what the fast path assumes)."""
    x = torch.arange(2 * 8 * 12, dtype=torch.float32).reshape(1, 2, 8, 12)
    torch.testing.assert_close(F.interpolate(x, scale_factor=0.25, mode="nearest"),
                               x[:, :, ::4, ::4])
