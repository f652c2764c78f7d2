"""The stand-in model with a BatchNorm2d after its conv (for the SyncBN DDP test)."""

from __future__ import annotations

import torch
from stub_model import StubModel
from torch import nn


class BNStubModel(StubModel):
    def __init__(self, cfg):
        super().__init__(cfg)
        # no conv bias: BatchNorm cancels it, its gradient is rounding noise that AdamW
        # would turn into lr-sized steps
        self.conv = nn.Conv2d(3, 5, 3, padding=1, bias=False)
        self.norm = nn.BatchNorm2d(5)

    def _features(self, batch):
        f = torch.tanh(self.norm(self.conv(batch["image"])))
        depth = nn.functional.softplus(self.depth_scale * (1.0 + 0.1 * f[:, 0]))
        return f, depth, torch.sigmoid(f[:, 1:4])
