"""Tests of mononerd.ops.frustum_to_voxel / sample_frustum (reference, cpp, triton)."""

from __future__ import annotations

import math

import pytest
import torch
from op_testing import TRITON_OK, device_for, rel_err

from mononerd.ops import VoxelGrid, backends, frustum_to_voxel, sample_frustum
from mononerd.ops.frustum_sampling import default_cam_from_grid

HAS_CPP = backends()["cpp"]
needs_cpp = pytest.mark.skipif(not HAS_CPP, reason="C++ extension not built")
needs_triton = pytest.mark.skipif(not TRITON_OK, reason="triton needs CUDA or TRITON_INTERPRET=1")

IMG = (21.0, 41.0)  # (H_img, W_img) spanned by the frustum
DEPTH = (2.0, 8.0)  # planes 0 .. D-1


rel = rel_err


def make_proj(B: int, dtype=torch.float32, seed: int = 0) -> torch.Tensor:
    """A different pinhole (with a baseline term, like KITTI P2) per batch item."""
    g = torch.Generator().manual_seed(seed)
    mats = []
    for _ in range(B):
        f = 45.0 + 15.0 * torch.rand((), generator=g).item()
        cx = 20.0 + 2.0 * torch.rand((), generator=g).item()
        cy = 10.0 + torch.rand((), generator=g).item()
        mats.append([[f, 0.0, cx, 0.6], [0.0, f, cy, 0.01], [0.0, 0.0, 1.0, 0.002]])
    return torch.tensor(mats, dtype=dtype)


GRID = VoxelGrid(x=(1.5, 9.5), y=(-4.0, 4.0), z=(-2.0, 1.5), voxel_size=(0.5, 0.4, 0.5))


def volumes(B=2, C=5, D=7, H=9, W=11, dtype=torch.float32, seed=0, cl=False):
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(B, C, D, H, W, generator=g, dtype=dtype)
    d = torch.randn(B, 1, D, H, W, generator=g, dtype=dtype)
    if cl:
        f = f.to(memory_format=torch.channels_last_3d)
    return f, d


def rotation_cam_from_grid(dtype=torch.float32) -> torch.Tensor:
    """The default frame, then a small yaw and an offset (a non-trivial affine map)."""
    a = 0.15
    yaw = torch.tensor([[math.cos(a), -math.sin(a), 0, 0.3], [math.sin(a), math.cos(a), 0, -0.2],
                        [0, 0, 1, 0.1], [0, 0, 0, 1]], dtype=torch.float64)
    return (default_cam_from_grid(torch.float64) @ yaw).to(dtype)


def run_grads(fn, inputs, g):
    leaves = [x.detach().clone().requires_grad_(True) if x is not None else None for x in inputs]
    out = fn(*leaves)
    wrt = [x for x in leaves if x is not None]
    return out, torch.autograd.grad(out, wrt, g)


# --------------------------------------------------------------------------- grid shape


def test_voxel_grid_kitti_shape():
    grid = VoxelGrid(x=(2, 59.6), y=(-30.4, 30.4), z=(-3, 1), voxel_size=(0.2, 0.2, 0.2))
    assert grid.shape == (20, 304, 288)
    xs, ys, zs = grid.centres(torch.float64)
    assert xs[0].item() == pytest.approx(2.1) and xs[-1].item() == pytest.approx(59.5)
    assert VoxelGrid(x=(0, 1), y=(0, 1), z=(0, 1), voxel_size=0.5).shape == (2, 2, 2)


def test_reference_matches_manual_projection():
    """One voxel, projected by hand, sampled by hand (trilinear, align_corners)."""
    B, C, D, H, W = 1, 2, 4, 5, 6
    f = torch.randn(B, C, D, H, W, dtype=torch.float64)
    proj = torch.tensor([[[10.0, 0, 2.5, 0], [0, 10.0, 2.0, 0], [0, 0, 1, 0]]], dtype=torch.float64)
    grid = VoxelGrid(x=(3.0, 3.2), y=(-0.1, 0.1), z=(-0.2, 0.0), voxel_size=(0.2, 0.2, 0.2))
    out = frustum_to_voxel(f, proj, (9.0, 11.0), (2.0, 5.0), grid, backend="torch")
    x, y, z = 3.1, 0.0, -0.1  # centre; camera: (-y, -z, x)
    X, Y, Z = -y, -z, x
    u, v = (10 * X + 2.5 * Z) / Z, (10 * Y + 2.0 * Z) / Z
    fw, fh, fd = u * (W - 1) / 10.0, v * (H - 1) / 8.0, (Z - 2.0) / 3.0 * (D - 1)
    expect = torch.zeros(C, dtype=torch.float64)
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                d0, h0, w0 = math.floor(fd) + a, math.floor(fh) + b, math.floor(fw) + c
                wt = ((fd - math.floor(fd)) if a else 1 - (fd - math.floor(fd))) * \
                     ((fh - math.floor(fh)) if b else 1 - (fh - math.floor(fh))) * \
                     ((fw - math.floor(fw)) if c else 1 - (fw - math.floor(fw)))
                expect += wt * f[0, :, d0, h0, w0]
    torch.testing.assert_close(out[0, :, 0, 0, 0], expect)


# --------------------------------------------------------------------------- cpp vs reference


@needs_cpp
@pytest.mark.parametrize("cl", [False, True], ids=["ncdhw", "channels_last"])
@pytest.mark.parametrize("gated", [False, True], ids=["plain", "density"])
@pytest.mark.parametrize("cam", ["default", "4x4", "Bx4x4"])
@pytest.mark.parametrize("C", [5, 16])
def test_cpp_matches_reference_float32(cl, gated, cam, C):
    f, d = volumes(C=C, cl=cl)
    d = d if gated else None
    B = f.shape[0]
    proj = make_proj(B)
    M = None
    if cam == "4x4":
        M = rotation_cam_from_grid()
    elif cam == "Bx4x4":
        M = torch.stack([rotation_cam_from_grid(), default_cam_from_grid()])

    def op(backend):
        return lambda f_, d_: frustum_to_voxel(f_, proj, IMG, DEPTH, GRID, density=d_,
                                               cam_from_grid=M, backend=backend)

    ref = op("torch")(f, d)
    assert (ref != 0).float().mean() > 0.2  # the grid really samples the frustum
    g = torch.randn_like(ref)
    ref, gref = run_grads(op("torch"), [f, d], g)
    out, gout = run_grads(op("cpp"), [f, d], g)
    assert out.shape == (B, C, *GRID.shape)
    assert rel(out, ref) <= 1e-5
    for a, b in zip(gout, gref):
        assert rel(a, b) <= 1e-5
    if cl:  # the output and the features' gradient keep the channels-last layout
        assert out.is_contiguous(memory_format=torch.channels_last_3d)
        assert gout[0].is_contiguous(memory_format=torch.channels_last_3d)
    else:
        assert out.is_contiguous() and gout[0].is_contiguous()


@needs_cpp
@pytest.mark.parametrize("cl", [False, True])
def test_cpp_density_gradient_at_small_gates(cl):
    """Where tanh(density) is (nearly) 0 the density gradient is still right (the fused
    backward re-gathers the feature samples; nothing is divided by the gate)."""
    f, d = volumes(C=6, cl=cl)
    d = d * 1e-6
    d[0] = 0.0
    proj = make_proj(2)

    def op(backend):
        return lambda a, b: frustum_to_voxel(a, proj, IMG, DEPTH, GRID, density=b,
                                             backend=backend)

    g = torch.randn(2, 6, *GRID.shape)
    ref, gref = run_grads(op("torch"), [f, d], g)
    out, gout = run_grads(op("cpp"), [f, d], g)
    assert torch.all(out[0] == 0)
    assert rel(out, ref) <= 1e-5
    assert all(rel(a, b) <= 1e-5 for a, b in zip(gout, gref))
    assert gout[1][0].abs().sum() > 0  # the gate still receives a gradient at 0


