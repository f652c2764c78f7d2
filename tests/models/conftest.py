"""Tiny configs and a tiny synthetic dataset for the model tests."""

from __future__ import annotations

import pytest
import torch

from mononerd.config import load_config
from mononerd.data import KittiDataset, PreprocessConfig, collate_kitti
from mononerd.geometry import Camera

# a few planes, small images, narrow layers: the KITTI architecture at toy size
TINY = {
    "data.classes": ["Car"],
    "data.crop_height": None,
    "data.max_width": None,
    "model.channels": 8,
    "model.backbone.stem": 8,
    "model.backbone.widths": [8, 16, 16, 16],
    "model.backbone.blocks": [1, 1, 1, 1],
    "model.backbone.spp_channels": 4,
    "model.backbone.spp_pools": [[8, 8], [4, 4], [2, 2], [1, 1]],
    "model.backbone.upconv": [8, 8],
    "model.frustum.num_planes": 6,
    "model.frustum.far": 32.0,
    "model.voxel.x": [2.0, 32.0],
    "model.voxel.y": [-12.0, 12.0],
    "model.voxel.z": [-3.0, 1.0],
    "model.voxel.voxel_size": 1.0,
    "model.bev.channels": 32,
    "model.head.anchors": [{"class_name": "Car", "size": [3.9, 1.6, 1.56],
                            "rotations": [0.0, 1.57], "bottom_height": -1.78,
                            "matched_threshold": 0.6, "unmatched_threshold": 0.45}],
}


def tiny_config(base: str = "kitti", **overrides):
    return load_config(base, **{**TINY, **overrides})


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """A 4-frame synthetic KITTI-format dataset of 64 x 192 images (2 train, 2 val)."""
    from mononerd.data.synthetic import make_synthetic

    root = tmp_path_factory.mktemp("tiny_synthetic")
    make_synthetic(root, frames=4, seed=3, workers=1, progress=False, size=(64, 192),
                   pedestrians=False, objects=(3, 5), lidar_azimuths=360, val_fraction=0.5,
                   min_label_height=4.0)
    return root


def make_batch(cfg, root, ids=("000000", "000001"), load_right=False) -> dict:
    fr = cfg.model.frustum
    pre = PreprocessConfig(scale=cfg.data.scale, crop_height=cfg.data.crop_height,
                           max_width=cfg.data.max_width, pad_multiple=cfg.data.pad_multiple,
                           depth_range=(fr.near, fr.far))
    ds = KittiDataset(root, "train", classes=cfg.data.classes, preprocess=pre,
                      load_right=load_right, ids=list(ids))
    return collate_kitti([ds[i] for i in range(len(ds))])


def select(batch: dict, i: int) -> dict:
    """Batch item i as a batch of 1 (the padding of the per-object keys kept)."""
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v[i : i + 1]
        elif isinstance(v, (list, Camera)):
            out[k] = v[i : i + 1]
        else:
            out[k] = v
    return out


def freeze_norm_stats(model: torch.nn.Module) -> None:
    """BatchNorm in eval mode (running statistics) inside a training-mode model, so that
    a frame's result does not depend on the other frames of its batch."""
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


@pytest.fixture
def one_thread():
    """Tiny tensors: one intra-op thread (several threads on a loaded 2-core machine are
    20x slower on them)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
