"""model.backbone.pretrained: torchvision (torchvision's weights API, monkeypatched with
a state dict of torchvision's resnet34 layout built here) and the warning without it."""

from __future__ import annotations

import sys
import types
import urllib.error

import pytest
import torch

import mononerd.models.pretrained as pretrained
from mononerd.config import load_config
from mononerd.models.backbone import ResNet, load_torchvision_resnet
from mononerd.models.pretrained import PretrainedWeightsError, pretrained_warning


def torchvision_resnet34_layout() -> dict[str, torch.Tensor]:
    """Random tensors under torchvision resnet34's names and shapes (BasicBlock x 3, 4,
    6, 3 of widths 64, 128, 256, 512; downsample in the first block of layer2-4; fc)."""
    g = torch.Generator().manual_seed(0)
    state: dict[str, torch.Tensor] = {}

    def bn(prefix, c):
        state[f"{prefix}.weight"] = torch.rand(c, generator=g) + 0.5
        state[f"{prefix}.bias"] = torch.randn(c, generator=g)
        state[f"{prefix}.running_mean"] = torch.randn(c, generator=g)
        state[f"{prefix}.running_var"] = torch.rand(c, generator=g) + 0.5
        state[f"{prefix}.num_batches_tracked"] = torch.tensor(12345)

    state["conv1.weight"] = torch.randn(64, 3, 7, 7, generator=g)
    bn("bn1", 64)
    cin = 64
    for i, (w, n) in enumerate(zip((64, 128, 256, 512), (3, 4, 6, 3))):
        for j in range(n):
            p = f"layer{i + 1}.{j}"
            state[f"{p}.conv1.weight"] = torch.randn(w, cin if j == 0 else w, 3, 3, generator=g)
            bn(f"{p}.bn1", w)
            state[f"{p}.conv2.weight"] = torch.randn(w, w, 3, 3, generator=g)
            bn(f"{p}.bn2", w)
            if j == 0 and i > 0:
                state[f"{p}.downsample.0.weight"] = torch.randn(w, cin, 1, 1, generator=g)
                bn(f"{p}.downsample.1", w)
        cin = w
    state["fc.weight"] = torch.randn(1000, 512, generator=g)
    state["fc.bias"] = torch.randn(1000, generator=g)
    return state


def test_torchvision_weights_load_the_stem_layer1_and_layer2(monkeypatch):
    state = torchvision_resnet34_layout()
    calls = []
    monkeypatch.setattr(pretrained, "_download", lambda progress=True: calls.append(1) or state)
    ours = ResNet()  # the authors' widths 64, 128, 128, 128
    report = load_torchvision_resnet(ours, "torchvision")
    assert calls == [1]
    own = ours.state_dict()
    want = {k for k in own if k.startswith(("conv1", "bn1", "layer1", "layer2"))}
    assert set(report["loaded"]) == want
    assert set(report["skipped"]) == set(own) - want
    for k in want:
        assert torch.equal(own[k], state[k]), k


def test_torchvision_through_the_config(monkeypatch):
    from mononerd.engine.model import build_model

    state = torchvision_resnet34_layout()
    monkeypatch.setattr(pretrained, "_download", lambda progress=True: state)
    cfg = load_config("kitti", **{"model.backbone.pretrained": "torchvision"})
    model = build_model(cfg)  # the engine loads the pretrained backbone
    resnet = model.representation.backbone.resnet
    assert torch.equal(resnet.layer2[3].bn2.running_var, state["layer2.3.bn2.running_var"])
    assert torch.equal(resnet.layer1[2].conv2.weight, state["layer1.2.conv2.weight"])


def test_missing_torchvision_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "torchvision", None)  # import torchvision fails
    monkeypatch.setitem(sys.modules, "torchvision.models", None)
    with pytest.raises(PretrainedWeightsError, match="pip install torchvision"):
        load_torchvision_resnet(ResNet(), "torchvision")


def test_offline_is_a_clear_error(monkeypatch):
    class Weights:
        url = "https://download.pytorch.org/models/resnet34-b627a593.pth"

        def get_state_dict(self, progress=True, check_hash=True):
            raise urllib.error.URLError("Temporary failure in name resolution")

    fake = types.ModuleType("torchvision.models")
    fake.ResNet34_Weights = types.SimpleNamespace(IMAGENET1K_V1=Weights())
    monkeypatch.setitem(sys.modules, "torchvision", types.ModuleType("torchvision"))
    monkeypatch.setitem(sys.modules, "torchvision.models", fake)
    with pytest.raises(PretrainedWeightsError, match="resnet34-b627a593.pth.*set "
                                                     "model.backbone.pretrained to its path"):
        load_torchvision_resnet(ResNet(), "torchvision")


def test_warning_without_pretrained_weights():
    msg = pretrained_warning(load_config("kitti"))
    assert msg and "torchvision's ImageNet resnet34" in msg and "stem, layer1 and layer2" in msg
    with_file = load_config("kitti", **{"model.backbone.pretrained": "x.pth"})
    assert pretrained_warning(with_file) is None
    assert pretrained_warning(load_config("synthetic")) is None  # not the authors' backbone
    assert pretrained_warning(load_config("kitti_teacher")) is None  # no image backbone
