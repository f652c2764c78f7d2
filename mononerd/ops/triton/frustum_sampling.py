"""Triton kernels of ``mononerd.ops.frustum_sampling`` (math: ``frustum_sampling.py`` and
``csrc/frustum_sampling/frustum_sampling.h``).

One program handles BLOCK items (voxels of the grid, or points) of one batch item:
it projects them (float64 coordinates, as the C++ kernel), builds the 8 trilinear
corners, and gathers all C channels in blocks of BC, in a ``tl.range`` loop that Triton
does not unroll (one copy of the 8-corner gather in the PTX, whatever the number of
blocks). Any input strides work (they are passed explicitly), so default and
channels-last-3d tensors need no copy.
The backward scatters with atomic adds (fast on a GPU, not bitwise reproducible;
the CPU backend is the deterministic one). Runs on CUDA tensors, or on CPU tensors
under ``TRITON_INTERPRET=1``.
"""

from __future__ import annotations

import os

import torch
import triton
import triton.language as tl

from mononerd.ops.triton import constant, device_guard


def _interpret() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


@triton.jit
def _tanh_sech2_f64(x):
    """tanh(x) and its derivative sech^2(x) in float64. With e = exp(-2|x|): tanh is an
    odd Taylor polynomial near 0, (1 - e) / (1 + e) elsewhere; sech^2 = 4 e / (1 + e)^2,
    accurate where the gate saturates (1 - tanh^2 of a rounded tanh cancels there)."""
    ax = tl.abs(x)
    x2 = x * x
    small = x * (1.0 + x2 * (-1.0 / 3.0 + x2 * (2.0 / 15.0 + x2 * (-17.0 / 315.0))))
    e = tl.exp(-2.0 * ax)
    big = (1.0 - e) / (1.0 + e)
    big = tl.where(x < 0, -big, big)
    q = 1.0 + e
    return tl.where(ax < 0.03, small, big), 4.0 * e / (q * q)


