"""The paper's learning-rate schedule (OpenPCDet / LIGA-Stereo ``adamw`` + warm-up).

Per iteration during the first ``warmup_epochs``: a cosine warm-up from
``lr / warmup_div`` to ``lr`` (OpenPCDet's ``CosineWarmupLR``); afterwards the
epoch-wise step decay ``lr * lr_decay ** (number of decay_epochs <= epoch)``,
never below ``lr_clip``. It is a pure function of the global step, so resuming
needs only the step (the scheduler's state dict holds it for completeness).
"""

from __future__ import annotations

import math

import torch

from mononerd.config import TrainConfig

__all__ = ["LRSchedule", "lr_at"]


def lr_at(step: int, steps_per_epoch: int, train: TrainConfig) -> float:
    """The learning rate of global step ``step`` (0-based)."""
    warmup = int(round(train.warmup_epochs * steps_per_epoch))
    if step < warmup:
        low = train.lr / train.warmup_div
        return low + (train.lr - low) * (1.0 - math.cos(math.pi * step / warmup)) / 2.0
    epoch = step // max(1, steps_per_epoch)
    factor = 1.0
    for e in train.decay_epochs:
        if epoch >= e:
            factor *= train.lr_decay
    return max(train.lr * factor, train.lr_clip)


class LRSchedule:
    """Sets the optimizer's learning rate for a global step (:func:`lr_at`)."""

    def __init__(self, optimizer: torch.optim.Optimizer, train: TrainConfig, steps_per_epoch: int):
        self.optimizer = optimizer
        self.train = train
        self.steps_per_epoch = steps_per_epoch
        self.step_num = 0

    def set_step(self, step: int) -> float:
        self.step_num = step
        lr = lr_at(step, self.steps_per_epoch, self.train)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        return lr

    def state_dict(self) -> dict:
        return {"step": self.step_num, "steps_per_epoch": self.steps_per_epoch}

    def load_state_dict(self, state: dict) -> None:
        if state.get("steps_per_epoch", self.steps_per_epoch) != self.steps_per_epoch:
            raise ValueError(
                f"the checkpoint was trained with {state['steps_per_epoch']} steps per epoch, "
                f"this run has {self.steps_per_epoch} (different data or batch size)"
            )
        self.set_step(int(state["step"]))
