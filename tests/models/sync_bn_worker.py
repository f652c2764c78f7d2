"""A small model with BatchNorm2d and BatchNorm3d trained two SGD steps, in one process
(``python sync_bn_worker.py OUT``) or under ``torchrun`` with SyncBN and DDP, where rank
r takes frames r::world of the same global batch. Writes ``OUT/rank{r}.pt`` with the
outputs, losses, parameter gradients and buffers of each step."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn


class SmallNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv2 = nn.Conv2d(3, 4, 3, padding=1)
        self.bn2 = nn.BatchNorm2d(4)
        self.conv3 = nn.Conv3d(2, 3, 3, padding=1)
        self.bn3 = nn.BatchNorm3d(3, momentum=None)  # cumulative average
        self.head = nn.Linear(3, 2)

    def forward(self, x):
        f = torch.relu(self.bn2(self.conv2(x)))                  # [B, 4, 6, 8]
        v = f.view(f.shape[0], 2, 2, 6, 8)                       # [B, 2, 2, 6, 8]
        v = torch.relu(self.bn3(self.conv3(v)))
        return self.head(v.mean((2, 3, 4)))                      # [B, 2]


def batches(steps: int = 2, frames: int = 2):
    g = torch.Generator().manual_seed(0)
    return [(3.0 * torch.randn(frames, 3, 6, 8, generator=g) + 1.5,
             torch.randn(frames, 2, generator=g)) for _ in range(steps)]


def run(out: Path) -> None:
    world = int(torch.os.environ.get("WORLD_SIZE", "1"))
    rank = 0
    torch.manual_seed(0)
    model = SmallNet()
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        from mononerd.models.sync_batchnorm import SyncBatchNorm, convert_sync_batchnorm

        dist.init_process_group("gloo")
        rank = dist.get_rank()
        keys = list(model.state_dict())
        convert_sync_batchnorm(model)
        assert isinstance(model.bn2, SyncBatchNorm) and isinstance(model.bn3, SyncBatchNorm)
        assert list(model.state_dict()) == keys
        net = DDP(model)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    record = []
    for x, t in batches():
        x, t = x[rank::world], t[rank::world]
        y = net(x)
        loss = ((y - t) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        record.append({
            "output": y.detach().clone(), "loss": loss.detach().clone(),
            "grads": {k: p.grad.clone() for k, p in model.named_parameters()},
            "buffers": {k: b.clone() for k, b in model.named_buffers()},
        })
        opt.step()
    model.eval()
    record.append({"eval_output": model(batches()[0][0]).detach()})
    torch.save(record, out / f"rank{rank}.pt")
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    run(Path(sys.argv[1]))
