"""The ops' cache of large CPU output buffers (mononerd/ops/_buffers.py)."""

from __future__ import annotations

import pytest
import torch

from mononerd.ops import VoxelGrid, _buffers, _ext, frustum_to_voxel

needs_cpp = pytest.mark.skipif(not _ext.backends()["cpp"], reason="C++ extension not built")


@pytest.fixture
def small_cache(monkeypatch):
    """Cache buffers from 1 KB on, starting empty."""
    monkeypatch.setattr(_buffers, "MIN_BYTES", 1024)
    monkeypatch.delenv("MONONERD_BUFFER_CACHE", raising=False)
    _buffers.release_buffers()
    yield
    _buffers.release_buffers()


def test_a_buffer_is_reused_only_when_no_tensor_uses_it(small_cache):
    a = _buffers.empty((4, 256), torch.float32)
    view = a[1:3]
    ptr = a.data_ptr()
    del a
    b = _buffers.empty((4, 256), torch.float32)  # the view still holds the first buffer
    assert b.data_ptr() != ptr
    del view
    c = _buffers.empty((4, 256), torch.float32)
    assert c.data_ptr() == ptr
    assert _buffers.held_bytes() == (2 * 4096, 0)
    del b
    assert _buffers.held_bytes() == (2 * 4096, 4096)


def test_saved_for_backward_keeps_the_buffer(small_cache):
    x = _buffers.empty((1024,), torch.float32).fill_(2.0).requires_grad_(True)
    y = (x * x).sum()  # autograd saves x
    ptr = x.data_ptr()
    del x
    z = _buffers.empty((1024,), torch.float32)
    assert z.data_ptr() != ptr
    del y  # the graph and its saved x go
    w = _buffers.empty((1024,), torch.float32)
    assert w.data_ptr() == ptr


def test_layouts_size_limit_and_switches(small_cache, monkeypatch):
    t = _buffers.empty((1, 3, 4, 5, 6), torch.float64, torch.channels_last_3d)
    assert t.shape == (1, 3, 4, 5, 6) and t.is_contiguous(memory_format=torch.channels_last_3d)
    assert t.data_ptr() % 4096 == 0
    small = _buffers.empty((10,), torch.float32)  # 40 bytes: torch.empty
    assert _buffers.held_bytes()[0] == t.numel() * 8
    del small
    with pytest.raises(ValueError, match="memory_format"):
        _buffers.empty((4, 256), torch.float32, torch.channels_last)
    monkeypatch.setenv("MONONERD_BUFFER_CACHE", "0")
    assert not _buffers.enabled()
    _buffers.empty((4, 256), torch.float32)
    assert _buffers.held_bytes()[0] == t.numel() * 8
    t.fill_(3.0)
    _buffers.release_buffers()
    assert _buffers.held_bytes() == (0, 0)
    assert torch.all(t == 3.0)  # a released buffer lives on while its tensor does
    assert _buffers.empty(t.shape, t.dtype, torch.channels_last_3d).data_ptr() != t.data_ptr()


def test_unused_buffers_kept_at_most_max_free(small_cache):
    for n in range(1, 2 * _buffers.MAX_FREE + 2):
        _buffers.empty((256 * n,), torch.float32)  # each dropped at once
    assert len(_buffers._buffers) == _buffers.MAX_FREE


@needs_cpp
def test_frustum_outputs_and_gradients_from_the_cache_stay_distinct(small_cache):
    """Outputs and gradients the caller keeps are never handed out again, and the
    results of repeated calls match those without the cache."""
    g = torch.Generator().manual_seed(0)
    f = torch.randn(1, 4, 6, 7, 9, generator=g)
    d = torch.randn(1, 1, 6, 7, 9, generator=g)
    proj = torch.tensor([[[20.0, 0, 4.0, 0.0], [0, 20.0, 3.0, 0.0], [0, 0, 1, 0.0]]])
    grid = VoxelGrid(x=(1.5, 9.5), y=(-3.0, 3.0), z=(-2.0, 1.5), voxel_size=(0.5, 0.4, 0.5))

    def call():
        fl, dl = f.clone().requires_grad_(True), d.clone().requires_grad_(True)
        out = frustum_to_voxel(fl, proj, (7.0, 9.0), (2.0, 8.0), grid, density=dl, backend="cpp")
        gf, gd = torch.autograd.grad(out, [fl, dl], torch.ones_like(out))
        return out, gf, gd

    first = call()
    second = call()
    ptrs = {t.data_ptr() for t in first + second}
    assert len(ptrs) == 6
    assert _buffers.held_bytes()[0] > 0
    for a, b in zip(first, second):
        assert torch.equal(a, b)
    kept = [t.clone() for t in first]
    del first
    third = call()  # may reuse the first call's buffers
    for a, b in zip(kept, third):
        assert torch.equal(a, b)
