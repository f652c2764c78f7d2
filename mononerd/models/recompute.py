"""Activation recomputation (``model.recompute``): trade one extra forward of a part of
the network for not keeping its activations until the backward.

:func:`recomputed` runs ``module(*args)`` under :func:`torch.utils.checkpoint.checkpoint`
(non-reentrant): the forward keeps only the inputs, the backward runs the module again
to rebuild what its gradient needs. The second run must not count as a second training
forward, so during it the BatchNorm layers of ``module`` leave their running statistics
and batch counters as they are: the model's outputs, gradients and buffers are those of
the plain forward (tested in ``tests/models/test_representation.py``).
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

__all__ = ["frozen_norm_statistics", "recomputed"]


@contextlib.contextmanager
def frozen_norm_statistics(module: nn.Module) -> Iterator[None]:
    """Within the block the BatchNorm layers of ``module`` normalise with the batch
    statistics as in training but do not update ``running_mean`` / ``running_var`` /
    ``num_batches_tracked``."""
    saved = []
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats:
            saved.append((m, m.momentum, m.num_batches_tracked.clone()))
            m.momentum = 0.0
    try:
        yield
    finally:
        for m, momentum, count in saved:
            m.momentum = momentum
            m.num_batches_tracked.copy_(count)


def recomputed(module: nn.Module, *args: Tensor) -> Tensor:
    """``module(*args)``, its activations recomputed in the backward when gradients are
    being recorded (plain call otherwise)."""
    if not torch.is_grad_enabled():
        return module(*args)
    calls = [0]

    def run(*inputs):
        calls[0] += 1
        if calls[0] == 1:
            return module(*inputs)
        with frozen_norm_statistics(module):
            return module(*inputs)

    return checkpoint(run, *args, use_reentrant=False)