@triton.jit
def _coords(offs, valid, b, mats_ptr, pts_ptr, params_ptr, NX, NY, ps0, ps1, ps2, D, H, W,
            POINTS: tl.constexpr):
    """Frustum index coordinates of the items: (ok, d0, h0, w0, td, th, tw)."""
    ix = offs % NX
    iy = (offs // NX) % NY
    iz = offs // (NX * NY)
    if POINTS:
        p = pts_ptr + b.to(tl.int64) * ps0 + ix.to(tl.int64) * ps1
        x = tl.load(p, mask=valid, other=0.0).to(tl.float64)
        y = tl.load(p + ps2, mask=valid, other=0.0).to(tl.float64)
        z = tl.load(p + 2 * ps2, mask=valid, other=0.0).to(tl.float64)
    else:
        x = tl.load(params_ptr + 0) + ix.to(tl.float64) * tl.load(params_ptr + 3)
        y = tl.load(params_ptr + 1) + iy.to(tl.float64) * tl.load(params_ptr + 4)
        z = tl.load(params_ptr + 2) + iz.to(tl.float64) * tl.load(params_ptr + 5)
    q = mats_ptr + b * 16
    zc = tl.load(q + 12) * x + tl.load(q + 13) * y + tl.load(q + 14) * z + tl.load(q + 15)
    hz = tl.load(q + 8) * x + tl.load(q + 9) * y + tl.load(q + 10) * z + tl.load(q + 11)
    hu = tl.load(q + 0) * x + tl.load(q + 1) * y + tl.load(q + 2) * z + tl.load(q + 3)
    hv = tl.load(q + 4) * x + tl.load(q + 5) * y + tl.load(q + 6) * z + tl.load(q + 7)
    u = hu / hz
    v = hv / hz
    gx = u / tl.load(params_ptr + 6) * 2.0 - 1.0
    gy = v / tl.load(params_ptr + 7) * 2.0 - 1.0
    gz = (zc - tl.load(params_ptr + 8)) / tl.load(params_ptr + 9) * 2.0 - 1.0
    ok = valid & (zc > 0.0) & (gx - gx == 0.0) & (gy - gy == 0.0) & (gz - gz == 0.0)
    # params 10..15: D - 1, H - 1, W - 1, D + 1, H + 1, W + 1 (as float64)
    fw = ((gx + 1.0) * 0.5) * tl.load(params_ptr + 12)
    fh = ((gy + 1.0) * 0.5) * tl.load(params_ptr + 11)
    fd = ((gz + 1.0) * 0.5) * tl.load(params_ptr + 10)
    fw = tl.minimum(tl.maximum(tl.where(ok, fw, 0.0), -2.0), tl.load(params_ptr + 15))
    fh = tl.minimum(tl.maximum(tl.where(ok, fh, 0.0), -2.0), tl.load(params_ptr + 14))
    fd = tl.minimum(tl.maximum(tl.where(ok, fd, 0.0), -2.0), tl.load(params_ptr + 13))
    w0 = tl.floor(fw)
    h0 = tl.floor(fh)
    d0 = tl.floor(fd)
    return ok, d0.to(tl.int32), h0.to(tl.int32), w0.to(tl.int32), fd - d0, fh - h0, fw - w0


@triton.jit
def _corner(k: tl.constexpr, ok, d0, h0, w0, td, th, tw, D, H, W):
    """Corner k = 4a + 2b + c: in-bounds mask, clamped (d, h, w) and float64 weight."""
    dd = d0 + (k // 4)
    hh = h0 + ((k // 2) % 2)
    ww = w0 + (k % 2)
    inb = ok & (dd >= 0) & (dd < D) & (hh >= 0) & (hh < H) & (ww >= 0) & (ww < W)
    wd = td if (k // 4) == 1 else 1.0 - td
    wh = th if ((k // 2) % 2) == 1 else 1.0 - th
    wwt = tw if (k % 2) == 1 else 1.0 - tw
    dd = tl.minimum(tl.maximum(dd, 0), D - 1).to(tl.int64)
    hh = tl.minimum(tl.maximum(hh, 0), H - 1).to(tl.int64)
    ww = tl.minimum(tl.maximum(ww, 0), W - 1).to(tl.int64)
    return inb, dd, hh, ww, wd * wh * wwt


@triton.jit
def _gate(den_ptr, b, ok, d0, h0, w0, td, th, tw, D, H, W, ds0, ds2, ds3, ds4, dtype):
    sd = tl.zeros(ok.shape, dtype)
    for k in tl.static_range(8):
        inb, dd, hh, ww, wk = _corner(k, ok, d0, h0, w0, td, th, tw, D, H, W)
        v = tl.load(den_ptr + b.to(tl.int64) * ds0 + dd * ds2 + hh * ds3 + ww * ds4, mask=inb,
                    other=0.0)
        sd += wk.to(dtype) * v
    gate, dgate = _tanh_sech2_f64(sd.to(tl.float64))
    return gate.to(dtype), dgate.to(dtype)


@triton.jit
def _item_block(feat_ptr, den_ptr, mats_ptr, pts_ptr, params_ptr, N_ITEMS, NX, NY, D, H, W,
                ds0, ds2, ds3, ds4, ps0, ps1, ps2, POINTS: tl.constexpr, GATED: tl.constexpr,
                BLOCK: tl.constexpr):
    """This program's items (voxels or points) of batch item b: sampling coordinates,
    density gate and its derivative (1 and 0 when not gated) and voxel indices, shared
    by both kernels."""
    pid = tl.program_id(0)
    b = tl.program_id(1)
    offs = pid * BLOCK + tl.arange(0, BLOCK)
    valid = offs < N_ITEMS
    ok, d0, h0, w0, td, th, tw = _coords(offs, valid, b, mats_ptr, pts_ptr, params_ptr, NX, NY,
                                         ps0, ps1, ps2, D, H, W, POINTS)
    dtype = feat_ptr.dtype.element_ty
    if GATED:
        gate, dgate = _gate(den_ptr, b, ok, d0, h0, w0, td, th, tw, D, H, W, ds0, ds2, ds3, ds4,
                            dtype)
    else:
        gate = tl.full([BLOCK], 1.0, dtype)
        dgate = tl.zeros([BLOCK], dtype)
    ix = (offs % NX).to(tl.int64)
    iy = ((offs // NX) % NY).to(tl.int64)
    iz = (offs // (NX * NY)).to(tl.int64)
    return b, offs, valid, ok, d0, h0, w0, td, th, tw, gate, dgate, ix, iy, iz


@triton.jit
def _fs_fwd_kernel(feat_ptr, den_ptr, mats_ptr, pts_ptr, params_ptr, out_ptr,
                   N_ITEMS, NX, NY, C, D, H, W,
                   fs0, fs1, fs2, fs3, fs4, ds0, ds2, ds3, ds4, ps0, ps1, ps2,
                   os0, os1, os2, os3, os4,
                   POINTS: tl.constexpr, GATED: tl.constexpr, BLOCK: tl.constexpr,
                   BC: tl.constexpr, NCB: tl.constexpr):
    (b, offs, valid, ok, d0, h0, w0, td, th, tw, gate, dgate, ix, iy, iz) = _item_block(
        feat_ptr, den_ptr, mats_ptr, pts_ptr, params_ptr, N_ITEMS, NX, NY, D, H, W,
        ds0, ds2, ds3, ds4, ps0, ps1, ps2, POINTS, GATED, BLOCK)
    dtype = feat_ptr.dtype.element_ty
    obase = b.to(tl.int64) * os0 + iz * os2 + iy * os3 + ix * os4
    fbase = feat_ptr + b.to(tl.int64) * fs0
    for cb in tl.range(0, NCB, disable_licm=True):  # a loop, not NCB copies of the gather
        cc = cb * BC + tl.arange(0, BC)
        cm = cc < C
        acc = tl.zeros([BLOCK, BC], dtype)
        for k in tl.static_range(8):
            inb, dd, hh, ww, wk = _corner(k, ok, d0, h0, w0, td, th, tw, D, H, W)
            off = dd * fs2 + hh * fs3 + ww * fs4
            v = tl.load(fbase + off[:, None] + cc[None, :].to(tl.int64) * fs1,
                        mask=inb[:, None] & cm[None, :], other=0.0)
            acc += wk.to(dtype)[:, None] * v
        res = tl.where(ok[:, None], acc * gate[:, None], 0.0)
        tl.store(out_ptr + obase[:, None] + cc[None, :].to(tl.int64) * os1, res,
                 mask=valid[:, None] & cm[None, :])


@triton.jit
def _fs_bwd_kernel(feat_ptr, den_ptr, mats_ptr, pts_ptr, params_ptr, g_ptr, gf_ptr, gd_ptr,
                   N_ITEMS, NX, NY, C, D, H, W,
                   fs0, fs1, fs2, fs3, fs4, ds0, ds2, ds3, ds4, ps0, ps1, ps2,
                   gs0, gs1, gs2, gs3, gs4, qs0, qs1, qs2, qs3, qs4, es0, es2, es3, es4,
                   POINTS: tl.constexpr, GATED: tl.constexpr, NEED_F: tl.constexpr,
                   NEED_D: tl.constexpr, BLOCK: tl.constexpr, BC: tl.constexpr,
                   NCB: tl.constexpr):
    (b, offs, valid, ok, d0, h0, w0, td, th, tw, gate, dgate, ix, iy, iz) = _item_block(
        feat_ptr, den_ptr, mats_ptr, pts_ptr, params_ptr, N_ITEMS, NX, NY, D, H, W,
        ds0, ds2, ds3, ds4, ps0, ps1, ps2, POINTS, GATED, BLOCK)
    dtype = feat_ptr.dtype.element_ty
    gbase = b.to(tl.int64) * gs0 + iz * gs2 + iy * gs3 + ix * gs4
    fbase = feat_ptr + b.to(tl.int64) * fs0
    dot = tl.zeros([BLOCK], dtype)
    for cb in tl.range(0, NCB, disable_licm=True):
        cc = cb * BC + tl.arange(0, BC)
        cm = cc < C
        gm = ok[:, None] & cm[None, :]
        g = tl.load(g_ptr + gbase[:, None] + cc[None, :].to(tl.int64) * gs1, mask=gm, other=0.0)
        if NEED_D:
            sf = tl.zeros([BLOCK, BC], dtype)
            for k in tl.static_range(8):
                inb, dd, hh, ww, wk = _corner(k, ok, d0, h0, w0, td, th, tw, D, H, W)
                off = dd * fs2 + hh * fs3 + ww * fs4
                v = tl.load(fbase + off[:, None] + cc[None, :].to(tl.int64) * fs1,
                            mask=inb[:, None] & cm[None, :], other=0.0)
                sf += wk.to(dtype)[:, None] * v
            dot += tl.sum(g * sf, axis=1)
        if NEED_F:
            gv = g * gate[:, None]
            for k in tl.static_range(8):
                inb, dd, hh, ww, wk = _corner(k, ok, d0, h0, w0, td, th, tw, D, H, W)
                off = b.to(tl.int64) * qs0 + dd * qs2 + hh * qs3 + ww * qs4
                tl.atomic_add(gf_ptr + off[:, None] + cc[None, :].to(tl.int64) * qs1,
                              wk.to(dtype)[:, None] * gv, mask=inb[:, None] & cm[None, :],
                              sem="relaxed")
    if NEED_D:
        coef = dot * dgate
        for k in tl.static_range(8):
            inb, dd, hh, ww, wk = _corner(k, ok, d0, h0, w0, td, th, tw, D, H, W)
            off = b.to(tl.int64) * es0 + dd * es2 + hh * es3 + ww * es4
            tl.atomic_add(gd_ptr + off, wk.to(dtype) * coef, mask=inb, sem="relaxed")


def _params(features, origin, step, image_size, depth_range) -> torch.Tensor:
    """float64 scalars of the kernels (Triton would pass Python floats as float32), uploaded
    once per value (:func:`mononerd.ops.triton.constant`)."""
    h_img, w_img = image_size
    z_first, z_last = depth_range
    D, H, W = features.shape[2:]
    vals = (list(origin) + list(step) + [w_img - 1.0, h_img - 1.0, z_first, z_last - z_first]
            + [D - 1.0, H - 1.0, W - 1.0, D + 1.0, H + 1.0, W + 1.0])
    return constant(vals, torch.float64, features.device)


def _launch_shape(features, points, out_shape):
    B, C = features.shape[:2]
    NZ, NY, NX = out_shape[2:]
    n_items = NZ * NY * NX
    # The interpreter pays per program and per op, not per element: few big programs.
    # On the GPU 64 items a program, 32 with more than one channel block: the compiler
    # keeps the 8 corners' indices and weights in registers across the channel loop,
    # and at 64 items the backward with C = 64 would spill (checked for sm_90 by
    # mononerd.benchmarks.triton_compile).
    if _interpret():
        block = min(1024, max(16, triton.next_power_of_2(n_items)))
    else:
        block = 64 if C <= 32 else 32
    bc = min(32, triton.next_power_of_2(C))
    return B, C, NX, NY, n_items, block, bc, triton.cdiv(C, bc)


def _common_args(features, density, points):
    fs = features.stride()
    ds = density.stride() if density is not None else (0,) * 5
    ps = points.stride() if points is not None else (0, 0, 0)
    D, H, W = features.shape[2:]
    return fs, ds, ps, D, H, W


def forward(features, density, mats, points, origin, step, image_size, depth_range, out):
    """Fill ``out`` [B, C, NZ, NY, NX] (points: [B, C, 1, 1, N])."""
    B, C, NX, NY, n_items, block, bc, ncb = _launch_shape(features, points, out.shape)
    if n_items == 0 or B == 0:
        return out
    fs, ds, ps, D, H, W = _common_args(features, density, points)
    params = _params(features, origin, step, image_size, depth_range)
    dummy = features
    with device_guard(features):
        _fs_fwd_kernel[(triton.cdiv(n_items, block), B)](
            features, density if density is not None else dummy, mats,
            points if points is not None else dummy, params, out,
            n_items, NX, NY, C, D, H, W, fs[0], fs[1], fs[2], fs[3], fs[4],
            ds[0], ds[2], ds[3], ds[4], ps[0], ps[1], ps[2], *out.stride(),
            POINTS=points is not None, GATED=density is not None, BLOCK=block, BC=bc, NCB=ncb)
    return out


def backward(g_out, features, density, mats, points, origin, step, image_size, depth_range,
             grad_features, grad_density):
    """Accumulate into the zeroed ``grad_features`` / ``grad_density`` (either may be None)."""
    B, C, NX, NY, n_items, block, bc, ncb = _launch_shape(features, points, g_out.shape)
    if n_items == 0 or B == 0:
        return
    fs, ds, ps, D, H, W = _common_args(features, density, points)
    params = _params(features, origin, step, image_size, depth_range)
    dummy = features
    qs = grad_features.stride() if grad_features is not None else (0,) * 5
    es = grad_density.stride() if grad_density is not None else (0,) * 5
    with device_guard(features):
        _fs_bwd_kernel[(triton.cdiv(n_items, block), B)](
            features, density if density is not None else dummy, mats,
            points if points is not None else dummy, params, g_out,
            grad_features if grad_features is not None else dummy,
            grad_density if grad_density is not None else dummy,
            n_items, NX, NY, C, D, H, W, fs[0], fs[1], fs[2], fs[3], fs[4],
            ds[0], ds[2], ds[3], ds[4], ps[0], ps[1], ps[2], *g_out.stride(), *qs,
            es[0], es[2], es[3], es[4],
            POINTS=points is not None, GATED=density is not None,
            NEED_F=grad_features is not None, NEED_D=grad_density is not None,
            BLOCK=block, BC=bc, NCB=ncb, num_warps=8)
