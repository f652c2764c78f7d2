"""Parity, precision, edge-case and error tests of mononerd.ops.volume_render."""

from __future__ import annotations

import pytest
import torch
from op_testing import FUSED_BACKENDS, TRITON_OK, bounds_checked_interpreter, device_for, rel_err

from mononerd import _C
from mononerd.ops import volume_render
from mononerd.ops.volume_render import sdf_to_density

TOL32 = 1e-5


def make_case(B=2, K=3, D=9, H=3, W=21, *, dtype=torch.float32, seed=0, sdf_scale=1.0,
              beta=0.2, surface=False, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    t = torch.sort(2.0 + 40.0 * torch.rand(B, D + 1, generator=g, dtype=torch.float64),
                   dim=1).values
    if surface:  # a surface at a random depth per pixel: opaque behind it
        z = t[:, :1, None, None] + (t[:, -1:, None, None] - t[:, :1, None, None]) * torch.rand(
            B, 1, H, W, generator=g, dtype=torch.float64)
        mid = 0.5 * (t[:, 1:] + t[:, :-1])
        sdf = (z - mid[:, :, None, None]) * sdf_scale
    else:
        sdf = torch.randn(B, D, H, W, generator=g, dtype=torch.float64) * sdf_scale
    values = torch.rand(B, K, D, H, W, generator=g, dtype=torch.float64)
    ray_norm = 1.0 + 0.2 * torch.rand(B, H, W, generator=g, dtype=torch.float64)
    cast = dict(dtype=dtype, device=device)
    return dict(values=values.to(**cast), t=t.to(**cast), ray_norm=ray_norm.to(**cast),
                sdf=sdf.to(**cast), beta=torch.tensor(beta, **cast))


def render_and_grad(case, backend, *, mode="sdf", return_weights=True, seed=1, **kw):
    """Outputs and gradients of a loss that touches every output."""
    leaves = {k: case[k].detach().clone().requires_grad_(True)
              for k in ("values", "sdf", "beta") if case.get(k) is not None}
    if mode == "sdf":
        field = dict(sdf=leaves["sdf"], beta=leaves["beta"])
    else:
        field = dict(density=leaves["sdf"])
    values = leaves.get("values")
    out = volume_render(values, case["t"], case["ray_norm"], return_weights=return_weights,
                        backend=backend, **field, **kw)
    g = torch.Generator().manual_seed(seed)

    def rnd(x):
        return torch.randn(x.shape, generator=g, dtype=torch.float64).to(x)

    loss = (out.depth * rnd(out.depth)).sum() + (out.opacity * rnd(out.opacity)).sum()
    if out.values is not None:
        loss = loss + (out.values * rnd(out.values)).sum()
    if out.weights is not None:
        loss = loss + (out.weights * rnd(out.weights)).sum()
    wrt = [leaves[k] for k in ("values", "sdf", "beta") if k in leaves and
           (k != "beta" or mode == "sdf") and (k != "values" or values is not None)]
    grads = torch.autograd.grad(loss, wrt)
    return out, grads


def close(a, b, tol):
    """||a - b|| <= tol ||b||, or an absolute difference below what float32 represents."""
    diff = (a.detach().double().cpu() - b.detach().double().cpu()).norm().item()
    return rel_err(a, b) <= tol or diff <= 1e-30


def assert_parity(case, backend, tol=TOL32, ref_dtype=None, beta_tol=None, **kw):
    """Compare a fused backend against the torch reference (optionally in float64).

    ``beta_tol`` loosens the check of dL/dbeta alone: it is one sum over every
    sample of terms of both signs, so its float32 rounding error relative to the
    (possibly much smaller) sum is not bounded by the tolerance of the others.
    With a float64 reference, the bound is also at least 4x the error of the
    float32 reference on the same case (its measure of how ill-conditioned the
    sum is).
    """
    out, grads = render_and_grad(case, backend, **kw)
    ref_case = case
    if ref_dtype is not None:
        ref_case = {k: (v.to(ref_dtype) if isinstance(v, torch.Tensor) else v)
                    for k, v in case.items()}
    ref, ref_grads = render_and_grad(ref_case, "torch", **kw)
    if beta_tol is not None and ref_case is not case and kw.get("mode", "sdf") == "sdf":
        _, own_grads = render_and_grad(case, "torch", **kw)
        beta_tol = max(beta_tol, 4.0 * rel_err(own_grads[-1], ref_grads[-1]))
    for name, a, b in zip(out._fields, out, ref):
        assert (a is None) == (b is None), name
        if a is not None:
            assert a.shape == b.shape, name
            assert close(a, b, tol), (name, rel_err(a, b))
    for i, (a, b) in enumerate(zip(grads, ref_grads)):
        assert torch.isfinite(a).all(), f"grad {i} not finite"
        gtol = beta_tol if (beta_tol is not None and a.dim() == 0) else tol
        assert close(a, b, gtol), (f"grad {i}", rel_err(a, b))


# ----------------------------------------------------------------------------- parity


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_parity_random_sdf(backend, seed):
    g = torch.Generator().manual_seed(100 + seed)
    B, K, D, H, W = (int(x) for x in torch.randint(1, 6, (5,), generator=g))
    W += 60 * seed  # up to 125 pixels: one C++ backward tile (kTile = 320)
    case = make_case(B, K, D + 1, H, W, seed=seed, device=device_for(backend))
    assert_parity(case, backend)


@pytest.mark.parametrize("W", [321, 700])
def test_parity_cpp_backward_over_several_tiles(W):
    """The C++ backward works in tiles of 320 pixels along W: a row of 321 (one pixel in the
    second tile) and of 700 (a partial third tile)."""
    case = make_case(2, 3, 5, 2, W, seed=W)
    assert_parity(case, "cpp")
    assert_parity(case, "cpp", ref_dtype=torch.float64)


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
@pytest.mark.parametrize("surface", [False, True])
def test_parity_density(backend, surface):
    case = make_case(surface=surface, device=device_for(backend))
    case["sdf"] = case["sdf"].abs() * 2.0  # used as density
    assert_parity(case, backend, mode="density")


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_parity_opaque_surface_tiny_beta(backend):
    """Dense opaque scene, beta at the floor of the authors' parametrisation."""
    case = make_case(D=24, surface=True, beta=1e-4, sdf_scale=1e-3, device=device_for(backend))
    assert_parity(case, backend, ref_dtype=torch.float64)
    assert_parity(case, backend)


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_accuracy_against_float64(backend):
    """float32 fused results stay within 1e-5 of the exact (float64) values."""
    for kw in (dict(surface=True, beta=0.05), dict(sdf_scale=0.01, beta=1e-3),
               dict(surface=True, beta=1e-4, sdf_scale=2e-4)):
        case = make_case(D=30, W=17, device=device_for(backend), **kw)
        assert_parity(case, backend, ref_dtype=torch.float64)


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_float64_parity(backend):
    case = make_case(dtype=torch.float64, surface=True, device=device_for(backend))
    assert_parity(case, backend, tol=1e-12)


def test_gradcheck_cpp_sdf():
    case = make_case(B=2, K=2, D=5, H=2, W=3, dtype=torch.float64, beta=0.7)
    v = case["values"].requires_grad_()
    s = case["sdf"].requires_grad_()
    b = case["beta"].requires_grad_()

    def f(v, s, b):
        o = volume_render(v, case["t"], case["ray_norm"], sdf=s, beta=b, return_weights=True,
                          backend="cpp")
        return o.values, o.depth, o.opacity, o.weights

    assert torch.autograd.gradcheck(f, (v, s, b))


def test_gradcheck_cpp_density_no_background():
    case = make_case(B=1, K=1, D=6, H=1, W=4, dtype=torch.float64)
    v = case["values"].requires_grad_()
    d = (case["sdf"].abs() * 0.3).requires_grad_()

    def f(v, d):
        o = volume_render(v, case["t"], case["ray_norm"], density=d, bg_value=None,
                          bg_depth=0.0, backend="cpp")
        return o.values, o.depth, o.opacity

    assert torch.autograd.gradcheck(f, (v, d))


@pytest.mark.skipif(not TRITON_OK, reason="triton not runnable")
def test_gradcheck_triton_tiny():
    dev = device_for("triton")
    case = make_case(B=1, K=2, D=4, H=1, W=3, dtype=torch.float64, beta=0.5, device=dev)
    v = case["values"].requires_grad_()
    s = case["sdf"].requires_grad_()
    b = case["beta"].requires_grad_()

    def f(v, s, b):
        o = volume_render(v, case["t"], case["ray_norm"], sdf=s, beta=b, backend="triton")
        return o.values, o.depth

    assert torch.autograd.gradcheck(f, (v, s, b))


@pytest.mark.skipif(not TRITON_OK, reason="triton not runnable")
@pytest.mark.parametrize("K, pf, D", [(0, 8, 1), (0, 8, 19), (3, 8, 5), (3, 8, 8), (3, 8, 19),
                                      (7, 4, 9), (15, 2, 5), (31, 1, 3)])
def test_triton_prefetch_ring(K, pf, D):
    """The Triton loops march PF planes a step, each plane from its own slot of a register
    ring (PF = 8, 8, 4, 2, 1 for K = 0, 3, 7, 15, 31 in float32): D below, at and past a
    multiple of PF, so both loops end inside a step; 165 pixels make two programs of 128,
    the second with a tail. The backward also reads dL/dw (the weights are returned)."""
    from mononerd.ops.triton import volume_render as tri

    assert tri._prefetch(K + 1, torch.float32) == pf
    case = make_case(B=2, K=max(K, 1), D=D, H=3, W=55, seed=31 * K + D, surface=D % 2 == 1,
                     device=device_for("triton"))
    if K == 0:
        case["values"] = None
    # (tests/ops/conftest.py bounds-checks the interpreter: the refills past the ends of
    # the ray are masked)
    assert_parity(case, "triton", ref_dtype=torch.float64, beta_tol=1e-4)


@pytest.mark.skipif(not TRITON_OK or torch.cuda.is_available(), reason="interpreter only")
def test_the_interpreters_bounds_check_finds_an_access_past_the_end():
    """The check of tests/ops/conftest.py: a masked copy passes, the same copy unmasked
    (6 loads past a view of 10 elements, inside its 20-element allocation) fails."""
    import triton
    import triton.language as tl

    @triton.jit
    def copy16(x_ptr, y_ptr, n, MASKED: tl.constexpr):
        offs = tl.arange(0, 16)
        m = offs < n if MASKED else offs < 16
        tl.store(y_ptr + offs, tl.load(x_ptr + offs, mask=m, other=0.0), mask=m)

    x, y = torch.arange(20.0)[:10], torch.zeros(16)
    with bounds_checked_interpreter():
        copy16[(1,)](x, y, 10, MASKED=True)
    assert y[:10].tolist() == x.tolist()
    with pytest.raises(AssertionError, match="copy16: load of 6 element"):
        with bounds_checked_interpreter():
            copy16[(1,)](x, y, 10, MASKED=False)


# ----------------------------------------------------------------------------- edge cases


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
@pytest.mark.parametrize("shape", [(1, 3, 1, 4, 5), (2, 2, 6, 1, 7), (2, 1, 5, 3, 1),
                                   (1, 1, 1, 1, 1)])
def test_small_shapes(backend, shape):
    B, K, D, H, W = shape
    assert_parity(make_case(B, K, D, H, W, device=device_for(backend)), backend)


@pytest.mark.parametrize("params", [
    dict(B=1, K=1, D=8, H=1, W=22, seed=2020, surface=False, beta=0.20219329995844387,
         sdf_scale=0.4510570199183925),
    dict(B=2, K=3, D=11, H=1, W=25, seed=8515, surface=True, beta=0.0004479914334031534,
         sdf_scale=0.008291292069657745),
    dict(B=3, K=1, D=12, H=1, W=31, seed=6673, surface=False, beta=0.0034084181948060162,
         sdf_scale=0.00023987149618886463),
])
def test_cpp_beta_gradient_accuracy(params):
    """dL/dbeta sums terms of both signs over every sample, so it magnifies the rounding
    of dL/dtau = T (e - R), a difference of close numbers. The kernel forms e, R and
    d sigma / d beta in double: then these cases (found by a random search) meet the
    property test's bound with or without FMA contraction (-ffp-contract=off); with e, R
    and 1 - s / beta in float they missed it in both builds (errors 1.0e-5 to 1.4e-5)."""
    case = make_case(**params)
    _, grads = render_and_grad(case, "cpp")
    _, ref32 = render_and_grad(case, "torch")
    _, exact = render_and_grad({k: v.double() for k, v in case.items()}, "torch")
    tol = max(TOL32, 4.0 * rel_err(ref32[-1], exact[-1]))
    assert rel_err(grads[-1], exact[-1]) <= tol / 2, (rel_err(grads[-1], exact[-1]), tol)


def beta_stress_case(family, seed, *, B=2, K=2, D=8, H=2, W=12, device="cpu"):
    """float32 inputs on which dL/dbeta is hard to form in float32. beta is log-uniform in
    [1e-4, 1]; the sdf is u * beta with u, per family:

    - ``underflow``: u in [87.5, 92.5], every exp(-|s|/beta) below float32's smallest
      normal (exp(-87.3)): a tiny dL/dbeta, all of it from those terms;
    - ``near_beta``: u within a few % of +-1, where d sigma/d beta, a multiple of
      1 - |s|/beta outside the surface, cancels;
    - ``large_ratio``: |u| in [20, 80], where the float32 rounding of s/beta alone moves
      exp(-|s|/beta) by up to |u| units of roundoff.
    """
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    beta = 10.0 ** (-4.0 * rnd(()).item())
    sign = torch.where(rnd(B, D, H, W) < 0.3, -1.0, 1.0)
    if family == "underflow":
        u = 87.5 + 5.0 * rnd(B, D, H, W)
        span = 0.05
    elif family == "near_beta":
        u = sign * (1.0 + 0.03 * torch.randn(B, D, H, W, generator=g, dtype=torch.float64))
        span = 40.0 * beta  # tau of order 1 on every plane
    elif family == "large_ratio":
        u = sign * (20.0 + 60.0 * rnd(B, D, H, W))
        span = 0.05
    else:
        raise ValueError(family)
    t = 2.0 + span * torch.sort(rnd(B, D + 1), dim=1).values
    case = dict(values=rnd(B, K, D, H, W), t=t, ray_norm=1.0 + 0.2 * rnd(B, H, W),
                sdf=u * beta, beta=torch.tensor(beta, dtype=torch.float64))
    return {k: v.to(dtype=torch.float32, device=device) for k, v in case.items()}


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
@pytest.mark.parametrize("family", ["underflow", "near_beta", "large_ratio"])
def test_beta_gradient_at_least_as_accurate_as_float32_reference(backend, family):
    """On the stress cases of ``beta_stress_case`` the fused dL/dbeta is within twice the
    float32 reference's error of the exact (float64) value, plus 1e-6. Both kernels form
    d sigma/d beta in float64 (its exp included). With it in float32, the cpp kernel
    returned 0 on every ``underflow`` case, with or without FMA contraction (its float
    exp flushes exp(-|s|/beta) to 0 there), and the Triton kernel (interpreter) missed
    it on some; the other two families held before too and guard the change."""
    for seed in range(6):
        case = beta_stress_case(family, seed, device=device_for(backend))
        _, grads = render_and_grad(case, backend)
        _, ref32 = render_and_grad(case, "torch")
        _, exact = render_and_grad({k: v.double() for k, v in case.items()}, "torch")
        assert exact[-1].abs() >= torch.finfo(torch.float32).tiny, seed  # a normal float32
        err, err32 = rel_err(grads[-1], exact[-1]), rel_err(ref32[-1], exact[-1])
        assert err <= 2.0 * err32 + 1e-6, (seed, err, err32)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("K", [0, 1, 3, 4])
@pytest.mark.parametrize("D", [7, 8, 19])
def test_cpp_lane_groups(D, K, dtype):
    """The cpp forward marches groups of 8 (float) / 4 (double) pixels, 16 / 8 in the
    AVX-512 build, with a partial last group, through blocks of 8 planes with a partial
    last block; K = 3 and K = 0 have their own code paths."""
    tol = TOL32 if dtype == torch.float32 else 1e-10
    for W in (1, 3, 4, 5, 7, 8, 9, 15, 16, 17, 31, 33):
        case = make_case(B=2, K=max(K, 1), D=D, H=2, W=W, dtype=dtype, seed=W + D,
                         surface=W % 2 == 1)
        if K == 0:
            case["values"] = None
        assert_parity(case, "cpp", tol=tol, ref_dtype=torch.float64, beta_tol=1e-4)


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_batch_items_have_their_own_planes(backend):
    case = make_case(B=3, device=device_for(backend))
    assert not torch.equal(case["t"][0], case["t"][1])
    assert_parity(case, backend)
    # each batch item equals a B=1 render of it: every output and every input gradient
    # (dL/dbeta of the batch is the sum of the items')
    def run(sl):
        values = case["values"][sl].detach().requires_grad_()
        sdf = case["sdf"][sl].detach().requires_grad_()
        beta = case["beta"].detach().requires_grad_()
        out = volume_render(values, case["t"][sl], case["ray_norm"][sl], sdf=sdf, beta=beta,
                            return_weights=True, backend=backend)
        loss = (out.values * 0.7).sum() + (out.depth * 0.01).sum() + (out.weights * 0.3).sum()
        return out, torch.autograd.grad(loss, [values, sdf, beta])

    full, gfull = run(slice(None))
    gbeta = 0.0
    for b in range(3):
        one, gone = run(slice(b, b + 1))
        for name in ("values", "depth", "opacity", "weights"):
            torch.testing.assert_close(getattr(full, name)[b], getattr(one, name)[0],
                                       rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(gfull[0][b], gone[0][0], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(gfull[1][b], gone[1][0], rtol=1e-5, atol=1e-6)
        gbeta = gbeta + gone[2]
    torch.testing.assert_close(gfull[2], gbeta, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
@pytest.mark.parametrize("scale", [1e4, -1e4])
def test_extreme_sdf(backend, scale):
    """|sdf| / beta up to 1e4 and beyond: finite, accurate, no cancellation."""
    case = make_case(beta=1e-4, device=device_for(backend))
    case["sdf"] = case["sdf"].sign() * 1.0 + case["sdf"] * 1e-4 * scale
    out, grads = render_and_grad(case, backend)
    for x in (*[o for o in out if o is not None], *grads):
        assert torch.isfinite(x).all()
    assert_parity(case, backend, ref_dtype=torch.float64)


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_all_inside_is_opaque_at_first_plane(backend):
    case = make_case(beta=1e-4, device=device_for(backend))
    case["sdf"] = -torch.ones_like(case["sdf"])
    out, grads = render_and_grad(case, backend)
    torch.testing.assert_close(out.opacity, torch.ones_like(out.opacity))
    torch.testing.assert_close(out.values, case["values"][:, :, 0])
    assert all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_transmittance_underflow(backend):
    """Density so large that T underflows after the first plane."""
    case = make_case(device=device_for(backend))
    case["sdf"] = torch.full_like(case["sdf"], 1e30)
    out, grads = render_and_grad(case, backend, mode="density")
    assert all(torch.isfinite(g).all() for g in grads)
    torch.testing.assert_close(out.opacity, torch.ones_like(out.opacity))
    torch.testing.assert_close(out.weights[:, 0], torch.ones_like(out.opacity))
    assert_parity(case, backend, mode="density")


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_zero_density_gives_background(backend):
    case = make_case(device=device_for(backend))
    case["sdf"] = torch.zeros_like(case["sdf"])
    out, _ = render_and_grad(case, backend, mode="density")
    assert torch.equal(out.opacity, torch.zeros_like(out.opacity))
    torch.testing.assert_close(out.values, torch.ones_like(out.values))
    torch.testing.assert_close(out.depth, case["t"][:, -1, None, None].expand_as(out.depth))
    assert_parity(case, backend, mode="density")


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_non_contiguous_and_expanded(backend):
    dev = device_for(backend)
    case = make_case(B=2, K=3, D=6, H=4, W=10, device=dev)
    # W-major storage (non-unit last stride), a sliced batch, expanded planes and values
    case["sdf"] = case["sdf"].transpose(2, 3).contiguous().transpose(2, 3)
    case["values"] = case["values"][:, :, :1].expand(-1, -1, 6, -1, -1)
    case["ray_norm"] = torch.cat([case["ray_norm"], case["ray_norm"]], dim=2)[:, :, ::2]
    case["t"] = case["t"][:1].expand(2, -1)
    assert not case["sdf"].is_contiguous() and case["values"].stride(2) == 0
    assert_parity(case, backend)


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
@pytest.mark.parametrize("return_weights", [False, True])
def test_values_none(backend, return_weights):
    case = make_case(device=device_for(backend))
    case["values"] = None
    out, _ = render_and_grad(case, backend, return_weights=return_weights)
    assert out.values is None
    assert (out.weights is not None) == return_weights
    assert_parity(case, backend, return_weights=return_weights)


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_background_options(backend):
    dev = device_for(backend)
    case = make_case(device=dev)
    bg = torch.tensor([0.1, 0.5, 0.9], device=dev)
    assert_parity(case, backend, bg_value=bg, bg_depth=0.0)
    assert_parity(case, backend, bg_value=None, bg_depth=80.0)
    a = volume_render(case["values"], case["t"], case["ray_norm"], sdf=case["sdf"],
                      beta=case["beta"], bg_value=None, bg_depth=0.0, backend=backend)
    b = volume_render(case["values"], case["t"], case["ray_norm"], sdf=case["sdf"],
                      beta=case["beta"], bg_value=0.0, bg_depth=0.0, backend=backend)
    assert torch.equal(a.values, b.values) and torch.equal(a.depth, b.depth)


@pytest.mark.parametrize("backend", ["torch", *FUSED_BACKENDS])
@pytest.mark.parametrize("shape", [(), (3,)], ids=["0-dim", "[K]"])
def test_background_is_a_constant(backend, shape):
    """bg_value is documented as a constant: no gradient reaches it, in either form."""
    dev = device_for(backend)
    case = make_case(device=dev)
    bg = torch.full(shape, 0.3, device=dev, requires_grad=True)
    values = case["values"].clone().requires_grad_()
    out = volume_render(values, case["t"], case["ray_norm"], sdf=case["sdf"],
                        beta=case["beta"], bg_value=bg, backend=backend)
    out.values.sum().backward()
    assert values.grad is not None and bg.grad is None


@pytest.mark.parametrize("backend", ["auto", *FUSED_BACKENDS])
@pytest.mark.parametrize("B,H,W", [(0, 2, 5), (1, 0, 5), (2, 3, 0)])
def test_empty_batch_or_image(backend, B, H, W):
    dev = device_for(backend)
    sdf = torch.zeros(B, 4, H, W, device=dev, requires_grad=True)
    values = torch.zeros(B, 3, 4, H, W, device=dev, requires_grad=True)
    t = torch.linspace(2.0, 6.0, 5, device=dev).expand(B, 5)
    out = volume_render(values, t, torch.ones(B, H, W, device=dev), sdf=sdf,
                        beta=torch.tensor(0.1, device=dev), backend=backend)
    assert out.values.shape == (B, 3, H, W) and out.depth.shape == (B, H, W)
    (out.values.sum() + out.depth.sum()).backward()
    assert sdf.grad.shape == sdf.shape and values.grad.shape == values.shape


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
@pytest.mark.parametrize("layout", ["stride0", "transposed", "strided"])
def test_upstream_gradient_layouts(backend, layout):
    """Upstream gradients as autograd hands them over: expanded scalars (out.sum()), and
    non-contiguous ones; the input gradients equal those of dense upstream gradients
    holding the same values (a constant weights gradient is folded into the opacity's)."""
    dev = device_for(backend)
    case = make_case(B=2, K=3, D=5, H=3, W=7, device=dev)
    g = torch.Generator().manual_seed(5)

    def grads(gs_of):
        leaves = [case[k].detach().clone().requires_grad_() for k in ("values", "sdf", "beta")]
        out = volume_render(leaves[0], case["t"], case["ray_norm"], sdf=leaves[1],
                            beta=leaves[2], return_weights=True, backend=backend)
        outs = [out.values, out.depth, out.opacity, out.weights]
        return torch.autograd.grad(outs, leaves, gs_of(outs))

    dense_g = None
    if layout == "stride0":
        got = grads(lambda outs: [torch.tensor(c, device=dev).expand(o.shape)
                                  for c, o in zip((0.7, -0.2, 0.4, 0.3), outs)])
        dense = grads(lambda outs: [torch.full_like(o, c)
                                    for c, o in zip((0.7, -0.2, 0.4, 0.3), outs)])
    else:
        def dense_of(outs):
            nonlocal dense_g
            if dense_g is None:
                dense_g = [torch.randn(o.shape, generator=g).to(o) for o in outs]
            return dense_g

        dense = grads(dense_of)

        def relaid(outs):
            res = []
            for x in dense_of(outs):
                if layout == "transposed":
                    y = x.transpose(-1, -2).contiguous().transpose(-1, -2)
                else:  # every other element of a wider buffer along W
                    y = torch.zeros(*x.shape[:-1], 2 * x.shape[-1]).to(x)[..., ::2]
                    y.copy_(x)
                assert not y.is_contiguous() and torch.equal(y, x)
                res.append(y)
            return res

        got = grads(relaid)
    for a, b in zip(got, dense):
        assert close(a, b, 1e-6), rel_err(a, b)


def test_weights_without_values_grad():
    """Only sdf needs a gradient: values get none, sdf gets the right one."""
    case = make_case()
    s = case["sdf"].clone().requires_grad_()
    out = volume_render(case["values"], case["t"], case["ray_norm"], sdf=s, beta=case["beta"],
                        backend="cpp")
    (g,) = torch.autograd.grad(out.values.sum(), [s])
    s2 = case["sdf"].clone().requires_grad_()
    ref = volume_render(case["values"], case["t"], case["ray_norm"], sdf=s2, beta=case["beta"],
                        backend="torch")
    (g2,) = torch.autograd.grad(ref.values.sum(), [s2])
    assert rel_err(g, g2) <= TOL32


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
def test_nonfinite_inputs_propagate(backend):
    case = make_case(device=device_for(backend))
    case["sdf"][0, 2, 1, 3] = float("nan")
    case["values"][1, 0, 4, 0, 0] = float("inf")
    out = volume_render(case["values"], case["t"], case["ray_norm"], sdf=case["sdf"],
                        beta=case["beta"], backend=backend)
    ref = volume_render(case["values"], case["t"], case["ray_norm"], sdf=case["sdf"],
                        beta=case["beta"], backend="torch")
    for a, b in zip(out[:3], ref[:3]):
        assert torch.equal(torch.isnan(a), torch.isnan(b))
        assert torch.equal(torch.isinf(a), torch.isinf(b))
        m = torch.isfinite(b)
        assert rel_err(a[m], b[m]) <= TOL32


@pytest.mark.parametrize("backend", FUSED_BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("mode, plane", [("sdf", 3), ("sdf", 0), ("sdf", 5), ("density", 2)])
def test_nan_plane_keeps_earlier_value_gradients(backend, dtype, mode, plane):
    """A NaN sdf (density) at one plane of one ray: the fused backward replays the ray
    from its stop index, and must give the reference's pattern: the value gradients of
    the planes before the NaN finite (and equal), NaN from it on; other rays unaffected."""
    case = make_case(B=2, K=2, D=6, H=2, W=5, dtype=dtype, seed=3, device=device_for(backend))
    if mode == "density":
        case["sdf"] = case["sdf"].abs()
    case["sdf"][1, plane, 1, 2] = float("nan")
    out, grads = render_and_grad(case, backend, mode=mode)
    ref, ref_grads = render_and_grad(case, "torch", mode=mode)
    gv = grads[0]
    assert torch.isfinite(gv[1, :, :plane, 1, 2]).all()
    assert torch.isnan(gv[1, :, plane:, 1, 2]).all()
    for a, b in zip((*out, *grads), (*ref, *ref_grads)):
        if a is None:
            continue
        assert torch.equal(torch.isnan(a), torch.isnan(b))
        m = torch.isfinite(b)
        assert close(a[m], b[m], TOL32 if dtype == torch.float32 else 1e-10)
    # every other ray is finite
    others = torch.ones(2, 2, 5, dtype=torch.bool)
    others[1, 1, 2] = False
    assert torch.isfinite(gv.permute(0, 3, 4, 1, 2)[others.to(gv.device)]).all()
    assert torch.isfinite(grads[1].permute(0, 2, 3, 1)[others.to(gv.device)]).all()


@pytest.mark.parametrize("backend", ["torch", *FUSED_BACKENDS])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_smallest_beta_is_finite_and_accurate(backend, dtype):
    """At beta = BETA_MIN (1/beta^2 finite) every backend gives finite outputs and value
    and sdf gradients, equal to the reference's; sdf near 0 makes e = exp(-|s|/beta)
    nonzero somewhere."""
    from mononerd.ops.volume_render import BETA_MIN

    beta = BETA_MIN[dtype]
    case = make_case(B=1, K=2, D=5, H=2, W=4, dtype=dtype, beta=beta, device=device_for(backend))
    case["sdf"] = case["sdf"] * beta
    out, grads = render_and_grad(case, backend)
    ref, ref_grads = render_and_grad(case, "torch")
    for a, b in zip((*out, *grads[:2]), (*ref, *ref_grads[:2])):
        if a is not None:
            assert torch.isfinite(a).all()
            assert close(a, b, TOL32 if dtype == torch.float32 else 1e-10)


@pytest.mark.parametrize("backend", ["torch", *FUSED_BACKENDS])
@pytest.mark.parametrize("dtype, beta", [
    (torch.float32, 1e-39), (torch.float32, 5e-19), (torch.float32, 1e-30),
    (torch.float64, 1e-310), (torch.float64, 5e-151), (torch.float64, 0.0)])
def test_too_small_beta_is_rejected(backend, dtype, beta, monkeypatch):
    """Subnormal beta gave NaN depth on cpp and triton (their DAZ mode reads it as 0),
    and a beta below BETA_MIN NaN gradients on triton: rejected on every backend (on a
    GPU with the value checks asked for)."""
    monkeypatch.setenv("MONONERD_CHECK_VALUES", "1")
    case = make_case(B=1, K=2, D=3, H=1, W=2, dtype=dtype, device=device_for(backend))
    with pytest.raises(ValueError, match=r"beta must be >= 1e-(18|150)"):
        volume_render(case["values"], case["t"], case["ray_norm"], sdf=case["sdf"],
                      beta=torch.tensor(beta, dtype=dtype, device=case["t"].device),
                      backend=backend)


@pytest.mark.parametrize("backend", ["torch", *FUSED_BACKENDS])
def test_beta_is_checked_after_the_cast(backend, monkeypatch):
    """A float64 beta of 1e-300 is > 0 but rounds to 0 for float32 sdf: rejected."""
    monkeypatch.setenv("MONONERD_CHECK_VALUES", "1")  # on a GPU too
    case = make_case(B=1, K=2, D=3, H=1, W=2, device=device_for(backend))
    with pytest.raises(ValueError, match=r"beta must be >= 1e-18 in torch.float32.*got 0"):
        volume_render(case["values"], case["t"], case["ray_norm"], sdf=case["sdf"],
                      beta=torch.tensor(1e-300, dtype=torch.float64), backend=backend)


def _kernel_forward_args(**over):
    """Keyword arguments of a valid _C.volume_render_forward call (B=1, D=2, H=2, W=3, no
    values), with `over` replacing some."""
    import numpy as np

    kw = dict(values=None, field=np.zeros((1, 2, 2, 3), np.float32), mode=0, beta=1.0,
              t=np.zeros((1, 3), np.float32), ray_norm=np.ones((1, 2, 3), np.float32),
              bg_value=np.zeros(0, np.float32), bg_depth=np.zeros(1, np.float32),
              out_values=None, out_depth=np.zeros((1, 2, 3), np.float32),
              out_opacity=np.zeros((1, 2, 3), np.float32), out_weights=None,
              out_kstop=np.zeros((1, 2, 3), np.int32), out_pstop=np.zeros((1, 2, 3)),
              num_threads=1)
    kw.update(over)
    return kw


def test_kernel_rejects_too_small_beta():
    with pytest.raises(ValueError, match="beta: must be >= 1e-18"):
        _C.volume_render_forward(**_kernel_forward_args(beta=1e-39))
    _C.volume_render_forward(**_kernel_forward_args(beta=1e-18))


def test_constants_match_the_cpp_header():
    """_CUTOFF and BETA_MIN mirror volume_render.h; both C++ modules export them."""
    from mononerd.ops import _ext
    from mononerd.ops.volume_render import _CUTOFF, BETA_MIN

    for mod in {_C, _ext.ext()}:
        assert mod.volume_render_cutoff == {str(k).split(".")[1]: v for k, v in _CUTOFF.items()}
        assert mod.volume_render_beta_min == {str(k).split(".")[1]: v
                                              for k, v in BETA_MIN.items()}


def test_sdf_to_density_stable_and_exact():
    beta = torch.tensor(1e-4, dtype=torch.float32)
    s = torch.tensor([-1.0, -1e-3, -1e-5, 0.0, 1e-5, 1e-3, 1.0])
    sigma = sdf_to_density(s, beta)
    exact = sdf_to_density(s.double(), beta.double())
    assert torch.allclose(sigma.double(), exact, rtol=1e-6, atol=0)
    assert sigma[-1] == 0.0 and sigma[0] == pytest.approx(1e4)
    # the one-sided derivative at 0 is -0.5 / beta^2, not 0
    s0 = torch.zeros((), dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(sdf_to_density(s0, torch.tensor(0.5, dtype=torch.float64)), s0)
    assert g.item() == pytest.approx(-2.0)


# ----------------------------------------------------------------------------- threads, compile


def test_cpp_deterministic_across_threads():
    case = make_case(B=2, D=12, H=5, W=70, surface=True)
    prev = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2, 1):
            torch.set_num_threads(n)
            out, grads = render_and_grad(case, "cpp")
            results.append((out, grads))
    finally:
        torch.set_num_threads(prev)
    for out, grads in results[1:]:
        for a, b in zip(out, results[0][0]):
            assert torch.equal(a, b)
        for a, b in zip(grads, results[0][1]):
            assert torch.equal(a, b)


def test_opcheck_custom_ops():
    """Schema, fake (meta) kernels and autograd registration of the fused ops."""
    from mononerd.ops.volume_render import _fused_forward

    case = make_case(B=1, K=2, D=4, H=2, W=3)
    bg = torch.ones(2)
    bgd = case["t"][:, -1].contiguous()
    args = (case["values"].requires_grad_(), case["sdf"].requires_grad_(), True,
            case["beta"], case["t"], case["ray_norm"], bg, bgd, True, "cpp")
    torch.library.opcheck(_fused_forward, args,
                          test_utils=("test_schema", "test_faketensor",
                                      "test_autograd_registration", "test_aot_dispatch_dynamic"))


def test_torch_compile_fullgraph():
    case = make_case(B=1, K=3, D=5, H=2, W=6)

    def f(values, sdf, beta):
        out = volume_render(values, case["t"], case["ray_norm"], sdf=sdf, beta=beta,
                            backend="cpp")
        return out.values.sum() + out.depth.sum()

    compiled = torch.compile(f, fullgraph=True, backend="aot_eager")
    v = case["values"].requires_grad_()
    s = case["sdf"].requires_grad_()
    b = case["beta"].requires_grad_()
    loss = compiled(v, s, b)
    grads = torch.autograd.grad(loss, [v, s, b])
    ref_grads = torch.autograd.grad(f(v, s, b), [v, s, b])
    torch.testing.assert_close(loss, f(v, s, b))
    for a, r in zip(grads, ref_grads):
        torch.testing.assert_close(a, r)


# ----------------------------------------------------------------------------- bad input


def _good():
    case = make_case(B=2, K=3, D=4, H=2, W=5)
    return dict(values=case["values"], t=case["t"], ray_norm=case["ray_norm"],
                sdf=case["sdf"], beta=case["beta"])


def _call(**overrides):
    kw = _good()
    kw.update(overrides)
    values, t, ray_norm = kw.pop("values"), kw.pop("t"), kw.pop("ray_norm")
    return volume_render(values, t, ray_norm, **kw)


@pytest.mark.parametrize("overrides, exc, match", [
    (dict(sdf=torch.zeros(2, 4, 2)), ValueError, r"sdf must have shape \[B, D, H, W\]"),
    (dict(values=torch.zeros(2, 3, 4, 2)), ValueError, r"values must have shape"),
    (dict(values=torch.zeros(2, 3, 5, 2, 5)), ValueError, r"values must have shape.*dimension 2"),
    (dict(values=torch.zeros(1, 3, 4, 2, 5)), ValueError, r"values must have shape.*dimension 0"),
    (dict(values=torch.zeros(2, 0, 4, 2, 5)), ValueError, r"K >= 1"),
    (dict(t=torch.zeros(2, 4)), ValueError, r"t must have shape \[B, D\+1\] = \[2, 5\]"),
    (dict(t=torch.zeros(2, 5, 1)), ValueError, r"t must have shape"),
    (dict(ray_norm=torch.ones(2, 2, 4)), ValueError, r"ray_norm must have shape \[B, H, W\]"),
    (dict(sdf=torch.zeros(2, 4, 2, 5, dtype=torch.float64)), TypeError, r"t must have dtype"),
    (dict(values=torch.zeros(2, 3, 4, 2, 5, dtype=torch.float64)), TypeError,
     r"values must have dtype"),
    (dict(sdf=torch.zeros(2, 4, 2, 5, dtype=torch.int32)), TypeError, r"float32 or float64"),
    (dict(beta=torch.tensor(0.0)), ValueError, r"beta must be >= 1e-18"),
    (dict(beta=torch.tensor(-1.0)), ValueError, r"beta must be >= 1e-18"),
    (dict(beta=torch.tensor([0.1])), ValueError, r"beta must be a 0-dim"),
    (dict(beta=0.1), TypeError, r"beta must be a 0-dim tensor"),
    (dict(beta=None), TypeError, r"beta must be a 0-dim tensor"),
    (dict(density=torch.zeros(2, 4, 2, 5)), ValueError, r"exactly one of sdf"),
    (dict(sdf=None), ValueError, r"exactly one of sdf"),
    (dict(backend="cuda"), ValueError, r"backend must be one of"),
    (dict(bg_value=torch.ones(2)), ValueError, r"bg_value must be a float or a tensor of shape"),
    (dict(bg_depth="far"), TypeError, r"bg_depth must be a float"),
    (dict(sdf=[[0.0]]), TypeError, r"sdf must be a torch.Tensor"),
    (dict(return_weights=1), TypeError, r"return_weights must be a bool"),
    (dict(beta=torch.tensor(float("nan"))), ValueError, r"beta must be >="),
    (dict(beta=torch.tensor(0.1, device="meta")), ValueError,
     r"beta must hold a value.*meta device"),
    (dict(t=torch.tensor([[2.0, 3.0, 5.0, 4.0, 6.0]] * 2)), ValueError,
     r"t must be non-decreasing"),
    (dict(t=torch.tensor([[6.0, 5.0, 4.0, 3.0, 2.0]] * 2)), ValueError,
     r"t must be non-decreasing"),
    (dict(t=torch.tensor([[2.0, 3.0, float("nan"), 5.0, 6.0]] * 2)), ValueError,
     r"t must be non-decreasing.*not NaN"),
    (dict(ray_norm=-torch.ones(2, 2, 5)), ValueError, r"ray_norm must be >= 0"),
    (dict(ray_norm=torch.full((2, 2, 5), float("nan"))), ValueError,
     r"ray_norm must be >= 0.*not NaN"),
    (dict(sdf=None, beta=None, density=torch.tensor([100.0, -100.0, 0.5, 0.5]).view(
        1, 4, 1, 1).expand(2, 4, 2, 5)), ValueError, r"density must be >= 0.*-100"),
    (dict(bg_value=True), TypeError, r"bg_value must be a float"),
    (dict(bg_value=torch.ones(3, dtype=torch.bool)), TypeError, r"bg_value must be a float"),
    (dict(bg_value=torch.tensor(1)), TypeError, r"bg_value must be a float"),
    (dict(bg_depth=True), TypeError, r"bg_depth must be a float"),
])
@pytest.mark.parametrize("backend", ["torch", *FUSED_BACKENDS])
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the interpreter on bad inputs
def test_bad_input(overrides, exc, match, backend):
    if backend == "triton" and torch.cuda.is_available() and "density must be" in match:
        pytest.skip("the kernel checks the density: CUDA tensors, in "
                    "test_negative_density_is_rejected")
    with pytest.raises(exc, match=match):
        _call(**{"backend": backend, **overrides})


@pytest.mark.parametrize("backend", ["torch", *FUSED_BACKENDS])
@pytest.mark.parametrize("where", ["first", "behind_opaque"])
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the interpreter on bad inputs
def test_negative_density_is_rejected(backend, where, monkeypatch):
    """The fused kernels check the density as they read it, also in the planes they skip
    once every ray of a pixel group is opaque (cpp); the torch backend checks it apart.
    (On a GPU the check, a host sync, runs when asked for.)"""
    monkeypatch.setenv("MONONERD_CHECK_VALUES", "1")
    dev = device_for(backend)
    case = make_case(B=1, K=2, D=20, H=2, W=20, device=dev)
    density = torch.full_like(case["sdf"], 1e30 if where == "behind_opaque" else 0.5)
    idx = (0, 0, 1, 3) if where == "first" else (0, 17, 1, 19)
    density[idx] = -2.0
    with pytest.raises(ValueError, match=r"density must be >= 0, got a minimum of -2"):
        volume_render(case["values"], case["t"], case["ray_norm"], density=density,
                      backend=backend)
    density[idx] = 0.0
    volume_render(case["values"], case["t"], case["ray_norm"], density=density, backend=backend)


def test_density_with_beta_is_rejected():
    kw = _good()
    with pytest.raises(ValueError, match="beta is only used with sdf"):
        volume_render(kw["values"], kw["t"], kw["ray_norm"], density=kw["sdf"].abs(),
                      beta=kw["beta"])


def test_device_mismatch():
    kw = _good()
    with pytest.raises(ValueError, match="t must be on device"):
        volume_render(kw["values"], kw["t"].to("meta"), kw["ray_norm"], sdf=kw["sdf"],
                      beta=kw["beta"])


def test_cpp_rejects_non_cpu_and_triton_needs_cuda_or_interpreter(monkeypatch):
    kw = _good()
    meta = {k: v.to("meta") for k, v in kw.items()}
    with pytest.raises(ValueError, match="backend 'cpp' needs CPU tensors"):
        volume_render(meta["values"], meta["t"], meta["ray_norm"], sdf=meta["sdf"],
                      beta=meta["beta"], backend="cpp")
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    if not torch.cuda.is_available():
        with pytest.raises((ValueError, RuntimeError), match="triton"):
            _call(backend="triton")


def test_kernel_validates_itself():
    """The C++ entry points check shapes and dtypes on their own (no crash on misuse), and
    take keywords only (the header is the contract)."""
    import numpy as np

    with pytest.raises(ValueError, match="t: dimension 1"):
        _C.volume_render_forward(**_kernel_forward_args(t=np.zeros((1, 2), np.float32)))
    with pytest.raises(ValueError, match="expected dtype float32"):
        _C.volume_render_forward(**_kernel_forward_args(t=np.zeros((1, 3))))
    with pytest.raises(TypeError):
        _C.volume_render_forward(*_kernel_forward_args().values())


# ----------------------------------------------------------------------------- vector math


@pytest.mark.parametrize("dtype", ["f32", "f64"])
def test_vectorised_exp_accuracy(dtype):
    import math

    import numpy as np

    vexp = getattr(_C, f"vexp_{dtype}")
    vexpm1 = getattr(_C, f"vexpm1_{dtype}")
    tol = 3e-7 if dtype == "f32" else 1e-15
    lo, hi = (-87.0, 88.0) if dtype == "f32" else (-708.0, 709.0)
    xs = np.concatenate([np.linspace(lo, hi, 4001), np.linspace(-1, 1, 401),
                         [1e-9, -1e-9, 1e-30, -0.34657, 0.34657]])
    cast = np.float32 if dtype == "f32" else np.float64
    for x in xs:
        x = float(cast(x))
        assert abs(vexp(x) - math.exp(x)) <= tol * math.exp(x)
        if x != 0.0:
            assert abs(vexpm1(x) - math.expm1(x)) <= tol * abs(math.expm1(x))
    assert vexp(lo - 10) == 0.0 and vexp(hi + 10) == math.inf
    assert math.isnan(vexp(math.nan)) and vexpm1(-1e4) == -1.0


# ----------------------------------------------------------------------------- property test

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=25, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(B=st.integers(1, 3), K=st.integers(1, 4), D=st.integers(1, 12), H=st.integers(1, 4),
       W=st.integers(1, 80), seed=st.integers(0, 10_000), surface=st.booleans(),
       log_beta=st.floats(-4.0, 0.0), sdf_log_scale=st.floats(-4.0, 1.0),
       density=st.booleans(), weights=st.booleans())
def test_property_cpp_matches_reference(B, K, D, H, W, seed, surface, log_beta, sdf_log_scale,
                                        density, weights):
    """float32 cpp is within 1e-5 of the exact (float64) result, or at least as close
    to it as the float32 reference is (some random cases are ill-conditioned:
    a gradient that is a small difference of large terms)."""
    case = make_case(B, K, D, H, W, seed=seed, surface=surface, beta=10.0 ** log_beta,
                     sdf_scale=10.0 ** sdf_log_scale)
    if density:
        case["sdf"] = case["sdf"].abs()
    mode = "density" if density else "sdf"
    kw = dict(mode=mode, return_weights=weights)
    case64 = {k: v.double() for k, v in case.items()}
    out, grads = render_and_grad(case, "cpp", **kw)
    ref32, ref32_grads = render_and_grad(case, "torch", **kw)
    exact, exact_grads = render_and_grad(case64, "torch", **kw)
    for a, r, x in zip((*out, *grads), (*ref32, *ref32_grads), (*exact, *exact_grads)):
        if x is None:
            continue
        assert torch.isfinite(a).all()
        tol = max(TOL32, 4.0 * rel_err(r, x))
        assert close(a, x, tol), (rel_err(a, x), rel_err(r, x))
    assert_parity(case64, "cpp", tol=1e-10, **kw)


@pytest.mark.parametrize("backend", ["auto", "torch", "cpp", "triton"])
def test_mismatch_errors_name_both_arguments(backend):
    """A size inferred from one argument and checked on another names both, with shapes."""
    with pytest.raises(ValueError, match=r"t must have shape \[B, D\+1\] = \[2, 6\], sizes "
                                         r"taken from sdf of shape \(2, 5, 4, 5\)"):
        volume_render(torch.rand(2, 3, 6, 4, 5), torch.rand(2, 7), torch.ones(2, 4, 5),
                      sdf=torch.rand(2, 5, 4, 5), beta=torch.tensor(0.1), backend=backend)
    with pytest.raises(ValueError, match=r"ray_norm must have shape \[B, H, W\] = \[2, 3, 5\], "
                                         r"sizes taken from density of shape \(2, 6, 3, 5\)"):
        volume_render(None, torch.rand(2, 7), torch.ones(2, 4, 5),
                      density=torch.rand(2, 6, 3, 5), backend=backend)
    with pytest.raises(TypeError, match=r"t must have dtype torch.float64 \(like sdf\)"):
        volume_render(None, torch.rand(1, 3), torch.ones(1, 2, 2, dtype=torch.float64),
                      sdf=torch.rand(1, 2, 2, 2, dtype=torch.float64),
                      beta=torch.tensor(0.1), backend=backend)


def test_value_checks_run_on_cpu_and_on_request_elsewhere(monkeypatch):
    """The value checks sync with the host: on for CPU tensors, off on an accelerator
    unless MONONERD_CHECK_VALUES=1, off for meta tensors."""
    from mononerd.ops import _ext

    cuda = torch.device("cuda")
    assert _ext.value_checks(torch.device("cpu"))
    assert not _ext.value_checks(torch.device("meta"))
    monkeypatch.delenv("MONONERD_CHECK_VALUES", raising=False)
    assert not _ext.value_checks(cuda)
    monkeypatch.setenv("MONONERD_CHECK_VALUES", "1")
    assert _ext.value_checks(cuda)


if TRITON_OK:
    import triton
    import triton.language as tl

    from mononerd.ops.triton import volume_render as _tri_vr

    @triton.jit
    def _offset_probe(rn_ptr, beta_ptr, out_ptr, HW, K, D, BLOCK: tl.constexpr):
        """Stores, per batch item, the offset of its last element in [B, K, D, HW]."""
        pid, b, offs, mask, rn, inv_beta = _tri_vr._pixel_block(rn_ptr, beta_ptr, HW, BLOCK)
        tl.store(out_ptr + b, _tri_vr._plane(b, K - 1, K, D - 1, D, HW) + (HW - 1))


@pytest.mark.skipif(not TRITON_OK, reason="triton not runnable")
def test_triton_offsets_are_int64_past_2_31():
    """The kernels' element offsets at a size where B K D H W passes 2^31 (the KITTI
    frustum with K = 32 from B = 38): the batch index the kernels derive
    (``_pixel_block``) and the offset helper (``_plane``) give the exact offset of the
    last element of the last item, computed without allocating such a tensor (one
    probe program per batch item)."""
    B, K, D, HW = 38, 32, 72, 80 * 312
    assert B * K * D * HW > 2**31
    dev = device_for("triton")
    rn = torch.zeros(B * HW, device=dev)  # _pixel_block reads BLOCK ray norms per item
    out = torch.zeros(B, dtype=torch.int64, device=dev)
    _offset_probe[(1, B)](rn, torch.ones((), device=dev), out, HW, K, D, BLOCK=16)
    want = [((b * K + K - 1) * D + D - 1) * HW + HW - 1 for b in range(B)]
    assert out.tolist() == want