@needs_cpp
@pytest.mark.parametrize("cl", [False, True], ids=["ncdhw", "channels_last"])
@pytest.mark.parametrize("g_layout", ["contiguous", "channels_last", "strided"])
@pytest.mark.parametrize("wrt", ["features", "density", "both"])
def test_cpp_backward_paths(cl, g_layout, wrt):
    """Every pairing of the features' layout, the upstream gradient's layout and the
    inputs that need a gradient: the CPU backward scatters vector over C or channel
    by channel, and re-gathers sum_c G_c s_c next to the vector scatter or in a
    channel pass. Ten planes: three slabs, items on both sides of the slab borders."""
    f, d = volumes(C=7, D=10, cl=cl)
    proj = make_proj(2)
    shape = (2, 7, *GRID.shape)
    gen = torch.Generator().manual_seed(2)
    if g_layout == "strided":  # no unit stride anywhere
        g = torch.randn(*shape[:-1], 2 * shape[-1], generator=gen)[..., ::2]
    else:
        g = torch.randn(*shape, generator=gen)
        if g_layout == "channels_last":
            g = g.to(memory_format=torch.channels_last_3d)

    def grads(backend, dt=torch.float32):
        fl = f.detach().to(dt).requires_grad_(wrt != "density")
        dl = d.detach().to(dt).requires_grad_(wrt != "features")
        out = frustum_to_voxel(fl, proj.to(dt), IMG, DEPTH, GRID, density=dl, backend=backend)
        return torch.autograd.grad(out, [x for x in (fl, dl) if x.requires_grad], g.to(dt))

    # Against the float64 reference (the float32 one is itself ~1e-6 off).
    got, want = grads("cpp"), grads("torch", torch.float64)
    assert len(got) == (2 if wrt == "both" else 1)
    for a, b in zip(got, want):
        assert rel(a, b) <= 1e-5


@needs_cpp
def test_cpp_batch_items_use_their_own_projection():
    f, d = volumes(B=3)
    proj = make_proj(3, seed=3)
    out = frustum_to_voxel(f, proj, IMG, DEPTH, GRID, density=d, backend="cpp")
    for b in range(3):
        one = frustum_to_voxel(f[b:b + 1], proj[b:b + 1], IMG, DEPTH, GRID, density=d[b:b + 1],
                               backend="cpp")
        torch.testing.assert_close(out[b:b + 1], one, rtol=0, atol=0)
    assert rel(out[0], out[1]) > 0.1


@needs_cpp
@pytest.mark.parametrize("C", [1, 3, 12])
def test_cpp_sample_frustum_matches_reference(C):
    f, _ = volumes(B=2, C=C)
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(2, 300, 3, generator=g) * torch.tensor([2.0, 1.0, 2.0]) + \
        torch.tensor([0.0, 0.0, 5.0])
    proj = make_proj(2)
    ref = sample_frustum(f, pts, proj, IMG, DEPTH, backend="torch")
    gg = torch.randn_like(ref)
    ref, gref = run_grads(lambda v: sample_frustum(v, pts, proj, IMG, DEPTH, backend="torch"),
                          [f], gg)
    out, gout = run_grads(lambda v: sample_frustum(v, pts, proj, IMG, DEPTH, backend="cpp"),
                          [f], gg)
    assert out.shape == (2, C, 300)
    assert rel(out, ref) <= 1e-5 and rel(gout[0], gref[0]) <= 1e-5


@needs_cpp
def test_cpp_kitti_like_float32():
    """KITTI-like camera and grid at a reduced resolution, 32 channels (the vector and
    transpose paths), both layouts. At a 1248-pixel image the float32 reference is itself
    ~1e-5 off (grid_sample takes float32 normalised coordinates: ~2e-5 of a column), so
    both are compared with the float64 reference on the same data; the fused kernel
    computes its coordinates in float64 and stays ~1e-7 from it."""
    fx, cx, cy, tx, ty, tz = 721.5377, 609.5593, 172.854 - 55, 44.85728, 0.2163791, 0.002745884
    proj = torch.tensor([[[fx, 0, cx, tx], [0, fx, cy, ty - 55 * tz], [0, 0, 1, tz]]])
    grid = VoxelGrid(x=(2, 59.6), y=(-30.4, 30.4), z=(-3, 1), voxel_size=(0.8, 0.8, 0.4))
    g = torch.Generator().manual_seed(0)
    f = torch.randn(1, 32, 18, 20, 78, generator=g)
    d = torch.randn(1, 1, 18, 20, 78, generator=g)
    depth = (2.0, 2.0 + 17 * 3.2)

    def op(backend, dt):
        return lambda a, b: frustum_to_voxel(a, proj.to(dt), (320, 1248), depth, grid,
                                             density=b, backend=backend)

    gg = torch.randn(op("torch", torch.float32)(f, d).shape, generator=g)
    for feats in (f, f.to(memory_format=torch.channels_last_3d)):
        r64, g64 = run_grads(op("torch", torch.float64), [feats.double(), d.double()],
                             gg.double())
        r32, _ = run_grads(op("torch", torch.float32), [feats, d], gg)
        out, gout = run_grads(op("cpp", torch.float32), [feats, d], gg)
        assert rel(out, r64) <= 1e-6
        assert all(rel(a, b) <= 1e-6 for a, b in zip(gout, g64))
        assert rel(r32, r64) <= 5e-5  # the float32 reference's own error, for the record


@needs_cpp
def test_cpp_any_strides():
    """Sliced / expanded inputs take the generic path and give the same values."""
    f, d = volumes(B=1, C=10)
    f_sl = f[:, ::2]  # channel stride 2
    d_exp = d[:, :, :, :, :1].expand(1, 1, 7, 9, 11)  # stride 0 along W
    proj = make_proj(1)
    ref = frustum_to_voxel(f_sl, proj, IMG, DEPTH, GRID, density=d_exp, backend="torch")
    out = frustum_to_voxel(f_sl, proj, IMG, DEPTH, GRID, density=d_exp, backend="cpp")
    assert rel(out, ref) <= 1e-5


# --------------------------------------------------------------------------- float64 gradcheck


@needs_cpp
@pytest.mark.parametrize("cl", [False, True])
def test_cpp_gradcheck_float64(cl):
    f, d = volumes(B=2, C=3, D=4, H=5, W=6, dtype=torch.float64, cl=cl)
    grid = VoxelGrid(x=(2.0, 6.0), y=(-2.0, 2.0), z=(-1.0, 1.0), voxel_size=(1.0, 1.0, 1.0))
    proj = make_proj(2, dtype=torch.float64)
    f.requires_grad_(True)
    d.requires_grad_(True)

    def fn(a, b):
        return frustum_to_voxel(a, proj, (11.0, 21.0), (2.5, 6.5), grid, density=b,
                                cam_from_grid=rotation_cam_from_grid(torch.float64),
                                backend="cpp")

    assert torch.autograd.gradcheck(fn, (f, d), eps=1e-6, atol=1e-7)


