"""Triton kernels of ``mononerd.ops.volume_render`` (math: ``volume_render.py``).

One program renders BLOCK pixels of one batch item, marching the D planes in
registers; the backward replays the ray from the far end (see the C++ header
``csrc/volume_render/volume_render.h`` for the recursion). Inputs must be
contiguous. Runs on CUDA tensors, or on CPU tensors under ``TRITON_INTERPRET=1``.

Offsets are int64 (the batch index is widened first, :func:`_plane`), so B K D H W may
exceed 2^31. D stays a compile-time constant (one compiled kernel per plane count; a
model uses one): with a runtime loop bound Triton's CPU interpreter, which the tests
use, fails under NumPy 2 (it converts the bound with ``int()`` of a 1-element array).
``tl.exp`` is Triton's fast exponential (``ex2.approx`` of ``x log2 e``): in float32
its relative error grows with |x|, up to about 4e-6 for the transmittance exp(-P) with
P < 87 (the cutoff), against ~1e-7 for an exactly rounded exp; kept, as the kernels
are bandwidth-bound, and within the float32 tolerance (1e-5) of the parity tests.
float64 uses libdevice's accurate exp, and so does the backward's dL/dbeta term, which
is formed in float64 for float32 inputs too (:func:`_laplace_dsigma_dbeta`).
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from mononerd.ops.triton import device_guard


@triton.jit
def _neg_expm1(x, u):
    """-(exp(x) - 1) given u = exp(x), accurate near 0 (Kahan: (u-1) x / log u)."""
    safe_u = tl.where((u == 1.0) | (u == 0.0), 2.0, u)
    kahan = (safe_u - 1.0) * x / tl.log(safe_u)
    small = tl.where(u == 1.0, x, kahan)
    return -tl.where(x < -0.5, u - 1.0, small)


@triton.jit
def _laplace(s, inv_beta):
    """sigma and d sigma/ds of the Laplace-CDF density."""
    e = tl.exp(tl.where(s > 0, -s, s) * inv_beta)
    half_e = 0.5 * e
    sigma = inv_beta * tl.where(s > 0, half_e, 1.0 - half_e)
    ce = inv_beta * half_e  # 0 where half_e is: never (inv_beta * inv_beta) x 0 = inf x 0
    return sigma, -inv_beta * ce


@triton.jit
def _laplace_dsigma_dbeta(s, inv_beta):
    """d sigma/d beta in float64 (s and inv_beta float64; as the C++ kernel's
    ``laplace_dsigma_dbeta``): every factor of the beta term, exp(-|s|/beta) included, is
    then accurate far below float32 rounding whether or not the compiler fuses multiply
    and add, and an exp(-|s|/beta) below float32's smallest normal keeps its precision.
    d sigma/d beta = -(sigma + s d sigma/ds) / beta: for s > 0 -(ce/beta) (1 - s/beta),
    factored; for s <= 0 -(1/beta - ce (1 + s/beta)) / beta, a sum of terms >= 0
    (ce = exp(-|s|/beta) / (2 beta) <= 1/(2 beta))."""
    ce = (0.5 * inv_beta) * tl.exp(tl.where(s > 0, -s, s) * inv_beta)
    inner = tl.where(s > 0, ce * (1.0 - s * inv_beta), inv_beta - ce * (1.0 + s * inv_beta))
    return -inner * inv_beta


@triton.jit
def _plane(b, c, n, d, D, HW):
    """Element offset of plane d of channel c of item b in a contiguous [B, n, D, HW]
    tensor, ((b n + c) D + d) HW, in int64 (b is int64: B K D H W may exceed 2^31)."""
    return ((b * n + c) * D + d) * HW


@triton.jit
def _pixel_block(rn_ptr, beta_ptr, HW, K, BK: tl.constexpr, BLOCK: tl.constexpr):
    """This program's pixels (BLOCK of batch item b, b as int64 so that every offset
    built from it is int64), their ray norms, 1/beta, channel masks."""
    pid = tl.program_id(0)
    b = tl.program_id(1).to(tl.int64)
    offs = pid * BLOCK + tl.arange(0, BLOCK)
    mask = offs < HW
    rn = tl.load(rn_ptr + b * HW + offs, mask=mask, other=0.0)
    inv_beta = 1.0 / tl.load(beta_ptr).to(rn.dtype)
    ch = tl.arange(0, BK)
    cmask = ch < K
    vmask = cmask[:, None] & mask[None, :]
    return pid, b, offs, mask, rn, inv_beta, ch, cmask, vmask


@triton.jit
def _vr_fwd_kernel(values_ptr, field_ptr, beta_ptr, t_ptr, rn_ptr, bgv_ptr, bgd_ptr,
                   out_v_ptr, out_d_ptr, out_o_ptr, out_w_ptr, kstop_ptr, pstop_ptr, neg_ptr,
                   HW, K, D: tl.constexpr, CUTOFF: tl.constexpr, SDF: tl.constexpr,
                   HAS_V: tl.constexpr, WRITE_W: tl.constexpr, BK: tl.constexpr,
                   BLOCK: tl.constexpr):
    pid, b, offs, mask, rn, inv_beta, ch, cmask, vmask = _pixel_block(rn_ptr, beta_ptr, HW, K,
                                                                     BK, BLOCK)
    trans = tl.full([BLOCK], 1.0, rn.dtype)
    opac = tl.zeros([BLOCK], rn.dtype)
    dep = tl.zeros([BLOCK], rn.dtype)
    acc = tl.zeros([BK, BLOCK], rn.dtype)
    # log-transmittance as a compensated sum P + Pc (TwoSum), no float64 needed
    P = tl.zeros([BLOCK], rn.dtype)
    Pc = tl.zeros([BLOCK], rn.dtype)
    pst = tl.zeros([BLOCK], rn.dtype)
    pst_lo = tl.zeros([BLOCK], rn.dtype)
    kst = tl.full([BLOCK], 0, tl.int32) + D
    neg = tl.zeros([BLOCK], tl.int32)  # a negative density (invalid input) was seen
    for d in range(0, D):
        t0 = tl.load(t_ptr + b * (D + 1) + d)
        t1 = tl.load(t_ptr + b * (D + 1) + d + 1)
        f = tl.load(field_ptr + _plane(b, 0, 1, d, D, HW) + offs, mask=mask, other=0.0)
        if SDF:
            sigma, _ = _laplace(f, inv_beta)
        else:
            sigma = f
            neg = neg | (f < 0).to(tl.int32)
        tau = sigma * ((t1 - t0) * rn)
        E = tl.exp(-tau)
        w = trans * _neg_expm1(-tau, E)
        opac += w
        dep += w * (0.5 * (t0 + t1))
        if WRITE_W:
            tl.store(out_w_ptr + _plane(b, 0, 1, d, D, HW) + offs, w, mask=mask)
        if HAS_V:
            v = tl.load(values_ptr + _plane(b, ch[:, None], K, d, D, HW) + offs[None, :],
                        mask=vmask, other=0.0)
            acc += w[None, :] * v
        Pn = P + tau
        bb = Pn - P
        err = (P - (Pn - bb)) + (tau - bb)
        # a NaN tau stops the ray as the cutoff does (P_k stays finite for the backward)
        cross = (kst == D) & ((Pn > CUTOFF) | (Pn != Pn))
        pst = tl.where(cross, P, pst)
        pst_lo = tl.where(cross, Pc, pst_lo)
        kst = tl.where(cross, d, kst)
        Pc += err
        P = Pn
        trans = trans * E
    bgd = tl.load(bgd_ptr + b)
    tl.store(out_d_ptr + b * HW + offs, dep + (1.0 - opac) * bgd, mask=mask)
    tl.store(out_o_ptr + b * HW + offs, opac, mask=mask)
    tl.store(kstop_ptr + b * HW + offs, kst, mask=mask)
    p_hi = tl.where(kst == D, P, pst).to(tl.float64)
    p_lo = tl.where(kst == D, Pc, pst_lo).to(tl.float64)
    tl.store(pstop_ptr + b * HW + offs, p_hi + p_lo, mask=mask)
    tl.store(neg_ptr + b * tl.num_programs(0) + pid, tl.max(neg, axis=0))
    if HAS_V:
        bgv = tl.load(bgv_ptr + ch, mask=cmask, other=0.0)
        res = acc + (1.0 - opac)[None, :] * bgv[:, None]
        tl.store(out_v_ptr + _plane(b, ch[:, None], K, 0, 1, HW) + offs[None, :], res, mask=vmask)


@triton.jit
def _vr_bwd_kernel(values_ptr, field_ptr, beta_ptr, t_ptr, rn_ptr, bgv_ptr, bgd_ptr,
                   kstop_ptr, pstop_ptr, gv_ptr, gd_ptr, go_ptr, gw_ptr,
                   grad_v_ptr, grad_f_ptr, grad_beta_ptr,
                   HW, K, D: tl.constexpr, SDF: tl.constexpr, HAS_V: tl.constexpr,
                   HAS_GV: tl.constexpr, HAS_GW: tl.constexpr, WRITE_GV: tl.constexpr,
                   BK: tl.constexpr, BLOCK: tl.constexpr):
    pid, b, offs, mask, rn, inv_beta, ch, cmask, vmask = _pixel_block(rn_ptr, beta_ptr, HW, K,
                                                                     BK, BLOCK)
    bgd = tl.load(bgd_ptr + b)
    g_d = tl.load(gd_ptr + b * HW + offs, mask=mask, other=0.0)
    g_d64 = g_d.to(tl.float64)
    g_ot = (tl.load(go_ptr + b * HW + offs, mask=mask, other=0.0).to(tl.float64)
            - g_d64 * bgd.to(tl.float64))
    g_v = tl.zeros([BK, BLOCK], rn.dtype)
    if HAS_GV:
        g_v = tl.load(gv_ptr + _plane(b, ch[:, None], K, 0, 1, HW) + offs[None, :], mask=vmask,
                      other=0.0)
        bgv = tl.load(bgv_ptr + ch, mask=cmask, other=0.0)
        g_ot -= tl.sum(g_v.to(tl.float64) * bgv.to(tl.float64)[:, None], axis=0)
    kst = tl.load(kstop_ptr + b * HW + offs, mask=mask, other=0)
    pstop = tl.load(pstop_ptr + b * HW + offs, mask=mask, other=0.0)
    run = pstop.to(rn.dtype)  # P_{k+1} as the pair run + run_lo
    run_lo = (pstop - run.to(tl.float64)).to(rn.dtype)
    # e_k, R_{k+1}, dL/dtau and dL/dsigma in float64, as in the C++ kernel: dL/dtau_k =
    # T_{k+1} (e_k - R_{k+1}) is a difference of close numbers, and dL/dbeta sums
    # dL/dsigma d sigma/d beta over every sample, terms of both signs: in float32 their
    # rounding (which also depends on multiply-add fusion), magnified, left dL/dbeta less
    # accurate than the float32 reference's on ill-conditioned cases.
    R = tl.zeros([BLOCK], tl.float64)
    # T_k behind the stop index: 0 after the cutoff, NaN after a NaN tau (as the
    # reference's weights and gradients are there)
    stopped = mask & (kst < D)
    f_stop = tl.load(field_ptr + _plane(b, 0, 1, kst, D, HW) + offs, mask=stopped, other=0.0)
    t0_stop = tl.load(t_ptr + b * (D + 1) + kst, mask=stopped, other=0.0)
    t1_stop = tl.load(t_ptr + b * (D + 1) + kst + 1, mask=stopped, other=0.0)
    if SDF:
        sigma_stop, _ = _laplace(f_stop, inv_beta)
    else:
        sigma_stop = f_stop
    tau_stop = sigma_stop * ((t1_stop - t0_stop) * rn)
    behind = tl.where(stopped & (tau_stop != tau_stop), float("nan"), 0.0).to(rn.dtype)
    t_next = tl.where(kst == D, tl.exp(-run) * (1.0 - run_lo), behind)  # T_D
    g_beta = tl.zeros([BLOCK], tl.float64)
    inv_beta64 = 1.0 / tl.load(beta_ptr).to(tl.float64)  # beta is exact in float64
    for i in range(0, D):
        d = D - 1 - i
        t0 = tl.load(t_ptr + b * (D + 1) + d)
        t1 = tl.load(t_ptr + b * (D + 1) + d + 1)
        e = g_ot + g_d64 * (0.5 * (t0 + t1)).to(tl.float64)
        if HAS_GW:
            e += tl.load(gw_ptr + _plane(b, 0, 1, d, D, HW) + offs, mask=mask,
                         other=0.0).to(tl.float64)
        if HAS_GV:
            v = tl.load(values_ptr + _plane(b, ch[:, None], K, d, D, HW) + offs[None, :],
                        mask=vmask, other=0.0)
            e += tl.sum(g_v.to(tl.float64) * v.to(tl.float64), axis=0)
        f = tl.load(field_ptr + _plane(b, 0, 1, d, D, HW) + offs, mask=mask, other=0.0)
        if SDF:
            sigma, dsds = _laplace(f, inv_beta)
        else:
            sigma = f
            dsds = tl.full([BLOCK], 1.0, rn.dtype)
        scale = (t1 - t0) * rn
        tau = sigma * scale
        E = tl.exp(-tau)
        alpha = _neg_expm1(-tau, E)
        active = d <= kst
        at_stop = d == kst
        s_hi = run - tau
        bb = s_hi - run
        err = (run - (s_hi - bb)) + (-tau - bb)
        p_hi = tl.where(at_stop, run, s_hi)
        p_lo = tl.where(at_stop, run_lo, run_lo + err)
        t_ex = tl.where(active, tl.exp(-tl.where(active, p_hi, 0.0)) * (1.0 - p_lo), behind)
        run = tl.where(active, p_hi, run)
        run_lo = tl.where(active, p_lo, run_lo)
        g_tau = t_next.to(tl.float64) * (e - R)
        R = alpha.to(tl.float64) * e + E.to(tl.float64) * R
        t_next = t_ex
        g_sigma = g_tau * scale.to(tl.float64)
        tl.store(grad_f_ptr + _plane(b, 0, 1, d, D, HW) + offs,
                 (g_sigma * dsds.to(tl.float64)).to(rn.dtype), mask=mask)
        if SDF:
            g_beta += g_sigma * _laplace_dsigma_dbeta(f.to(tl.float64), inv_beta64)
        if WRITE_GV:
            gvo = g_v * (t_ex * alpha)[None, :]
            tl.store(grad_v_ptr + _plane(b, ch[:, None], K, d, D, HW) + offs[None, :], gvo,
                     mask=vmask)
    nprog = tl.num_programs(0)
    tl.store(grad_beta_ptr + b * nprog + pid, tl.sum(tl.where(mask, g_beta, 0.0), axis=0))


def _block(hw: int) -> int:
    return 128 if hw >= 128 else max(16, triton.next_power_of_2(hw))


def forward(values, field, sdf_mode, beta, t, ray_norm, bg_value, bg_depth, return_weights,
            cutoff):
    """Launch the forward kernel; returns (values_out, depth, opacity, weights, kstop, pstop,
    negative): ``negative`` is an int32 tensor, nonzero where a program saw a negative
    density (density mode)."""
    B, D, H, W = field.shape
    K = values.shape[1] if values is not None else 0
    HW = H * W
    dev, dt = field.device, field.dtype
    out_v = torch.empty((B, K, H, W), device=dev, dtype=dt)
    depth = torch.empty((B, H, W), device=dev, dtype=dt)
    opacity = torch.empty((B, H, W), device=dev, dtype=dt)
    weights = torch.empty((B, D, H, W) if return_weights else (0,), device=dev, dtype=dt)
    kstop = torch.empty((B, H, W), device=dev, dtype=torch.int32)
    pstop = torch.empty((B, H, W), device=dev, dtype=torch.float64)
    if B * HW == 0:
        return (out_v, depth.zero_(), opacity.zero_(), weights, kstop.fill_(D), pstop.zero_(),
                torch.zeros(1, device=dev, dtype=torch.int32))
    BLOCK = _block(HW)
    grid = (triton.cdiv(HW, BLOCK), B)
    negative = torch.empty(grid[0] * B, device=dev, dtype=torch.int32)
    dummy = field
    with device_guard(field):
        _vr_fwd_kernel[grid](
            values if values is not None else dummy, field, beta, t, ray_norm,
            bg_value if K > 0 else dummy, bg_depth, out_v if K > 0 else dummy, depth, opacity,
            weights if return_weights else dummy, kstop, pstop, negative, HW, K, D,
            CUTOFF=cutoff, SDF=sdf_mode, HAS_V=K > 0, WRITE_W=return_weights,
            BK=max(1, triton.next_power_of_2(max(K, 1))), BLOCK=BLOCK)
    return out_v, depth, opacity, weights, kstop, pstop, negative


def backward(values, field, sdf_mode, beta, t, ray_norm, bg_value, bg_depth, kstop, pstop,
             g_values, g_depth, g_opacity, g_weights, need_values_grad):
    """Launch the backward kernel; returns (grad_values, grad_field, grad_beta)."""
    B, D, H, W = field.shape
    K = values.shape[1] if values is not None else 0
    HW = H * W
    dev, dt = field.device, field.dtype
    grad_f = torch.empty_like(field)
    write_gv = need_values_grad and K > 0
    grad_v = torch.empty((B, K, D, H, W) if write_gv else (0,), device=dev, dtype=dt)
    if B * HW == 0:
        return grad_v.zero_(), grad_f.zero_(), torch.zeros((), device=dev, dtype=dt)
    BLOCK = _block(HW)
    nprog = triton.cdiv(HW, BLOCK)
    partial = torch.empty((B * nprog,), device=dev, dtype=torch.float64)
    has_gv = g_values is not None and K > 0
    if write_gv and not has_gv:
        grad_v.zero_()
        write_gv = False
    dummy = field
    with device_guard(field):
        _vr_bwd_kernel[(nprog, B)](
            values if K > 0 else dummy, field, beta, t, ray_norm, bg_value if K > 0 else dummy,
            bg_depth, kstop, pstop, g_values if has_gv else dummy, g_depth, g_opacity,
            g_weights if g_weights is not None else dummy, grad_v if write_gv else dummy,
            grad_f, partial, HW, K, D, SDF=sdf_mode, HAS_V=K > 0, HAS_GV=has_gv,
            HAS_GW=g_weights is not None, WRITE_GV=write_gv,
            BK=max(1, triton.next_power_of_2(max(K, 1))), BLOCK=BLOCK)
    grad_beta = partial.sum().to(dt) if sdf_mode else torch.zeros((), device=dev, dtype=dt)
    return grad_v, grad_f, grad_beta
