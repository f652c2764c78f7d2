"""Batch norm with statistics over all the ranks of a process group (SyncBN), on any device.

``torch.nn.SyncBatchNorm`` runs on CUDA only; DDP on the CPU (gloo) needs this one.
:class:`SyncBatchNorm` normalises a ``[B, C, *]`` input with the mean and variance of
the channel over the samples of **every** rank (the authors train with ``--sync_bn``:
the statistics of a step are those of its 4 frames, one per GPU):

- forward: each rank computes its count ``n_r``, channel means ``m_r`` and biased
  variances ``v_r`` (``torch.var_mean``); they are all-gathered (float64) and combined:
  ``N = sum n_r``, ``mean = sum n_r m_r / N``, ``var = sum n_r (v_r + (m_r - mean)^2) / N``;
  ``y = (x - mean) / sqrt(var + eps) * weight + bias``.
- backward: with ``xhat = (x - mean) / sqrt(var + eps)``, the channel sums
  ``sum dy`` and ``sum dy * xhat`` are all-reduced (summed over the ranks) and
  ``dx = weight / sqrt(var + eps) * (dy - sum_all dy / N - xhat * sum_all(dy xhat) / N)``,
  the gradient of the sum of all ranks' losses through the shared statistics.
  ``dweight = sum dy * xhat`` and ``dbias = sum dy`` are the rank's own sums (DDP
  averages them over the ranks like every other parameter gradient).
- running statistics as BatchNorm's: ``running = (1 - f) running + f stat`` with
  ``f = momentum`` (or ``1 / num_batches_tracked`` when ``momentum`` is None) and the
  unbiased variance ``var * N / (N - 1)`` of the global count.

With no process group, one rank, in eval mode (running statistics) or when not
training, the forward is exactly ``nn.BatchNorm``'s (``F.batch_norm``).
:func:`convert_sync_batchnorm` swaps the ``BatchNorm1d/2d/3d`` modules of a model in
place for :class:`SyncBatchNorm` sharing their parameter and buffer tensors, so the
state-dict keys and an optimizer built before the swap stay valid.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.distributed as dist
from torch import Tensor, nn

__all__ = ["SyncBatchNorm", "convert_sync_batchnorm"]


def _reduce_dims(x: Tensor) -> list[int]:
    return [0] + list(range(2, x.dim()))


def _channel_view(t: Tensor, x: Tensor) -> Tensor:
    return t.view(1, -1, *([1] * (x.dim() - 2)))


class _SyncBatchNormFn(torch.autograd.Function):
    """``(x - mean) * invstd * weight + bias`` with ``mean`` / ``invstd`` the global
    statistics of ``x`` (computed by the caller); the backward all-reduces the two
    channel sums it needs over ``group``."""

    @staticmethod
    def forward(ctx, x, weight, bias, mean, invstd, count, group):
        xhat = (x - _channel_view(mean, x)) * _channel_view(invstd, x)
        y = xhat * _channel_view(weight, x) + _channel_view(bias, x) if weight is not None else xhat
        ctx.save_for_backward(x, weight, mean, invstd)
        ctx.count, ctx.group = count, group
        return y

    @staticmethod
    def backward(ctx, dy):
        x, weight, mean, invstd = ctx.saved_tensors
        dims = _reduce_dims(x)
        xhat = (x - _channel_view(mean, x)) * _channel_view(invstd, x)
        sum_dy = dy.sum(dims)
        sum_dy_xhat = (dy * xhat).sum(dims)
        both = torch.cat([sum_dy, sum_dy_xhat])
        dist.all_reduce(both, group=ctx.group)  # every rank runs it, needed or not
        g_dy, g_dy_xhat = both.chunk(2)
        dx = None
        if ctx.needs_input_grad[0]:
            scale = invstd if weight is None else weight * invstd
            mean_dy = _channel_view(g_dy / ctx.count, x)
            mean_dy_xhat = _channel_view(g_dy_xhat / ctx.count, x)
            dx = _channel_view(scale, x) * (dy - mean_dy - xhat * mean_dy_xhat)
        dw = sum_dy_xhat if weight is not None and ctx.needs_input_grad[1] else None
        db = sum_dy if weight is not None and ctx.needs_input_grad[2] else None
        return dx, dw, db, None, None, None, None


class SyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm over the samples of all ranks of ``process_group`` (default: the
    world) in training; see the module docs. Input ``[B, C]``, ``[B, C, L]``,
    ``[B, C, H, W]`` or ``[B, C, D, H, W]``; same parameters and buffers as
    ``nn.BatchNorm*d``."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: Optional[float] = 0.1,
                 affine: bool = True, track_running_stats: bool = True, process_group=None,
                 device=None, dtype=None):
        super().__init__(num_features, eps, momentum, affine, track_running_stats,
                         device=device, dtype=dtype)
        self.process_group = process_group

    def _check_input_dim(self, x: Tensor) -> None:
        if x.dim() < 2 or x.dim() > 5:
            raise ValueError(f"SyncBatchNorm: expected a 2D to 5D input [B, C, ...], "
                             f"got {x.dim()}D {tuple(x.shape)}")

    def _world(self) -> int:
        if not (dist.is_available() and dist.is_initialized()):
            return 1
        return dist.get_world_size(self.process_group)

    def forward(self, x: Tensor) -> Tensor:
        self._check_input_dim(x)
        if x.shape[1] != self.num_features:
            raise ValueError(f"SyncBatchNorm: expected {self.num_features} channels, got "
                             f"{x.shape[1]} ({tuple(x.shape)})")
        world = self._world()
        if not self.training or world == 1:
            return super().forward(x)
        factor = 0.0
        if self.track_running_stats:
            self.num_batches_tracked.add_(1)
            factor = (1.0 / float(self.num_batches_tracked) if self.momentum is None
                      else self.momentum)  # fmt: skip
        mean, var, count = self._global_stats(x, world)
        if count <= 1:
            raise ValueError(f"SyncBatchNorm: expected more than 1 value per channel over "
                             f"all ranks in training, got {count} (input {tuple(x.shape)})")
        if self.track_running_stats:
            with torch.no_grad():
                unbiased = var * (count / (count - 1))
                self.running_mean.mul_(1 - factor).add_(factor * mean.to(self.running_mean))
                self.running_var.mul_(1 - factor).add_(factor * unbiased.to(self.running_var))
        invstd = torch.rsqrt(var + self.eps).to(x.dtype)
        return _SyncBatchNormFn.apply(x, self.weight, self.bias, mean.to(x.dtype), invstd,
                                      float(count), self.process_group)  # fmt: skip

    def _global_stats(self, x: Tensor, world: int) -> tuple[Tensor, Tensor, int]:
        """Mean and biased variance [C] (float64) of the channels over all ranks, and
        the global count of values per channel."""
        C = x.shape[1]
        n = x.numel() // C
        with torch.no_grad():
            if n:
                v, m = torch.var_mean(x.detach(), _reduce_dims(x), correction=0)
            else:
                v = m = x.new_zeros(C)
            mine = torch.cat([m.new_full((1,), float(n)), m, v]).to(torch.float64)
            every = [torch.empty_like(mine) for _ in range(world)]
            dist.all_gather(every, mine, group=self.process_group)
            stats = torch.stack(every)  # [W, 1 + 2C]
            counts, means, vars_ = stats[:, :1], stats[:, 1:C + 1], stats[:, C + 1:]
            total = counts.sum()
            mean = (counts * means).sum(0) / total.clamp(min=1)
            var = (counts * (vars_ + (means - mean) ** 2)).sum(0) / total.clamp(min=1)
        return mean, var, int(total.item())


def convert_sync_batchnorm(module: nn.Module, process_group=None) -> nn.Module:
    """Swap every ``nn.BatchNorm1d/2d/3d`` in ``module`` (and ``module`` itself if it is
    one) for a :class:`SyncBatchNorm` holding the same parameter and buffer tensors and
    settings, in place; returns the (possibly new) top module. State-dict keys are
    unchanged."""
    kinds = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)
    if type(module) in kinds:
        bn = module
        new = SyncBatchNorm(bn.num_features, bn.eps, bn.momentum, bn.affine,
                            bn.track_running_stats, process_group)  # fmt: skip
        for name in ("weight", "bias"):
            setattr(new, name, getattr(bn, name))  # the same Parameter objects (or None)
        for name in ("running_mean", "running_var", "num_batches_tracked"):
            new._buffers[name] = bn._buffers.get(name)
        new.train(bn.training)
        return new
    for name, child in list(module.named_children()):
        swapped = convert_sync_batchnorm(child, process_group)
        if swapped is not child:
            setattr(module, name, swapped)
    return module