@needs_cpp
def test_cpp_gradcheck_sample_frustum_float64():
    f, _ = volumes(B=1, C=2, D=4, H=5, W=6, dtype=torch.float64)
    pts = torch.randn(1, 40, 3, dtype=torch.float64) + torch.tensor([0.0, 0.0, 4.0],
                                                                    dtype=torch.float64)
    proj = make_proj(1, dtype=torch.float64)
    f.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a: sample_frustum(a, pts, proj, (11.0, 21.0), (2.5, 6.5), backend="cpp"), (f,),
        eps=1e-6, atol=1e-7)


# --------------------------------------------------------------------------- triton (interpreter)


def assert_triton_matches_reference(op, inputs, tol=1e-5):
    """``op(backend)`` -> a function of ``inputs``: triton's output and input gradients
    (for one random upstream gradient) within ``tol`` of the torch reference's."""
    g = torch.randn_like(op("torch")(*inputs))
    ref, gref = run_grads(op("torch"), inputs, g)
    out, gout = run_grads(op("triton"), inputs, g)
    assert rel(out, ref) <= tol
    assert all(rel(a, b) <= tol for a, b in zip(gout, gref))


@needs_triton
@pytest.mark.parametrize("cl", [False, True])
def test_triton_matches_reference(cl):
    dev = device_for("triton")
    f, d = volumes(B=2, C=3, D=5, H=6, W=7, cl=cl)
    f, d = f.to(dev), d.to(dev)
    grid = VoxelGrid(x=(2.0, 7.0), y=(-2.0, 2.0), z=(-1.0, 1.0), voxel_size=(0.5, 0.5, 1.0))
    proj = make_proj(2).to(dev)
    M = torch.stack([rotation_cam_from_grid(), default_cam_from_grid()]).to(dev)

    def op(backend):
        return lambda a, b: frustum_to_voxel(a, proj, (11.0, 21.0), (2.5, 6.5), grid, density=b,
                                             cam_from_grid=M, backend=backend)

    assert_triton_matches_reference(op, [f, d])


@needs_triton
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the interpreter's numpy meets inf/NaN
def test_triton_at_gpu_block_sizes_with_several_programs_and_tails(monkeypatch):
    """The launch the GPU gets (32 items a program with more than 32 channels, channel
    blocks of 32), here in the interpreter: 7 item programs with a tail of 8 items and 2
    channel blocks with a tail of 5 channels, forward and backward equal to the
    reference."""
    from mononerd.ops.triton import frustum_sampling as tri

    monkeypatch.setattr(tri, "_interpret", lambda: False)
    dev = device_for("triton")
    f, d = volumes(B=1, C=37, D=4, H=5, W=6)
    f, d = f.to(dev), d.to(dev)
    grid = VoxelGrid(x=(2.0, 7.0), y=(-2.5, 2.5), z=(-1.0, 1.0), voxel_size=(1.0, 0.5, 0.5))
    assert math.prod(grid.shape) == 200 and tri._launch_shape(f, None, (1, 37, *grid.shape))[
        5:] == (32, 32, 2)
    proj = make_proj(1).to(dev)

    def op(backend):
        return lambda a, b: frustum_to_voxel(a, proj, (11.0, 21.0), (2.5, 6.5), grid, density=b,
                                             backend=backend)

    assert_triton_matches_reference(op, [f, d])


def test_triton_constants_are_uploaded_once():
    pytest.importorskip("triton")
    from mononerd.ops.triton import constant, device_guard

    a = constant([1.0, 2.5], torch.float64, torch.device("cpu"))
    assert a is constant((1, 2.5), torch.float64, "cpu") and a.tolist() == [1.0, 2.5]
    assert constant([1.0, 2.0], torch.float64, "cpu") is not a
    with device_guard(a):  # a no-op off CUDA
        pass


@needs_triton
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the interpreter's numpy meets inf/NaN
def test_triton_sample_frustum():
    dev = device_for("triton")
    f, _ = volumes(B=1, C=2, D=5, H=6, W=7)
    f = f.to(dev)
    pts = (torch.randn(1, 64, 3) + torch.tensor([0.0, 0.0, 4.0])).to(dev)
    pts[0, :4] = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [math.inf, 0, 4.0],
                               [math.nan, 0, 4.0]])
    proj = make_proj(1).to(dev)

    def op(backend):
        return lambda v: sample_frustum(v, pts, proj, (11.0, 21.0), (2.5, 6.5), backend=backend)

    ref = op("torch")(f)
    g = torch.randn_like(ref)
    ref, gref = run_grads(op("torch"), [f], g)
    out, gout = run_grads(op("triton"), [f], g)
    assert rel(out, ref) <= 1e-5 and rel(gout[0], gref[0]) <= 1e-5
    assert torch.all(out[0, :, :4] == 0)


# --------------------------------------------------------------------------- edge cases

EDGE_BACKENDS = ["torch"] + (["cpp"] if HAS_CPP else [])


def simple_setup(D=4, H=5, W=6, C=2, dtype=torch.float64):
    """Identity-like camera: u = 10 X / Z + 2.5 Z / Z ... image 9 x 11 pixels."""
    g = torch.Generator().manual_seed(5)
    vol = torch.randn(1, C, D, H, W, generator=g, dtype=dtype)
    proj = torch.tensor([[[10.0, 0, 5.0, 0], [0, 10.0, 4.0, 0], [0, 0, 1, 0]]], dtype=dtype)
    return vol, proj, (9.0, 11.0), (2.0, 5.0)


def camera_point(u, v, z, proj):
    """The camera point that projects to pixel (u, v) at depth z (no baseline term)."""
    f, cx, cy = proj[0, 0, 0].item(), proj[0, 0, 2].item(), proj[0, 1, 2].item()
    return [(u - cx) * z / f, (v - cy) * z / f, z]


@pytest.mark.parametrize("backend", EDGE_BACKENDS)
def test_points_on_borders_planes_and_outside(backend):
    vol, proj, img, depth = simple_setup()
    H_img, W_img = img
    z0, z1 = depth
    pts = [
        camera_point(0.0, 0.0, z0, proj),  # corner pixel on the first plane: exactly F[0, 0, 0]
        camera_point(W_img - 1, H_img - 1, z1, proj),  # far corner: exactly F[D-1, H-1, W-1]
        camera_point(W_img - 1, 4.0, 3.0, proj),  # on the right border, between planes
        camera_point(-3.0, 4.0, 3.0, proj),  # left of the image by more than a column: 0
        camera_point(5.0, 4.0, z1 + 0.5, proj),  # beyond the last plane by half a plane
        camera_point(5.0, 4.0, z0 - 1.5, proj),  # before the first plane by > a plane: 0
        [0.3, 0.2, -2.0],  # behind the camera
        [0.0, 0.0, 0.0],  # z = 0
        [math.inf, 0.0, 3.0],  # at infinity
        [0.0, 0.0, math.inf],  # infinitely far
        [math.nan, 0.0, 3.0],  # not a number
    ]
    points = torch.tensor([pts], dtype=vol.dtype)
    vol = vol.requires_grad_(True)
    out = sample_frustum(vol, points, proj, img, depth, backend=backend)
    ref = sample_frustum(vol, points, proj, img, depth, backend="torch")
    torch.testing.assert_close(out, ref)
    torch.testing.assert_close(out[0, :, 0], vol[0, :, 0, 0, 0])
    torch.testing.assert_close(out[0, :, 1], vol[0, :, -1, -1, -1])
    assert torch.all(out[0, :, 3] == 0) and torch.all(out[0, :, 5] == 0)
    assert torch.all(out[0, :, 6:] == 0)  # exactly zero, no NaN
    # half a plane beyond the last one: half the weight of the last plane (zero padding)
    mid = sample_frustum(vol, torch.tensor([[camera_point(5.0, 4.0, z1, proj)]],
                                           dtype=vol.dtype), proj, img, depth, backend=backend)
    torch.testing.assert_close(out[0, :, 4], 0.5 * mid[0, :, 0])
    (grad,) = torch.autograd.grad(out.sum(), vol)
    assert torch.isfinite(grad).all()


