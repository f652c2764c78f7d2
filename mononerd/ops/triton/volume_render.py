"""Triton kernels of ``mononerd.ops.volume_render`` (math: ``volume_render.py``).

Layout: one thread per pixel, each pixel's K channels in that thread's registers (K is
a compile-time constant; channel sums and broadcasts never leave the thread), one
program per BLOCK pixels of one batch item. The forward marches the D planes front to
back; the backward replays the ray from the far end (the recursion is in the C++
header ``csrc/volume_render/volume_render.h``). Neither loop has a barrier or a shared
memory round trip.

Prefetch: a ray is a chain of dependent steps, so a thread that loaded one plane at a
time would keep one plane's loads in flight and wait a memory latency per plane. The
loop body is unrolled over PF planes, each with its own slot of a register ring: slot j
is consumed by plane d + j and refilled with plane d + j + PF right after the plane's
last use of it, so PF planes' loads (PF x (K + 3) per thread in the forward: field, t[d],
t[d + 1], K values) are in flight while a plane computes. The refill goes into the
registers the slot held: refilled before the slot's last use, both would be live and
the compiler would rotate them with register moves at the loop's end, each of which
waits for its load (``mononerd.benchmarks.triton_compile`` counts such waits). PF is
chosen per call to keep about ``IN_FLIGHT_BYTES`` of loads in flight per thread
(:func:`_prefetch`).

D is a runtime argument (one compiled kernel serves every plane count); the plane loops
are ``while`` loops because Triton's CPU interpreter, which the tests use, cannot take a
runtime bound in ``range`` under NumPy 2 (it converts it with ``int()`` of a 1-element
array). Offsets are int64 (the batch index is widened first, :func:`_plane`), so
B K D H W may exceed 2^31. Inputs must be contiguous. Runs on CUDA tensors, or on CPU
tensors under ``TRITON_INTERPRET=1``.

``tl.exp`` is Triton's fast exponential (``ex2.approx`` of ``x log2 e``): in float32 its
relative error grows with |x|, up to about 4e-6 for the transmittance exp(-P) with
P < 87 (the cutoff), against ~1e-7 for an exactly rounded exp; kept, as the kernels are
bandwidth-bound, and within the float32 tolerance (1e-5) of the parity tests. float64
uses libdevice's accurate exp, and so does the backward's dL/dbeta term, which is formed
in float64 for float32 inputs too (:func:`_laplace_dsigma_dbeta`).
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from mononerd.ops.triton import device_guard

# Bytes of loads a thread keeps in flight (PF planes of its loads per plane), and the
# most planes in flight; see _prefetch.
IN_FLIGHT_BYTES = 128
MAX_PF = 8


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
def _pixel_block(rn_ptr, beta_ptr, HW, BLOCK: tl.constexpr):
    """This program's pixels (BLOCK of batch item b, b as int64 so that every offset
    built from it is int64), their ray norms and 1/beta."""
    pid = tl.program_id(0)
    b = tl.program_id(1).to(tl.int64)
    offs = pid * BLOCK + tl.arange(0, BLOCK)
    mask = offs < HW
    rn = tl.load(rn_ptr + b * HW + offs, mask=mask, other=0.0)
    inv_beta = 1.0 / tl.load(beta_ptr).to(rn.dtype)
    return pid, b, offs, mask, rn, inv_beta


@triton.jit
def _load_channels(ptr, b, d, offs, m, D, HW, K: tl.constexpr):
    """Plane d of the K channels of a [B, K, D, HW] tensor at this program's pixels, as a
    tuple of K vectors (zeros where ``m`` is false)."""
    v = ()
    for c in tl.static_range(K):
        v = v + (tl.load(ptr + _plane(b, c, K, d, D, HW) + offs, mask=m, other=0.0),)
    return v


@triton.jit
def _store_channels(ptr, v, b, d, offs, m, D, HW, K: tl.constexpr):
    for c in tl.static_range(K):
        tl.store(ptr + _plane(b, c, K, d, D, HW) + offs, v[c], mask=m)


@triton.jit
def _fwd_slot(values_ptr, field_ptr, t_ptr, b, d, offs, mask, D, HW, K: tl.constexpr):
    """What the forward reads for plane d: (field, values tuple, t[d], t[d + 1]); zeros
    for a plane past D."""
    m = mask & (d < D)
    f = tl.load(field_ptr + _plane(b, 0, 1, d, D, HW) + offs, mask=m, other=0.0)
    t0 = tl.load(t_ptr + b * (D + 1) + d, mask=d < D, other=0.0)
    t1 = tl.load(t_ptr + b * (D + 1) + d + 1, mask=d < D, other=0.0)
    return f, _load_channels(values_ptr, b, d, offs, m, D, HW, K), t0, t1


@triton.jit
def _vr_fwd_kernel(values_ptr, field_ptr, beta_ptr, t_ptr, rn_ptr, bgv_ptr, bgd_ptr,
                   out_v_ptr, out_d_ptr, out_o_ptr, out_w_ptr, kstop_ptr, pstop_ptr, neg_ptr,
                   HW, D, K: tl.constexpr, CUTOFF: tl.constexpr, SDF: tl.constexpr,
                   WRITE_W: tl.constexpr, PF: tl.constexpr, BLOCK: tl.constexpr):
    pid, b, offs, mask, rn, inv_beta = _pixel_block(rn_ptr, beta_ptr, HW, BLOCK)
    dt = rn.dtype
    trans = tl.full([BLOCK], 1.0, dt)
    opac = tl.zeros([BLOCK], dt)
    dep = tl.zeros([BLOCK], dt)
    acc = ()
    for _c in tl.static_range(K):
        acc = acc + (tl.zeros([BLOCK], dt),)
    # log-transmittance as a compensated sum P + Pc (TwoSum), no float64 needed
    P = tl.zeros([BLOCK], dt)
    Pc = tl.zeros([BLOCK], dt)
    pst = tl.zeros([BLOCK], dt)
    pst_lo = tl.zeros([BLOCK], dt)
    kst = tl.full([BLOCK], 0, tl.int32) + D
    neg = tl.zeros([BLOCK], tl.int32)  # a negative density (invalid input) was seen
    ring = ()
    for j in tl.static_range(PF):
        ring = ring + (_fwd_slot(values_ptr, field_ptr, t_ptr, b, j, offs, mask, D, HW, K),)
    d0 = 0
    while d0 < D:
        for j in tl.static_range(PF):
            d = d0 + j
            f, v, t0, t1 = ring[j]
            if SDF:
                sigma, _ = _laplace(f, inv_beta)
            else:
                sigma = f
                neg = neg | (f < 0).to(tl.int32)
            # tau = 0 past D leaves every sum below as it is
            tau = tl.where(d < D, sigma * ((t1 - t0) * rn), 0.0)
            E = tl.exp(-tau)
            w = trans * _neg_expm1(-tau, E)
            opac += w
            dep += w * (0.5 * (t0 + t1))
            if WRITE_W:
                tl.store(out_w_ptr + _plane(b, 0, 1, d, D, HW) + offs, w, mask=mask & (d < D))
            new_acc = ()
            for c in tl.static_range(K):
                new_acc = new_acc + (acc[c] + w * v[c],)
            acc = new_acc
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
            # refilled after the plane's last use of the slot: the load can then go to the
            # registers the slot held (no move at the loop's end, which would wait for it)
            ring = ring[:j] + (_fwd_slot(values_ptr, field_ptr, t_ptr, b, d + PF, offs, mask,
                                         D, HW, K),) + ring[j + 1:]
        d0 += PF
    bgd = tl.load(bgd_ptr + b)
    tl.store(out_d_ptr + b * HW + offs, dep + (1.0 - opac) * bgd, mask=mask)
    tl.store(out_o_ptr + b * HW + offs, opac, mask=mask)
    tl.store(kstop_ptr + b * HW + offs, kst, mask=mask)
    p_hi = tl.where(kst == D, P, pst).to(tl.float64)
    p_lo = tl.where(kst == D, Pc, pst_lo).to(tl.float64)
    tl.store(pstop_ptr + b * HW + offs, p_hi + p_lo, mask=mask)
    tl.store(neg_ptr + b * tl.num_programs(0) + pid, tl.max(neg, axis=0))
    for c in tl.static_range(K):
        res = acc[c] + (1.0 - opac) * tl.load(bgv_ptr + c)
        tl.store(out_v_ptr + _plane(b, c, K, 0, 1, HW) + offs, res, mask=mask)


@triton.jit
def _bwd_slot(values_ptr, field_ptr, t_ptr, gw_ptr, b, d, offs, mask, D, HW,
              K: tl.constexpr, HAS_GW: tl.constexpr):
    """What the backward reads for plane d: (field, t[d], t[d + 1], dL/dw, values tuple);
    zeros for a plane before 0. The values are read only when K > 0 (there is a values
    gradient)."""
    m = mask & (d >= 0)
    f = tl.load(field_ptr + _plane(b, 0, 1, d, D, HW) + offs, mask=m, other=0.0)
    t0 = tl.load(t_ptr + b * (D + 1) + d, mask=d >= 0, other=0.0)
    t1 = tl.load(t_ptr + b * (D + 1) + d + 1, mask=d >= 0, other=0.0)
    if HAS_GW:
        gw = tl.load(gw_ptr + _plane(b, 0, 1, d, D, HW) + offs, mask=m, other=0.0)
    else:
        gw = f
    return f, t0, t1, gw, _load_channels(values_ptr, b, d, offs, m, D, HW, K)


@triton.jit
def _vr_bwd_kernel(values_ptr, field_ptr, beta_ptr, t_ptr, rn_ptr, bgv_ptr, bgd_ptr,
                   kstop_ptr, pstop_ptr, gv_ptr, gd_ptr, go_ptr, gw_ptr,
                   grad_v_ptr, grad_f_ptr, grad_beta_ptr, HW, D,
                   K: tl.constexpr, SDF: tl.constexpr, HAS_GW: tl.constexpr,
                   WRITE_GV: tl.constexpr, PF: tl.constexpr, BLOCK: tl.constexpr):
    """K is the channel count when there is a values gradient (dL/d out_values), else 0:
    the values enter dL/dw only through it."""
    pid, b, offs, mask, rn, inv_beta = _pixel_block(rn_ptr, beta_ptr, HW, BLOCK)
    dt = rn.dtype
    bgd = tl.load(bgd_ptr + b)
    g_d = tl.load(gd_ptr + b * HW + offs, mask=mask, other=0.0)
    g_d64 = g_d.to(tl.float64)
    g_ot = (tl.load(go_ptr + b * HW + offs, mask=mask, other=0.0).to(tl.float64)
            - g_d64 * bgd.to(tl.float64))
    g_v = _load_channels(gv_ptr, b, 0, offs, mask, 1, HW, K)
    for c in tl.static_range(K):
        g_ot -= g_v[c].to(tl.float64) * tl.load(bgv_ptr + c).to(tl.float64)
    kst = tl.load(kstop_ptr + b * HW + offs, mask=mask, other=0)
    pstop = tl.load(pstop_ptr + b * HW + offs, mask=mask, other=0.0)
    run = pstop.to(dt)  # P_{k+1} as the pair run + run_lo
    run_lo = (pstop - run.to(tl.float64)).to(dt)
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
    behind = tl.where(stopped & (tau_stop != tau_stop), float("nan"), 0.0).to(dt)
    t_next = tl.where(kst == D, tl.exp(-run) * (1.0 - run_lo), behind)  # T_D
    g_beta = tl.zeros([BLOCK], tl.float64)
    inv_beta64 = 1.0 / tl.load(beta_ptr).to(tl.float64)  # beta is exact in float64
    ring = ()
    for j in tl.static_range(PF):
        ring = ring + (_bwd_slot(values_ptr, field_ptr, t_ptr, gw_ptr, b, D - 1 - j, offs,
                                 mask, D, HW, K, HAS_GW),)
    i0 = 0
    while i0 < D:
        for j in tl.static_range(PF):
            d = D - 1 - (i0 + j)
            f, t0, t1, gw, v = ring[j]
            e = g_ot + g_d64 * (0.5 * (t0 + t1)).to(tl.float64)
            if HAS_GW:
                e += gw.to(tl.float64)
            for c in tl.static_range(K):
                e += g_v[c].to(tl.float64) * v[c].to(tl.float64)
            if SDF:
                sigma, dsds = _laplace(f, inv_beta)
            else:
                sigma = f
                dsds = tl.full([BLOCK], 1.0, dt)
            scale = tl.where(d >= 0, (t1 - t0) * rn, 0.0)  # tau = 0 before plane 0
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
            # planes before 0 (the last loop step's tail) store nothing and add nothing
            tl.store(grad_f_ptr + _plane(b, 0, 1, d, D, HW) + offs,
                     (g_sigma * dsds.to(tl.float64)).to(dt), mask=mask & (d >= 0))
            if SDF:
                g_beta += tl.where(d >= 0, g_sigma * _laplace_dsigma_dbeta(f.to(tl.float64),
                                                                            inv_beta64), 0.0)
            if WRITE_GV:
                coef = t_ex * alpha
                gvo = ()
                for c in tl.static_range(K):
                    gvo = gvo + (g_v[c] * coef,)
                _store_channels(grad_v_ptr, gvo, b, d, offs, mask & (d >= 0), D, HW, K)
            ring = ring[:j] + (_bwd_slot(values_ptr, field_ptr, t_ptr, gw_ptr, b, d - PF,
                                         offs, mask, D, HW, K, HAS_GW),) + ring[j + 1:]
        i0 += PF
    nprog = tl.num_programs(0)
    tl.store(grad_beta_ptr + b * nprog + pid, tl.sum(tl.where(mask, g_beta, 0.0), axis=0))


def _block(hw: int) -> int:
    """Pixels per program: one per thread, 128 (4 warps) from 128 pixels on."""
    return 128 if hw >= 128 else max(16, triton.next_power_of_2(hw))


def _warps(block: int) -> int:
    return max(1, min(4, block // 32))


def _prefetch(loads_per_plane: int, dtype: torch.dtype) -> int:
    """Planes in flight per thread (PF): about IN_FLIGHT_BYTES, 1 to MAX_PF planes (at
    the KITTI size, B = 1, float32, K = 3: 8 planes, 3.2 MB in flight on the GPU)."""
    per_plane = loads_per_plane * torch.empty((), dtype=dtype).element_size()
    return max(1, min(MAX_PF, IN_FLIGHT_BYTES // per_plane))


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
            weights if return_weights else dummy, kstop, pstop, negative, HW, D, K=K,
            CUTOFF=cutoff, SDF=sdf_mode, WRITE_W=return_weights, PF=_prefetch(K + 1, dt),
            BLOCK=BLOCK, num_warps=_warps(BLOCK))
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
    kk = K if has_gv else 0  # the kernel reads values and dL/d out_values only with both
    gw = g_weights is not None
    dummy = field
    with device_guard(field):
        _vr_bwd_kernel[(nprog, B)](
            values if kk > 0 else dummy, field, beta, t, ray_norm,
            bg_value if kk > 0 else dummy, bg_depth, kstop, pstop,
            g_values if kk > 0 else dummy, g_depth, g_opacity, g_weights if gw else dummy,
            grad_v if write_gv else dummy, grad_f, partial, HW, D, K=kk, SDF=sdf_mode,
            HAS_GW=gw, WRITE_GV=write_gv, PF=_prefetch(1 + gw + kk, dt), BLOCK=BLOCK,
            num_warps=_warps(BLOCK))
    grad_beta = partial.sum().to(dt) if sdf_mode else torch.zeros((), device=dev, dtype=dt)
    return grad_v, grad_f, grad_beta
