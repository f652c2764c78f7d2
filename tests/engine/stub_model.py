"""A small deterministic stand-in for MonoNeRD that follows the detector's contract.

A few conv / linear parameters, no batch norm, every loss a mean over the samples
of the batch (so DDP over N ranks of batch B equals one process of batch N*B).
In eval mode it "detects" the ground-truth boxes of the frame shifted by an offset
it learns to shrink, with scores from its features: APs are not trivial and
change with training, as the real model's should.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mononerd.geometry import boxes_cam_to_lidar


class StubModel(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.classes = tuple(cfg.data.classes)
        self.conv = nn.Conv2d(3, 5, 3, padding=1)
        self.head = nn.Linear(5, 3)
        self.offset = nn.Parameter(torch.tensor([0.12, 0.0, 0.12]))
        self.depth_scale = nn.Parameter(torch.tensor(20.0))
        self.bev = (12, 16)

    def _features(self, batch):
        f = torch.tanh(self.conv(batch["image"]))  # [B, 5, H, W]
        depth = F.softplus(self.depth_scale * (1.0 + 0.1 * f[:, 0]))  # [B, H, W]
        rgb = torch.sigmoid(f[:, 1:4])
        return f, depth, rgb

    def _shift(self, batch, f):
        """[B, 3] shift applied to the boxes: (head + offset) - mean GT location."""
        pooled = f.mean(dim=(2, 3))
        pred = 0.1 * self.head(pooled) + self.offset
        mask = batch["gt_mask"].float()[..., None]  # [B, N, 1]
        loc = batch["gt_boxes_cam"][..., :3]
        n = mask.sum(1).clamp(min=1.0)
        mean = (loc * mask).sum(1) / n
        return pred, mean

    def forward(self, batch):
        f, depth, rgb = self._features(batch)
        pred, mean = self._shift(batch, f)
        if self.training:
            gt = batch["depth"]
            valid = (gt > 0).float()
            per_sample = (torch.abs(depth - gt) * valid).sum((1, 2)) / valid.sum((1, 2)).clamp(1)
            l_depth = 0.01 * per_sample.mean()
            l_rgb = ((rgb - batch["image_raw"]) ** 2).mean((1, 2, 3)).mean()
            l_loc = (pred**2).sum(1).mean()
            loss = l_depth + l_rgb + l_loc
            losses = {"rgb": l_rgb.detach(), "depth": l_depth.detach(), "loc": l_loc.detach()}
            return {"loss": loss, "losses": losses}
        dets = []
        score_base = torch.sigmoid(f.mean(dim=(1, 2, 3)))
        for i in range(len(batch["frame_id"])):
            n = int(batch["num_gt"][i])
            boxes = batch["gt_boxes_cam"][i, :n].double().clone()
            boxes[:, :3] += pred[i].double()
            cls = batch["gt_classes"][i, :n] - 1
            scores = (score_base[i] * (1.0 - 0.01 * torch.arange(n))).clamp(0.01, 1.0)
            dets.append({
                "boxes_lidar": torch.from_numpy(
                    boxes_cam_to_lidar(boxes.numpy()).astype(np.float32)).reshape(-1, 7),
                "scores": scores.float(),
                "labels": cls,
            })
        bev = F.adaptive_avg_pool2d(f[:, :1].abs(), self.bev)[:, 0]
        return {"detections": dets, "depth": depth, "rgb": rgb, "bev_density": bev}


def interrupting(at: int) -> type:
    """A :class:`StubModel` class whose ``at``-th training forward raises
    KeyboardInterrupt (a Ctrl-C in the middle of a run); a new class, so a new count."""

    class Interrupted(StubModel):
        calls = 0

        def forward(self, batch):
            if self.training:
                Interrupted.calls += 1
                if Interrupted.calls == at:
                    raise KeyboardInterrupt
            return super().forward(batch)

    return Interrupted


class StandInTeacher(nn.Module):
    """A LiDAR-teacher stand-in for feature imitation: fixed random features of the
    student's BEV and volume shapes (see :class:`mononerd.models.MonoNeRD`)."""

    def __init__(self, cfg):
        super().__init__()
        from mononerd.models.representation import voxel_grid

        m = cfg.model
        nz, ny, nx = voxel_grid(m).shape
        g = torch.Generator().manual_seed(0)
        self.register_buffer("bev", torch.randn(1, m.bev.channels, ny, nx, generator=g))
        self.register_buffer("volume", torch.randn(1, m.channels, nz // m.voxel.pool_z, ny, nx,
                                                   generator=g))

    def forward(self, batch):
        B = batch["image"].shape[0]
        return {"bev": self.bev.expand(B, *self.bev.shape[1:]),
                "volume": self.volume.expand(B, *self.volume.shape[1:])}


def stand_in_teacher(cfg):
    return StandInTeacher(cfg)