@pytest.mark.parametrize("backend", EDGE_BACKENDS)
def test_invalid_points_have_no_gradient(backend):
    vol, proj, img, depth = simple_setup()
    points = torch.tensor([[[0.3, 0.2, -2.0], [0.0, 0.0, 0.0], [math.inf, 0, 3], [math.nan, 0, 3],
                            [0.0, 0.0, 100.0], [100.0, 0.0, 3.0]]], dtype=vol.dtype)
    vol = vol.requires_grad_(True)
    out = sample_frustum(vol, points, proj, img, depth, backend=backend)
    assert torch.all(out == 0)
    (grad,) = torch.autograd.grad(out, vol, torch.ones_like(out))
    assert torch.all(grad == 0)


@pytest.mark.parametrize("backend", EDGE_BACKENDS)
@pytest.mark.parametrize("size", [(1, 5, 6), (4, 1, 6), (4, 5, 1), (1, 1, 1)],
                         ids=["D1", "H1", "W1", "all1"])
def test_size_one_axes_follow_grid_sample(backend, size):
    """A size-1 axis maps every finite coordinate to index 0 (F.grid_sample, align_corners):
    it is not interpolated and has no bounds."""
    D, H, W = size
    vol, proj, img, depth = simple_setup(D, H, W)
    g = torch.Generator().manual_seed(2)
    pts = torch.randn(1, 50, 3, generator=g, dtype=vol.dtype) + torch.tensor([0, 0, 3.5],
                                                                             dtype=vol.dtype)
    pts[0, 0] = torch.tensor(camera_point(5.0, 4.0, 50.0, proj))  # far beyond the last plane
    vol = vol.requires_grad_(True)
    out = sample_frustum(vol, pts, proj, img, depth, backend=backend)
    ref = sample_frustum(vol, pts, proj, img, depth, backend="torch")
    torch.testing.assert_close(out, ref)
    if D == 1:  # the single plane is seen at every depth
        assert torch.all(out[0, :, 0] != 0)
    if size == (1, 1, 1):  # every valid point samples the single cell
        expect = vol[:, :, 0, 0, 0, None].expand_as(out) * (pts[:, None, :, 2] > 0)
        torch.testing.assert_close(out, expect)
    gg = torch.randn_like(out)
    (g1,) = torch.autograd.grad(out, vol, gg)
    (g2,) = torch.autograd.grad(ref, vol, gg)
    torch.testing.assert_close(g1, g2)


@pytest.mark.parametrize("backend", EDGE_BACKENDS)
def test_empty_point_set(backend):
    vol, proj, img, depth = simple_setup()
    vol = vol.requires_grad_(True)
    out = sample_frustum(vol, torch.zeros(1, 0, 3, dtype=vol.dtype), proj, img, depth,
                         backend=backend)
    assert out.shape == (1, 2, 0)
    (grad,) = torch.autograd.grad(out.sum(), vol)
    assert torch.all(grad == 0)


@pytest.mark.parametrize("backend", EDGE_BACKENDS)
def test_empty_batch(backend):
    f = torch.randn(0, 3, 4, 5, 6, requires_grad=True)
    out = frustum_to_voxel(f, torch.zeros(0, 3, 4), IMG, DEPTH, GRID, backend=backend)
    assert out.shape == (0, 3, *GRID.shape)
    pts = sample_frustum(f, torch.zeros(0, 7, 3), torch.zeros(0, 3, 4), IMG, DEPTH,
                         backend=backend)
    assert pts.shape == (0, 3, 7)
    (grad,) = torch.autograd.grad(out.sum() + pts.sum(), f)
    assert grad.shape == f.shape


@pytest.mark.parametrize("backend", EDGE_BACKENDS)
def test_grid_outside_the_frustum(backend):
    f, d = volumes(B=1)
    f.requires_grad_(True)
    d.requires_grad_(True)
    behind = VoxelGrid(x=(-9.0, -1.0), y=(-4.0, 4.0), z=(-2.0, 1.5), voxel_size=0.5)
    far = VoxelGrid(x=(50.0, 60.0), y=(-4.0, 4.0), z=(-2.0, 1.5), voxel_size=0.5)
    for grid in (behind, far):
        out = frustum_to_voxel(f, make_proj(1), IMG, DEPTH, grid, density=d, backend=backend)
        assert torch.all(out == 0)
        gf, gd = torch.autograd.grad(out.sum(), [f, d])
        assert torch.all(gf == 0) and torch.all(gd == 0)


# --------------------------------------------------------------------------- determinism


@needs_cpp
@pytest.mark.parametrize("cl", [False, True])
def test_cpp_backward_is_deterministic(cl):
    f, d = volumes(B=2, C=9, D=13, H=9, W=11, cl=cl)
    proj = make_proj(2)
    grid = VoxelGrid(x=(1.5, 9.5), y=(-4.0, 4.0), z=(-2.0, 1.5), voxel_size=(0.1, 0.2, 0.25))
    g = torch.randn(2, 9, *grid.shape)
    pts = torch.randn(2, 2000, 3) + torch.tensor([0.0, 0.0, 5.0])

    def grads(threads):
        old = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            _, (gf, gd) = run_grads(
                lambda a, b: frustum_to_voxel(a, proj, IMG, DEPTH, grid, density=b,
                                              backend="cpp"), [f, d], g)
            _, (gp,) = run_grads(lambda a: sample_frustum(a, pts, proj, IMG, DEPTH,
                                                          backend="cpp"), [f],
                                 torch.ones(2, 9, 2000))
        finally:
            torch.set_num_threads(old)
        return gf, gd, gp

    one = grads(1)
    for other in (grads(2), grads(2), grads(3)):
        for a, b in zip(one, other):
            assert torch.equal(a, b)


# --------------------------------------------------------------------------- bad input


def bad_call(**over):
    f, d = volumes(B=1)
    kw = dict(features=f, proj=make_proj(1), image_size=IMG, depth_range=DEPTH, grid=GRID,
              density=d)
    kw.update(over)
    return frustum_to_voxel(kw.pop("features"), kw.pop("proj"), kw.pop("image_size"),
                            kw.pop("depth_range"), kw.pop("grid"), **kw)


