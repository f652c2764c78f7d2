r"""Volume rendering of a camera frustum (MonoNeRD Eqs. 3, 4, 11, 12).

For every pixel of a frustum with D depth planes bounded by ``t[b, 0..D]`` (depth
along the optical axis) the op composites

.. math::

    \delta_k &= (t_{k+1} - t_k)\,\lVert K^{-1}[u, v, 1]^T\rVert  \\
    \sigma_k &= \tfrac{1}{\beta}\,\Psi_\beta(-s_k)
              = \begin{cases} \tfrac{1}{2\beta} e^{-|s_k|/\beta} & s_k > 0 \\
                               \tfrac{1}{\beta}(1 - \tfrac12 e^{-|s_k|/\beta}) & s_k \le 0
                \end{cases}
              \quad\text{(or a given density)} \\
    T_k &= \exp\Big(-\sum_{j<k}\sigma_j\delta_j\Big), \qquad
    w_k = T_k\,\big(1 - e^{-\sigma_k\delta_k}\big), \qquad O = \sum_k w_k \\
    \hat c &= \sum_k w_k\,c_k + (1 - O)\,c_{bg}, \qquad
    \hat z = \sum_k w_k\,\tfrac{t_k + t_{k+1}}{2} + (1 - O)\,z_{bg}

Backends: ``"torch"`` (this file's :func:`volume_render_reference`, the readable
definition; autograd does the backward), ``"cpp"`` (fused CPU kernel,
``csrc/volume_render``), ``"triton"`` (fused GPU kernel, also on CPU tensors under
``TRITON_INTERPRET=1``), ``"auto"`` (cpp on CPU, triton on CUDA).

The fused backward stores nothing per sample: the forward keeps, per pixel, the
index where the log-transmittance passes the underflow threshold and its value
there; the backward replays each ray from the far end with a convex (hence
cancellation-free) recursion. Both fused paths are registered as
``torch.library`` custom ops, so ``torch.compile`` traces through them without a
graph break.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Union

import torch
from torch import Tensor

from mononerd.ops import _ext
from mononerd.ops._checks import check_dims, check_tensor, unit_last_stride

_OP = "volume_render"
# Constants of csrc/volume_render/volume_render.h (exported by the C++ module as
# volume_render_cutoff / volume_render_beta_min; a test checks that they agree).
# _CUTOFF: the log-transmittance where a ray stops (exp underflows below it).
_CUTOFF = {torch.float32: 87.0, torch.float64: 708.0}
# BETA_MIN: the smallest beta accepted, in the compute dtype: 1/beta^2 stays finite.
BETA_MIN = {torch.float32: 1e-18, torch.float64: 1e-150}


class RenderOutput(NamedTuple):
    """Result of :func:`volume_render`.

    values: [B, K, H, W] composited values (None when ``values`` was None).
    depth: [B, H, W] expected depth (optical-axis depth, the unit of ``t``).
    opacity: [B, H, W] accumulated weight sum_k w_k.
    weights: [B, D, H, W] per-plane weights w_k (only with ``return_weights=True``).
    """

    values: Optional[Tensor]
    depth: Tensor
    opacity: Tensor
    weights: Optional[Tensor]


# --------------------------------------------------------------------------- reference


def sdf_to_density(sdf: Tensor, beta: Tensor) -> Tensor:
    """sigma = (1/beta) * LaplaceCDF_beta(-sdf), evaluated without cancellation.

    ``exp(-|s|/beta)`` never overflows, and the two branches are chosen so that
    the gradient at s = 0 is the true one-sided derivative -0.5 / beta^2 and no
    unused branch produces inf or NaN gradients.
    """
    neg_abs = torch.where(sdf > 0, -sdf, sdf)
    half_e = 0.5 * torch.exp(neg_abs / beta)
    return torch.where(sdf > 0, half_e, 1.0 - half_e) / beta


def volume_render_reference(values: Optional[Tensor], t: Tensor, ray_norm: Tensor,
                            sigma: Tensor, bg_value: Tensor, bg_depth: Tensor,
                            return_weights: bool = False) -> RenderOutput:
    """Pure-PyTorch definition of the op (validated, normalised arguments).

    values [B,K,D,H,W] or None, t [B,D+1], ray_norm [B,H,W], sigma [B,D,H,W],
    bg_value [K], bg_depth [B]. Saves every intermediate for autograd.
    """
    delta = (t[:, 1:] - t[:, :-1])[:, :, None, None] * ray_norm[:, None]
    tau = sigma * delta
    # exclusive prefix sum: P_k = sum_{j<k} tau_j
    prefix = torch.cat([torch.zeros_like(tau[:, :1]), torch.cumsum(tau, dim=1)[:, :-1]], dim=1)
    # 1 - exp(-tau), written so that autograd is accurate too: -expm1(-tau) is
    # exact for small tau, but its backward forms exp(-tau) as expm1(-tau) + 1,
    # which is 0 for tau > ~37 (float64); 1 - exp(-tau) has no such problem there.
    alpha = torch.where(tau < 1.0, -torch.expm1(-tau), 1.0 - torch.exp(-tau))
    weights = torch.exp(-prefix) * alpha
    opacity = weights.sum(dim=1)
    empty = 1.0 - opacity
    mid = 0.5 * (t[:, 1:] + t[:, :-1])
    depth = (weights * mid[:, :, None, None]).sum(dim=1) + empty * bg_depth[:, None, None]
    out = None
    if values is not None:
        bg = bg_value[None, :, None, None]
        out = (weights[:, None] * values).sum(dim=2) + empty[:, None] * bg
    return RenderOutput(out, depth, opacity, weights if return_weights else None)


# --------------------------------------------------------------------------- fused custom ops


@torch.library.custom_op("mononerd::volume_render_fwd", mutates_args=())
def _fused_forward(values: Optional[Tensor], field: Tensor, sdf_mode: bool, beta: Tensor,
                   t: Tensor, ray_norm: Tensor, bg_value: Tensor, bg_depth: Tensor,
                   return_weights: bool, backend: str
                   ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    cutoff = _CUTOFF[field.dtype]
    if backend == "triton":
        from mononerd.ops.triton import volume_render as tri

        *outputs, negative = tri.forward(values, field, sdf_mode, beta, t, ray_norm, bg_value,
                                         bg_depth, return_weights, cutoff)
        if not sdf_mode and _ext.value_checks(field.device) and bool(negative.any()):
            _negative_density(field)  # a host sync, in density mode only
        return tuple(outputs)
    B, D, H, W = field.shape
    K = values.shape[1] if values is not None else 0
    out_v = field.new_empty((B, K, H, W))
    depth = field.new_empty((B, H, W))
    opacity = field.new_empty((B, H, W))
    weights = field.new_empty((B, D, H, W) if return_weights else (0,))
    kstop = torch.empty((B, H, W), dtype=torch.int32)
    pstop = torch.empty((B, H, W), dtype=torch.float64)
    a = _ext.as_array
    negative = _ext.ext().volume_render_forward(
        values=a(values), field=a(field), mode=0 if sdf_mode else 1,
        beta=float(beta) if sdf_mode else 1.0, t=a(t), ray_norm=a(ray_norm),
        bg_value=a(bg_value), bg_depth=a(bg_depth), out_values=a(out_v) if K > 0 else None,
        out_depth=a(depth), out_opacity=a(opacity),
        out_weights=a(weights) if return_weights else None, out_kstop=a(kstop),
        out_pstop=a(pstop), num_threads=_ext.num_threads())
    if negative:
        _negative_density(field)
    return out_v, depth, opacity, weights, kstop, pstop


def _negative_density(density: Tensor):
    raise ValueError(f"{_OP}: density must be >= 0, got a minimum of "
                     f"{float(density.detach().min()):g}")


@_fused_forward.register_fake
def _(values, field, sdf_mode, beta, t, ray_norm, bg_value, bg_depth, return_weights, backend):
    B, D, H, W = field.shape
    K = values.shape[1] if values is not None else 0
    return (field.new_empty((B, K, H, W)), field.new_empty((B, H, W)),
            field.new_empty((B, H, W)), field.new_empty((B, D, H, W) if return_weights else (0,)),
            field.new_empty((B, H, W), dtype=torch.int32),
            field.new_empty((B, H, W), dtype=torch.float64))


@torch.library.custom_op("mononerd::volume_render_bwd", mutates_args=())
def _fused_backward(values: Optional[Tensor], field: Tensor, sdf_mode: bool, beta: Tensor,
                    t: Tensor, ray_norm: Tensor, bg_value: Tensor, bg_depth: Tensor,
                    kstop: Tensor, pstop: Tensor, g_values: Optional[Tensor], g_depth: Tensor,
                    g_opacity: Tensor, g_weights: Optional[Tensor], need_values_grad: bool,
                    backend: str) -> tuple[Tensor, Tensor, Tensor]:
    if backend == "triton":
        from mononerd.ops.triton import volume_render as tri

        return tri.backward(values, field, sdf_mode, beta, t, ray_norm, bg_value, bg_depth,
                            kstop, pstop, g_values, g_depth, g_opacity, g_weights,
                            need_values_grad)
    K = values.shape[1] if values is not None else 0
    write_gv = need_values_grad and K > 0
    grad_v = field.new_empty(values.shape if write_gv else (0,))
    grad_f = torch.empty_like(field, memory_format=torch.contiguous_format)
    a = _ext.as_array
    gb = _ext.ext().volume_render_backward(
        values=a(values), field=a(field), mode=0 if sdf_mode else 1,
        beta=float(beta) if sdf_mode else 1.0, t=a(t), ray_norm=a(ray_norm),
        bg_value=a(bg_value), bg_depth=a(bg_depth), kstop=a(kstop), pstop=a(pstop),
        g_values=a(g_values), g_depth=a(g_depth), g_opacity=a(g_opacity),
        g_weights=a(g_weights), grad_values=a(grad_v) if write_gv else None,
        grad_field=a(grad_f), num_threads=_ext.num_threads())
    return grad_v, grad_f, torch.tensor(gb, dtype=field.dtype)


@_fused_backward.register_fake
def _(values, field, sdf_mode, beta, t, ray_norm, bg_value, bg_depth, kstop, pstop, g_values,
      g_depth, g_opacity, g_weights, need_values_grad, backend):
    write_gv = need_values_grad and values is not None and values.shape[1] > 0
    return (field.new_empty(values.shape if write_gv else (0,)), torch.empty_like(field),
            field.new_empty(()))


def _setup_context(ctx, inputs, output):
    values, field, sdf_mode, beta, t, ray_norm, bg_value, bg_depth, return_weights, backend = inputs
    _, _, _, _, kstop, pstop = output
    ctx.sdf_mode = sdf_mode
    ctx.backend = backend
    ctx.has_values = values is not None
    ctx.return_weights = return_weights
    ctx.save_for_backward(values, field, beta, t, ray_norm, bg_value, bg_depth, kstop, pstop)


def _pixel_grad(g: Optional[Tensor], field: Tensor) -> Tensor:
    """Upstream gradient of a per-pixel output [B, H, W], zeros when it got none."""
    if g is None:
        B, _, H, W = field.shape
        return field.new_zeros((B, H, W))
    return g.contiguous()


def _backward(ctx, g_values, g_depth, g_opacity, g_weights, _g_kstop, _g_pstop):
    values, field, beta, t, ray_norm, bg_value, bg_depth, kstop, pstop = ctx.saved_tensors
    need_v = ctx.needs_input_grad[0]
    has_gv = ctx.has_values and g_values is not None and g_values.numel() > 0
    gw = g_weights if ctx.return_weights and g_weights is not None else None
    g_opacity = _pixel_grad(g_opacity, field)
    if gw is not None and gw.numel() > 0 and all(st == 0 for st in gw.stride()):
        # One value for every weight (weights.sum() in the loss: an expanded scalar).
        # Every dL/dw_k gains it, as from the opacity (= sum_k w_k): fold it into the
        # opacity gradient instead of copying it out to [B, D, H, W].
        g_opacity = g_opacity + gw.as_strided((), (), gw.storage_offset())
        gw = None
    grad_v, grad_f, grad_beta = _fused_backward(
        values, field, ctx.sdf_mode, beta, t, ray_norm, bg_value, bg_depth, kstop, pstop,
        g_values.contiguous() if has_gv else None, _pixel_grad(g_depth, field), g_opacity,
        gw.contiguous() if gw is not None else None, bool(need_v and ctx.has_values),
        ctx.backend)
    if not (need_v and ctx.has_values):
        grad_v = None
    return (grad_v, grad_f, None, grad_beta if ctx.sdf_mode else None, None, None, None, None,
            None, None)


_fused_forward.register_autograd(_backward, setup_context=_setup_context)


# --------------------------------------------------------------------------- public op


class _Render(NamedTuple):
    """The validated arguments of one call (``_validate``): the field (sdf or density),
    beta in its dtype (ones in density mode), the background as tensors, the resolved
    backend."""

    values: Optional[Tensor]
    t: Tensor
    ray_norm: Tensor
    field: Tensor
    sdf_mode: bool
    beta: Tensor
    bg_value: Tensor
    bg_depth: Tensor
    backend: str


def _validate(values, t, ray_norm, sdf, beta, density, bg_value, bg_depth, backend) -> _Render:
    """The arguments of :func:`volume_render`, checked (one exception per mistake)."""
    if (sdf is None) == (density is None):
        raise ValueError(f"{_OP}: give exactly one of sdf [B, D, H, W] (with beta) or "
                         f"density [B, D, H, W]")
    field_name = "sdf" if sdf is not None else "density"
    field = check_tensor(_OP, field_name, sdf if sdf is not None else density, 4,
                         "[B, D, H, W]")
    B, D, H, W = field.shape
    dtype, device = field.dtype, field.device
    if D < 1:
        raise ValueError(f"{_OP}: {field_name} must have D >= 1 planes, got shape "
                         f"{tuple(field.shape)}")
    src = f"{field_name} of shape {tuple(field.shape)}"
    like = f"{field_name}"
    t = check_tensor(_OP, "t", t, 2, "[B, D+1]", dtype=dtype, device=device, like=like)
    check_dims(_OP, "t", t, (B, D + 1), f"[B, D+1] = [{B}, {D + 1}]", src)
    ray_norm = check_tensor(_OP, "ray_norm", ray_norm, 3, "[B, H, W]", dtype=dtype,
                            device=device, like=like)
    check_dims(_OP, "ray_norm", ray_norm, (B, H, W), f"[B, H, W] = [{B}, {H}, {W}]", src)
    # Value checks: each reads its tensor once and syncs with the host, so they run where
    # _ext.value_checks says (CPU tensors; CUDA on request; never while compiling).
    checkable = _ext.value_checks(device)
    if checkable:
        _check_values(t, ray_norm)
    K = 0
    if values is not None:
        values = check_tensor(_OP, "values", values, 5, "[B, K, D, H, W]", dtype=dtype,
                              device=device, like=like)
        check_dims(_OP, "values", values, (B, None, D, H, W), f"[B, K, D, H, W] = "
                   f"[{B}, K, {D}, {H}, {W}]", src)
        K = values.shape[1]
        if K < 1:
            raise ValueError(f"{_OP}: values must have K >= 1 channels, got shape "
                             f"{tuple(values.shape)}")
    if sdf is not None:
        if not isinstance(beta, torch.Tensor):
            raise TypeError(f"{_OP}: beta must be a 0-dim tensor (with sdf), got "
                            f"{type(beta).__name__}")
        if beta.dim() != 0 or not beta.is_floating_point():
            raise ValueError(f"{_OP}: beta must be a 0-dim floating tensor, got shape "
                             f"{tuple(beta.shape)} and dtype {beta.dtype}")
        if beta.device.type == "meta" and device.type != "meta":
            raise ValueError(f"{_OP}: beta must hold a value (like {like}, on device "
                             f"{device}), got a tensor on the meta device")
        beta = beta.to(device=device, dtype=dtype)
        # checked after the cast: a float64 beta may round to 0 in float32
        if checkable and not bool(beta.detach() >= BETA_MIN[dtype]):
            raise ValueError(f"{_OP}: beta must be >= {BETA_MIN[dtype]:g} in {dtype} (the "
                             f"dtype of {like}; 1/beta^2 must be finite), got "
                             f"{float(beta):g} after the cast")
    elif beta is not None:
        raise ValueError(f"{_OP}: beta is only used with sdf; pass density alone")
    else:
        beta = torch.ones((), device=device, dtype=dtype)
    bg = _background(bg_value, K, dtype, device)
    if bg_depth is None:
        bgd = t[:, D]
    elif isinstance(bg_depth, (int, float)) and not isinstance(bg_depth, bool):
        bgd = torch.full((B,), float(bg_depth), dtype=dtype, device=device)
    else:
        raise TypeError(f"{_OP}: bg_depth must be a float or None, got {type(bg_depth).__name__}")
    resolved = _ext.resolve_backend(backend, device, _OP)
    return _Render(values, t, ray_norm, field, sdf is not None, beta, bg, bgd, resolved)


def _check_values(t: Tensor, ray_norm: Tensor) -> None:
    """The value checks of t and ray_norm: one reduction over each with a host sync.
    (The fused kernels check the density as they read it; the torch backend in
    ``volume_render``.)"""
    if t.shape[1] > 1 and not bool((t[:, 1:] >= t[:, :-1]).all()):
        raise ValueError(f"{_OP}: t must be non-decreasing along each row (and not NaN)")
    if not bool((ray_norm >= 0).all()):
        raise ValueError(f"{_OP}: ray_norm must be >= 0 (and not NaN)")


def _background(bg_value, K, dtype, device) -> Tensor:
    if bg_value is None:
        return torch.zeros(K, dtype=dtype, device=device)
    if isinstance(bg_value, bool) or (isinstance(bg_value, torch.Tensor)
                                      and not bg_value.is_floating_point()):
        raise TypeError(f"{_OP}: bg_value must be a float, a floating [K] tensor or None, "
                        f"got {bg_value!r}")
    if isinstance(bg_value, (int, float)):
        return torch.full((K,), float(bg_value), dtype=dtype, device=device)
    if isinstance(bg_value, torch.Tensor):
        if bg_value.dim() == 0:  # a constant like the [K] form: no gradient on any backend
            return bg_value.detach().to(device=device, dtype=dtype).expand(K).contiguous()
        if bg_value.shape != (K,):
            raise ValueError(f"{_OP}: bg_value must be a float or a tensor of shape [K] = "
                             f"[{K}], got shape {tuple(bg_value.shape)}")
        return bg_value.detach().to(device=device, dtype=dtype).contiguous()
    raise TypeError(f"{_OP}: bg_value must be a float, a [K] tensor or None, got "
                    f"{type(bg_value).__name__}")


def volume_render(values: Optional[Tensor], t: Tensor, ray_norm: Tensor, *,
                  sdf: Optional[Tensor] = None, beta: Optional[Tensor] = None,
                  density: Optional[Tensor] = None,
                  bg_value: Union[float, Tensor, None] = 1.0, bg_depth: Optional[float] = None,
                  return_weights: bool = False, backend: str = "auto") -> RenderOutput:
    """Composite per-plane values and depth along every camera ray of a frustum.

    Args:
        values: [B, K, D, H, W] per-plane values (RGB: K = 3), or None.
        t: [B, D+1] non-decreasing plane boundaries (optical-axis depth, metres).
        ray_norm: [B, H, W] >= 0, ||K^-1 [u, v, 1]|| per pixel, so that the ray
            length between planes k and k+1 is delta_k = (t_{k+1} - t_k) * ray_norm.
        sdf: [B, D, H, W] signed distance; needs ``beta``. Exclusive with ``density``.
            A NaN sdf (or density) gives NaN weights from its plane on, and NaN
            gradients along that ray except the value gradients of the planes before
            it, on every backend.
        beta: 0-dim tensor, the effective beta (differentiable); after the cast to the
            dtype of ``sdf`` it must be >= ``BETA_MIN[dtype]`` (1e-18 for float32,
            1e-150 for float64), so that 1/beta^2 is finite.
        density: [B, D, H, W] >= 0 volume density sigma.
        bg_value: background value (float or [K] tensor, a constant); None: no
            background term.
        bg_depth: background depth; None: the far bound t[:, D]; 0.0 disables it.
        return_weights: also return the per-plane weights [B, D, H, W].
        backend: "auto", "torch", "cpp" or "triton".

    Returns:
        :class:`RenderOutput` (values, depth, opacity, weights), see the module
        docstring for the equations.

    Gradients flow to ``values``, ``sdf`` or ``density``, and ``beta`` (also through
    the returned weights); ``t``, ``ray_norm`` and the background are treated as
    constants. All inputs share one dtype (float32 or float64) and device.

    Raises ValueError for a decreasing or NaN ``t``, a negative or NaN ``ray_norm``, a
    negative ``density`` or a too small ``beta``. The fused kernels find a negative
    density while they read it (triton then syncs with the host once, in density mode);
    the other checks, and the density check of the torch backend, are torch reductions
    with a host sync each. Being host syncs, these value checks run on CPU tensors and,
    on CUDA, only with ``MONONERD_CHECK_VALUES=1``; never while ``torch.compile`` traces
    (:func:`mononerd.ops._ext.value_checks`).
    """
    if not isinstance(return_weights, bool):
        raise TypeError(f"{_OP}: return_weights must be a bool")
    v = _validate(values, t, ray_norm, sdf, beta, density, bg_value, bg_depth, backend)
    values, field, sdf_mode, beta, bg, be = (v.values, v.field, v.sdf_mode, v.beta, v.bg_value,
                                             v.backend)
    t, ray_norm, bgd = v.t.detach(), v.ray_norm.detach(), v.bg_depth.detach()
    if field.numel() == 0:  # no ray (B, H or W = 0): the reference returns the empty outputs
        be = "torch"
    if be == "torch":
        if not sdf_mode and _ext.value_checks(field.device) and bool((field < 0).any()):
            _negative_density(field)
        sigma = sdf_to_density(field, beta) if sdf_mode else field
        return volume_render_reference(values, t, ray_norm, sigma, bg, bgd, return_weights)
    if be == "triton":
        prep = torch.Tensor.contiguous
    else:
        prep = unit_last_stride
    out_v, depth, opacity, weights, _, _ = _fused_forward(
        prep(values) if values is not None else None, prep(field), sdf_mode, beta,
        t.contiguous(), prep(ray_norm), bg, bgd.contiguous(), return_weights, be)
    return RenderOutput(out_v if values is not None else None, depth, opacity,
                        weights if return_weights else None)