@pytest.mark.parametrize("backend", EDGE_BACKENDS)
@pytest.mark.parametrize("over, exc, word", [
    (dict(features=torch.zeros(1, 5, 7, 9)), ValueError, "features"),
    (dict(features=torch.zeros(1, 5, 7, 9, 11, dtype=torch.int32)), TypeError, "features"),
    (dict(features=[1, 2]), TypeError, "features"),
    (dict(features=torch.zeros(1, 0, 7, 9, 11)), ValueError, "features"),
    (dict(density=torch.zeros(1, 2, 7, 9, 11)), ValueError, "density"),
    (dict(density=torch.zeros(1, 1, 7, 9, 10)), ValueError, "density"),
    (dict(density=torch.zeros(1, 1, 7, 9, 11, dtype=torch.float64)), TypeError, "density"),
    (dict(density=torch.zeros(1, 1, 7, 9, 11, device="meta")), ValueError, "density"),
    (dict(proj=torch.zeros(3, 4)), ValueError, "proj"),
    (dict(proj=torch.zeros(1, 4, 4)), ValueError, "proj"),
    (dict(proj=torch.zeros(2, 3, 4)), ValueError, "proj"),
    (dict(proj=torch.zeros(1, 3, 4, dtype=torch.float64)), TypeError, "proj"),
    (dict(depth_range=(3.0, 3.0)), ValueError, "depth_range"),
    (dict(depth_range=(3.0, math.inf)), ValueError, "depth_range"),
    (dict(depth_range=3.0), TypeError, "depth_range"),
    (dict(image_size=(1.0, 41.0)), ValueError, "image_size"),
    (dict(image_size=(21.0,)), TypeError, "image_size"),
    (dict(grid=(1, 2, 3)), TypeError, "grid"),
    (dict(cam_from_grid=torch.eye(3)), ValueError, "cam_from_grid"),
    (dict(cam_from_grid=torch.eye(4).expand(2, 4, 4)), ValueError, "cam_from_grid"),
    (dict(cam_from_grid=torch.eye(4, dtype=torch.float64)), TypeError, "cam_from_grid"),
    (dict(cam_from_grid="identity"), TypeError, "cam_from_grid"),
    (dict(backend="cuda"), ValueError, "backend"),
])
def test_bad_frustum_to_voxel_input(backend, over, exc, word):
    over = dict(over)
    over.setdefault("backend", backend)
    with pytest.raises(exc, match=word):
        bad_call(**over)


@pytest.mark.parametrize("kw, word", [
    (dict(x=(0, 1), y=(0, 1), z=(0, 1), voxel_size=(0.5, 0.0, 0.5)), "voxel_size"),
    (dict(x=(0, 1), y=(0, 1), z=(0, 1), voxel_size=-1.0), "voxel_size"),
    (dict(x=(1, 1), y=(0, 1), z=(0, 1), voxel_size=0.5), "empty"),
    (dict(x=(0, 1), y=(2, 1), z=(0, 1), voxel_size=0.5), "empty"),
    (dict(x=(0, math.nan), y=(0, 1), z=(0, 1), voxel_size=0.5), "x"),
])
def test_bad_voxel_grid(kw, word):
    with pytest.raises(ValueError, match=word):
        VoxelGrid(**kw)
    with pytest.raises(TypeError, match="voxel_size"):
        VoxelGrid(x=(0, 1), y=(0, 1), z=(0, 1), voxel_size="0.5")


@pytest.mark.parametrize("backend", EDGE_BACKENDS)
def test_bad_sample_frustum_input(backend):
    vol, proj, img, depth = simple_setup(dtype=torch.float32)
    pts = torch.zeros(1, 4, 3)
    with pytest.raises(ValueError, match="points"):
        sample_frustum(vol, torch.zeros(1, 4, 2), proj, img, depth, backend=backend)
    with pytest.raises(ValueError, match="points"):
        sample_frustum(vol, torch.zeros(4, 3), proj, img, depth, backend=backend)
    with pytest.raises(TypeError, match="points"):
        sample_frustum(vol, pts.double(), proj, img, depth, backend=backend)
    with pytest.raises(ValueError, match="volume"):
        sample_frustum(vol[0], pts, proj, img, depth, backend=backend)
    with pytest.raises(ValueError, match="depth_range"):
        sample_frustum(vol, pts, proj, img, (2.0, 2.0), backend=backend)
    with pytest.raises(ValueError, match="proj"):
        sample_frustum(vol, pts, proj[0], img, depth, backend=backend)


@needs_cpp
def test_cpp_kernel_rejects_bad_arrays():
    """The kernels check what they are given too (ValueError, never a crash)."""
    from mononerd.ops import _ext

    C = _ext.ext()
    f = torch.zeros(1, 2, 3, 4, 5).numpy()
    mats = torch.zeros(1, 4, 4, dtype=torch.float64).numpy()
    out = torch.zeros(1, 2, 1, 1, 3).numpy()
    geo = dict(grid_shape=(1, 1, 3), origin=(0.0, 0.0, 0.0), step=(1.0, 1.0, 1.0),
               image_size=(9.0, 11.0))
    sampling = C.FrustumSampling(**geo, depth_range=(2.0, 5.0))
    fwd = dict(features=f, density=None, mats=mats, points=None, sampling=sampling,
               num_threads=1)
    bwd = dict(fwd, g_out=out)
    C.frustum_sampling_forward(**fwd, out=out)
    with pytest.raises(TypeError):  # keywords only: the header is the contract
        C.frustum_sampling_forward(f, None, mats, None, sampling, out, 1)
    with pytest.raises(ValueError, match="out"):
        C.frustum_sampling_forward(**fwd, out=out[:, :1])
    with pytest.raises(ValueError, match="mats"):
        C.frustum_sampling_forward(**dict(fwd, mats=mats.astype("float32")), out=out)
    with pytest.raises(ValueError, match="depth_range"):
        flat = C.FrustumSampling(**geo, depth_range=(2.0, 2.0))
        C.frustum_sampling_forward(**dict(fwd, sampling=flat), out=out)
    with pytest.raises(ValueError, match="grad_features"):
        C.frustum_sampling_backward(**bwd, grad_features=f[:, :, ::2], grad_density=None)
    with pytest.raises(ValueError, match="grad_density"):
        C.frustum_sampling_backward(**bwd, grad_features=None, grad_density=f[:, :1])


# --------------------------------------------------------------------------- torch.compile


@needs_cpp
def test_torch_compile_fullgraph():
    f, d = volumes(B=1, C=4)
    f.requires_grad_(True)
    d.requires_grad_(True)
    proj = make_proj(1)
    pts = torch.randn(1, 30, 3) + torch.tensor([0.0, 0.0, 5.0])

    def fn(a, b):
        v = frustum_to_voxel(a, proj, IMG, DEPTH, GRID, density=b)
        return (v * v).sum() + sample_frustum(a, pts, proj, IMG, DEPTH).sum()

    compiled = torch.compile(fn, fullgraph=True, backend="aot_eager")
    ref = fn(f, d)
    got = compiled(f, d)
    torch.testing.assert_close(got, ref)
    for a, b in zip(torch.autograd.grad(got, [f, d]), torch.autograd.grad(ref, [f, d])):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("backend", ["auto", "torch", "cpp", "triton"])
def test_mismatch_errors_name_both_arguments(backend):
    grid = VoxelGrid((0, 1), (0, 1), (0, 1), 0.5)
    f64 = torch.rand(1, 2, 3, 4, 5, dtype=torch.float64)
    with pytest.raises(TypeError, match=r"proj must have dtype torch.float64 \(like features "
                                        r"\(torch.float64, shape \(1, 2, 3, 4, 5\)\)\)"):
        frustum_to_voxel(f64, torch.rand(1, 3, 4), (10.0, 10.0), (2.0, 5.0), grid,
                         density=torch.rand(1, 1, 3, 4, 5, dtype=torch.float64), backend=backend)
    with pytest.raises(ValueError, match=r"density must have shape .*sizes taken from features "
                                         r"of shape \(1, 2, 3, 4, 5\)"):
        frustum_to_voxel(f64, torch.rand(1, 3, 4, dtype=torch.float64), (10.0, 10.0), (2.0, 5.0),
                         grid, density=torch.rand(1, 1, 2, 4, 5, dtype=torch.float64),
                         backend=backend)
    with pytest.raises(ValueError, match=r"points must have shape \[B, N, 3\] = \[1, N, 3\], "
                                         r"sizes taken from volume"):
        sample_frustum(f64, torch.rand(2, 5, 3, dtype=torch.float64),
                       torch.rand(1, 3, 4, dtype=torch.float64), (10.0, 10.0), (2.0, 5.0),
                       backend=backend)


@pytest.mark.parametrize("with_points", [False, True], ids=["frustum_to_voxel", "sample_frustum"])
def test_opcheck_custom_ops(with_points):
    """Schema, fake kernels, autograd registration and the traced backward of the fused op
    (both public ops go through it: voxel grid or points)."""
    from mononerd.ops.frustum_sampling import _compose, _fused_forward

    torch.manual_seed(0)
    f = torch.randn(1, 2, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    d = None if with_points else torch.randn(1, 1, 3, 4, 5, dtype=torch.float64,
                                             requires_grad=True)
    P = torch.tensor([[[4.0, 0, 8.0, 0], [0, 4.0, 6.0, 0], [0, 0, 1.0, 0]]], dtype=torch.float64)
    if with_points:
        pts = torch.rand(1, 7, 3, dtype=torch.float64) * 3 + torch.tensor([0.0, 0.0, 2.5],
                                                                           dtype=torch.float64)
        args = (f, None, _compose(P, None), pts, [1, 1, 7], [0.0] * 3, [1.0] * 3, [13.0, 17.0],
                [2.0, 6.0], "cpp")
    else:
        grid = VoxelGrid((2, 6), (-2, 2), (-1, 1), 1.0)
        args = (f, d, _compose(P, default_cam_from_grid(torch.float64)), None, list(grid.shape),
                list(grid.origin), list(grid.voxel_size), [13.0, 17.0], [2.0, 6.0], "cpp")
    torch.library.opcheck(_fused_forward, args,
                          test_utils=("test_schema", "test_faketensor",
                                      "test_autograd_registration", "test_aot_dispatch_dynamic"))


# --------------------------------------------------------------------------- backward robustness

ALL_BACKENDS = EDGE_BACKENDS + (["triton"] if TRITON_OK else [])


def _tiny_case(dtype, seed=0):
    """A tiny gated case that the Triton interpreter runs in a few programs."""
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(1, 3, 4, 5, 6, generator=g, dtype=dtype)
    d = torch.randn(1, 1, 4, 5, 6, generator=g, dtype=dtype)
    proj = torch.tensor([[[10.0, 0, 5.0, 0], [0, 10.0, 4.0, 0], [0, 0, 1, 0]]], dtype=dtype)
    grid = VoxelGrid(x=(2.0, 5.0), y=(-1.5, 1.5), z=(-1.0, 1.0), voxel_size=(0.5, 0.5, 0.5))
    return f, d, proj, grid


@pytest.mark.parametrize("backend", ALL_BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("wrt", ["both", "density"])
def test_inplace_on_the_output(backend, dtype, wrt):
    """out.relu_() after the op (an in-place activation) gives the gradients of
    torch.relu(out): the backward does not read the forward output (bitwise, except on
    a GPU, where the Triton backward's atomics add in any order)."""
    f, d, proj, grid = _tiny_case(dtype)
    dev = device_for(backend)

    def grads(inplace):
        fl = f.to(dev).requires_grad_(wrt == "both")
        dl = d.to(dev).requires_grad_(True)
        out = frustum_to_voxel(fl, proj.to(dev), (9.0, 11.0), (2.0, 5.0), grid, density=dl,
                               backend=backend)
        out = out.relu_() if inplace else torch.relu(out)
        assert (out > 0).any() and (out == 0).any()
        return torch.autograd.grad((out * out).sum(), [x for x in (fl, dl) if x.requires_grad])

    for a, b in zip(grads(True), grads(False)):
        if backend == "triton" and dev.type == "cuda":  # atomic adds, in any order
            assert rel(a, b) <= 1e-6
        else:
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def _sech2(x: float) -> float:
    e = math.exp(-2.0 * abs(x))
    return 4.0 * e / (1.0 + e) ** 2


@pytest.mark.parametrize("backend", ALL_BACKENDS)
@pytest.mark.parametrize("dtype, xs, tol", [
    (torch.float32, (7.5, -7.5, 3.0, 0.4), 2e-5),
    (torch.float64, (13.0, -13.0, 20.0, 0.4), 1e-12),
], ids=["f32", "f64"])
def test_saturated_gate_gradient_is_exact_sech2(backend, dtype, xs, tol):
    """The density gradient uses sech^2(x) = 4 e / (1 + e)^2 (e = exp(-2|x|)), not
    1 - tanh(x)^2 of a rounded tanh, which cancels as the gate saturates (float32
    x = 7.5: relative error 0.12 with the fast tanh, 0.026 with torch's)."""
    dev = device_for(backend)
    proj = torch.tensor([[[10.0, 0, 5.0, 0], [0, 10.0, 4.0, 0], [0, 0, 1, 0]]], dtype=dtype)
    grid = VoxelGrid(x=(3.2, 3.4), y=(-0.07, 0.13), z=(-0.08, 0.12), voxel_size=0.2)  # one voxel
    for x in xs:
        f = torch.ones(1, 1, 4, 5, 6, dtype=dtype, device=dev, requires_grad=True)
        d = torch.full((1, 1, 4, 5, 6), x, dtype=dtype, device=dev, requires_grad=True)
        out = frustum_to_voxel(f, proj.to(dev), (9.0, 11.0), (2.0, 5.0), grid, density=d,
                               backend=backend)
        gf, gd = torch.autograd.grad(out.sum(), [f, d])
        # sum_k w_k sech^2 over sum_k w_k tanh: the weights cancel, sech^2 / tanh is left
        got = gd.sum().item() / gf.sum().item() * math.tanh(x)
        assert abs(got - _sech2(x)) <= tol * _sech2(x), (x, got, _sech2(x))


@needs_cpp
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("points", [False, True], ids=["frustum_to_voxel", "sample_frustum"])
def test_cpp_exception_in_a_task_raises_in_python(threads, points):
    """A failure inside the kernels' parallel region (here a std::bad_alloc from the
    test hook, as a failed buffer allocation) surfaces as a Python exception on the
    calling thread, in the forward and in the backward; the next call works."""
    from mononerd.ops import _ext

    f, d = volumes(B=1, C=4, D=10)
    proj = make_proj(1)
    pts = torch.randn(1, 500, 3) + torch.tensor([0.0, 0.0, 5.0])

    def run(a, b):
        if points:
            return sample_frustum(a, pts, proj, IMG, DEPTH, backend="cpp")
        return frustum_to_voxel(a, proj, IMG, DEPTH, GRID, density=b, backend="cpp")

    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    hook = _ext.ext().frustum_sampling_fail_task
    try:
        fl, dl = f.clone().requires_grad_(True), d.clone().requires_grad_(True)
        want = run(fl, dl)
        gwant = torch.autograd.grad(want.sum(), [fl] if points else [fl, dl])
        hook(0)
        with pytest.raises(MemoryError):
            run(fl, dl)
        hook(-1)
        out = run(fl, dl)
        hook(0)
        with pytest.raises(MemoryError):
            torch.autograd.grad(out.sum(), [fl] if points else [fl, dl])
        hook(-1)
        torch.testing.assert_close(run(fl, dl), want, rtol=0, atol=0)
        got = torch.autograd.grad(run(fl, dl).sum(), [fl] if points else [fl, dl])
        for a, b in zip(got, gwant):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    finally:
        hook(-1)
        torch.set_num_threads(old)


@needs_cpp
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("cl", [False, True], ids=["ncdhw", "channels_last"])
def test_cpp_kernels_flush_subnormals(threads, cl):
    """The kernels run with FTZ/DAZ (common/parallel.h), on one thread or several:
    subnormal features give exactly 0, where the reference gives ~1e-39; the caller's
    floating-point mode is restored afterwards."""
    f, d = volumes(B=1, C=4, cl=cl)
    f = (f.sign() * 1e-39).requires_grad_(True)  # subnormal in float32
    d = (d.abs() + 1.0).requires_grad_(True)
    proj = make_proj(1)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        ref = frustum_to_voxel(f, proj, IMG, DEPTH, GRID, density=d, backend="torch")
        out = frustum_to_voxel(f, proj, IMG, DEPTH, GRID, density=d, backend="cpp")
        (gd,) = torch.autograd.grad(out.sum(), [d])
    finally:
        torch.set_num_threads(old)
    assert (ref != 0).any()
    assert torch.all(out == 0) and torch.all(gd == 0)
    tiny = torch.tensor([1e-39])
    assert (tiny * 1.0).item() != 0.0  # not flushed outside the kernels


# --------------------------------------------------------------------------- overflowing arguments


@pytest.mark.parametrize("kw, word", [
    (dict(x=(0, 1), y=(0, 1), z=(0, 1), voxel_size=1e-320), "at most 2147483647"),
    (dict(x=(-1e308, 1e308), y=(0, 1), z=(0, 1), voxel_size=0.5), "x1 - x0 that overflows"),
    (dict(x=(0, 1), y=(0, 1), z=(-1e308, 1e308), voxel_size=0.5), "z1 - z0 that overflows"),
    (dict(x=(0, 3e9), y=(0, 1), z=(0, 1), voxel_size=1.0), "along x; at most 2147483647"),
    (dict(x=(0, 1e6), y=(0, 1e6), z=(0, 1e6), voxel_size=1.0), r"1000000 x 1000000 x 1000000 = "
                                                                r"1000000000000000000 voxels"),
])
def test_voxel_grid_rejects_overflowing_sizes(kw, word):
    """Sizes that overflow are a ValueError naming the argument and the accepted range
    (they raised OverflowError, or were accepted and failed later in torch)."""
    with pytest.raises(ValueError, match=word):
        VoxelGrid(**kw)


def test_voxel_grid_largest_accepted():
    assert VoxelGrid(x=(0, 2**31 - 1), y=(0, 1), z=(0, 1), voxel_size=1.0).shape == \
        (1, 1, 2**31 - 1)


@pytest.mark.parametrize("backend", ALL_BACKENDS)
@pytest.mark.parametrize("depth", [(-1e308, 1e308), (0.0, 1e-320), (1e308, -1e308)])
def test_depth_range_with_overflowing_span(backend, depth):
    """z_last - z_first (or its reciprocal) overflowing is a ValueError on every
    backend, from both ops (cpp raised without the op's name, torch/triton returned)."""
    dev = device_for(backend)
    f, d, proj, grid = _tiny_case(torch.float32)
    f, d, proj = f.to(dev), d.to(dev), proj.to(dev)
    with pytest.raises(ValueError, match=r"frustum_to_voxel: depth_range .*finite difference"):
        frustum_to_voxel(f, proj, (9.0, 11.0), depth, grid, density=d, backend=backend)
    pts = torch.zeros(1, 3, 3, device=dev)
    with pytest.raises(ValueError, match=r"sample_frustum: depth_range .*finite difference"):
        sample_frustum(f, pts, proj, (9.0, 11.0), depth, backend=backend)


# ------------------------------------------------------------------ upstream gradient layouts


def _grad_layouts(shape, gen, dtype):
    """The same upstream gradient values in several layouts: dense, broadcast (stride
    0: all of it, as out.sum() gives, or along the channels), transposed and sliced."""
    dense = torch.randn(shape, generator=gen, dtype=dtype)
    perm = (0, *range(2, len(shape)), 1)  # channels last, then permuted back
    inv = (0, len(shape) - 1, *range(1, len(shape) - 1))
    wide = torch.randn(*shape[:-1], 2 * shape[-1], generator=gen, dtype=dtype)
    return {
        "dense": dense,
        "broadcast_all": torch.full((), 0.7, dtype=dtype).expand(shape),
        "broadcast_c": dense[:, :1].expand(shape),
        "transposed": dense.permute(perm).contiguous().permute(inv),
        "sliced": wide[..., ::2],
    }


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the interpreter's numpy on masked lanes
@pytest.mark.parametrize("backend", ALL_BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("cl", [False, True], ids=["ncdhw", "channels_last"])
@pytest.mark.parametrize("points", [False, True], ids=["frustum_to_voxel", "sample_frustum"])
def test_upstream_gradient_layouts(backend, dtype, cl, points):
    """A broadcast, transposed or sliced upstream gradient gives the gradients of the
    same values laid out densely (bitwise on cpp: the same arithmetic)."""
    dev = device_for(backend)
    f, d, proj, grid = _tiny_case(dtype)
    if cl:
        f = f.to(memory_format=torch.channels_last_3d)
    f, d, proj = f.to(dev), d.to(dev), proj.to(dev)
    gen = torch.Generator().manual_seed(4)
    pts = (torch.randn(1, 40, 3, generator=gen, dtype=dtype) + torch.tensor(
        [0.0, 0.0, 3.5], dtype=dtype)).to(dev)

    def run(a, b):
        if points:
            return sample_frustum(a, pts, proj, (9.0, 11.0), (2.0, 5.0), backend=backend)
        return frustum_to_voxel(a, proj, (9.0, 11.0), (2.0, 5.0), grid, density=b,
                                backend=backend)

    fl, dl = f.clone().requires_grad_(True), d.clone().requires_grad_(True)
    wrt = [fl] if points else [fl, dl]
    out = run(fl, dl)
    layouts = _grad_layouts(tuple(out.shape), gen, dtype)
    for name, g in layouts.items():
        g = g.to(dev)
        got = torch.autograd.grad(out, wrt, g, retain_graph=True)
        want = torch.autograd.grad(out, wrt, g.contiguous(), retain_graph=True)
        for a, b in zip(got, want):
            if backend == "cpp":
                torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
            else:
                assert rel(a, b) <= 1e-6, name
    # the gradient of out.sum() itself
    got = torch.autograd.grad(out.sum(), wrt, retain_graph=True)
    want = torch.autograd.grad(out, wrt, torch.ones_like(out))
    for a, b in zip(got, want):
        assert rel(a, b) <= 1e-6


# --------------------------------------------------------------------------- kernel paths


def _path_case(name: str):
    """(op(backend, dtype) -> (output, gradients), the kernel paths the case must run)."""
    gen = torch.Generator().manual_seed(5)
    cl = name.startswith("cl")
    f, d = volumes(C=1 if "one_channel" in name else 6, D=10, cl=cl)
    proj = make_proj(2)
    if "points" in name:
        n = 1 if "single" in name else 60  # 60 points: sparse in a 10 x 9 x 11 frustum
        z = DEPTH[0] + (DEPTH[1] - DEPTH[0]) * torch.rand(2, n, generator=gen)
        pts = torch.stack([(torch.rand(2, n, generator=gen) - 0.5) * z * 0.8,
                           (torch.rand(2, n, generator=gen) - 0.5) * z * 0.4, z], dim=-1)

        def op(backend, dt):
            vol = f.detach().to(dt).requires_grad_(True)
            out = sample_frustum(vol, pts.to(dt), proj.to(dt), IMG, DEPTH, backend=backend)
            return out, torch.autograd.grad(out, [vol], torch.ones_like(out))
        return op

    grid = GRID
    if "behind" in name:  # the first tiles along x lie behind the camera
        grid = VoxelGrid(x=(-12.0, 8.0), y=(-4.0, 4.0), z=(-2.0, 1.5),
                         voxel_size=(0.5, 0.4, 0.5))
    if "wide" in name:  # 80 grid columns: several blocks of the separable backward
        grid = VoxelGrid(x=(1.5, 9.5), y=(-4.0, 4.0), z=(-2.0, 1.5), voxel_size=(0.1, 0.4, 0.5))
    if "shallow" in name:  # the grid covers depths 5-7 of 2-8: the other planes get 0
        grid = VoxelGrid(x=(5.0, 7.0), y=(-2.0, 2.0), z=(-1.0, 1.0), voxel_size=(0.5, 0.4, 0.5))
    if "coarse" in name:  # few voxels, far apart in the frustum: sparse backward tiles
        grid = VoxelGrid(x=(1.5, 9.5), y=(-4.0, 4.0), z=(-2.0, 1.5), voxel_size=2.0)
    gated = "ungated" not in name
    # a yawed camera: the depth depends on y too, a projection the separable path does not take
    cam = rotation_cam_from_grid(torch.float64) if "tilted" in name else None
    shape = (2, f.shape[1], *grid.shape)
    if "g_strided" in name:
        g = torch.randn(*shape[:-1], 2 * shape[-1], generator=gen)[..., ::2]
    elif "g_sum" in name:
        g = torch.ones(()).expand(shape)  # the gradient of out.sum()
    else:
        g = torch.randn(*shape, generator=gen)
        if cl:
            g = g.to(memory_format=torch.channels_last_3d)

    def op(backend, dt):
        fl = f.detach().to(dt).requires_grad_("density_only" not in name)
        dl = d.detach().to(dt).requires_grad_(gated) if gated else None
        out = frustum_to_voxel(fl, proj.to(dt), IMG, DEPTH, grid, density=dl, backend=backend,
                               cam_from_grid=None if cam is None else cam.to(dt))
        wrt = [x for x in (fl, dl) if x is not None and x.requires_grad]
        return out, torch.autograd.grad(out, wrt, g.to(dt))
    return op


# case -> the paths (kernel_cpu.h, enum Path) it must run
PATH_CASES = {
    # the default camera (separable projection) with NCDHW features: separable_cpu.cpp
    "ncdhw": ["forward_separable", "backward_separable", "backward_separable_g_lines"],
    "ncdhw_ungated_g_sum": ["forward_separable", "backward_separable_g_fill"],
    "ncdhw_g_strided": ["backward_separable_g_strided"],
    "ncdhw_density_only": ["backward_separable"],
    "ncdhw_behind": ["forward_separable", "backward_separable"],
    "ncdhw_one_channel": ["forward_separable", "backward_separable"],
    "ncdhw_wide": ["forward_separable", "backward_separable"],  # 3 blocks, 2 phases
    "ncdhw_shallow": ["forward_separable", "backward_separable"],  # planes no block writes
    # a tilted camera (not separable) with NCDHW features: the box and sparse paths
    "ncdhw_tilted": ["forward_box", "backward_gather_transpose", "backward_vector_grad_dot",
                     "backward_box"],
    "ncdhw_tilted_ungated_g_strided": ["forward_box", "backward_gather_strided",
                                       "backward_vector_grad", "backward_box"],
    "ncdhw_tilted_density_only": ["backward_vector_dot", "backward_box"],
    "ncdhw_tilted_behind": ["forward_empty_tile", "forward_box"],
    "ncdhw_tilted_coarse": ["backward_channel_grad_dot"],
    "ncdhw_tilted_coarse_density_only": ["backward_channel_dot"],
    "cl": ["forward_channels_last_rows", "backward_gather_rows", "backward_vector_grad_dot"],
    "cl_ungated_g_sum": ["forward_channels_last_rows", "backward_gather_fill",
                         "backward_vector_grad"],
    "cl_points": ["forward_channels_last_to_strided", "backward_vector_grad"],
    "cl_points_single": ["forward_channels_last_direct"],
    "ncdhw_points": ["forward_sparse_tile", "backward_gather_transpose", "backward_channel_grad"],
    "ncdhw_points_one_channel": ["forward_one_channel"],
}


@needs_cpp
def test_every_kernel_path_runs_and_matches_the_reference():
    """Each code path of the CPU kernels (chosen per call or per tile from the layouts
    and the sparsity; counted by the kernels) is run by a case here, and each case
    matches the float64 reference: a path that no case reaches fails this test."""
    from mononerd.ops import _ext

    counts = _ext.ext().frustum_sampling_path_counts
    counts(reset=True)
    seen = set()
    for name, paths in PATH_CASES.items():
        op = _path_case(name)
        want_out, want_g = op("torch", torch.float64)
        counts(reset=True)
        out, got_g = op("cpp", torch.float32)
        ran = {p for p, n in counts(reset=True).items() if n > 0}
        missing = set(paths) - ran
        assert not missing, f"{name}: did not run {sorted(missing)} (ran {sorted(ran)})"
        seen |= ran
        assert rel(out, want_out) <= 1e-5, name
        assert len(got_g) == len(want_g)
        for a, b in zip(got_g, want_g):
            assert rel(a, b) <= 1e-5, name
    assert seen == set(counts()), f"paths no case runs: {sorted(set(counts()) - seen)}"


def test_a_projection_with_a_singular_left_3x3_is_refused():
    """Rank-1 ``proj`` (the outside fuzzing case: B=1, C=33, D=1, features 2 x 5, image
    (2, 20), 33 points, float64) defines no frustum: both ops refuse it, naming proj."""
    g = torch.Generator().manual_seed(0)
    u = torch.rand(3, 1, generator=g, dtype=torch.float64)
    v = torch.rand(1, 4, generator=g, dtype=torch.float64)
    singular = (u @ v)[None]  # [1, 3, 4], left 3x3 of rank 1
    vol = torch.rand(1, 33, 1, 2, 5, generator=g, dtype=torch.float64)
    pts = torch.rand(1, 33, 3, generator=g, dtype=torch.float64) * 10
    grid = VoxelGrid(x=(2.0, 4.0), y=(-1.0, 1.0), z=(-1.0, 1.0), voxel_size=(1.0, 1.0, 1.0))
    good = torch.tensor([[[20.0, 0, 10, 0], [0, 20, 1, 0], [0, 0, 1, 0]]], dtype=torch.float64)
    for backend in ("torch",) + (("cpp",) if backends()["cpp"] else ()):
        with pytest.raises(ValueError, match=r"sample_frustum: proj\[0\]\[:, :3\] must be "
                                             r"invertible"):
            sample_frustum(vol, pts, singular, (2, 20), (1.0, 10.0), backend=backend)
        with pytest.raises(ValueError, match=r"frustum_to_voxel: proj\[0\]\[:, :3\] must be "
                                             r"invertible"):
            frustum_to_voxel(vol, singular, (2, 20), (1.0, 10.0), grid, backend=backend)
        sample_frustum(vol, pts, good, (2, 20), (1.0, 10.0), backend=backend)  # fine
