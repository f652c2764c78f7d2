r"""Trilinear sampling of a camera frustum at projected 3-D points.

Two public ops share one kernel:

- :func:`frustum_to_voxel` turns the frustum volume into a regular voxel grid
  (MonoNeRD, "Voxel Features Generation"): every voxel centre is taken to the
  rectified camera frame, projected with ``proj`` and sampled trilinearly from the
  features and, optionally, the density; the features are gated,
  ``V = sample(F) * tanh(sample(density))``.
- :func:`sample_frustum` samples a volume at arbitrary camera-frame points (the
  SDF loss at LiDAR points, rendering from the other stereo view).

Semantics (the ``"torch"`` reference below is exactly this). A camera point
:math:`X` has pixel :math:`u = P_0 [X,1] / P_2 [X,1]`, :math:`v = P_1 [X,1] / P_2 [X,1]`
and depth :math:`z = X_z`; with ``image_size = (H_img, W_img)`` and
``depth_range = (z_first, z_last)`` its normalised coordinate is (``image_size`` is the
align-corners pixel extent of the frustum's pixel axes, not the image's size: for a
frustum of Hf x Wf pixels at every ``stride``-th image pixel it is
``(stride (Hf - 1) + 1, stride (Wf - 1) + 1)``; the argument keeps its name)

.. math::

    g = \Big(\frac{u}{W_{img}-1} 2 - 1,\ \frac{v}{H_{img}-1} 2 - 1,\
             \frac{z - z_{first}}{z_{last} - z_{first}} 2 - 1\Big)

and the value is ``F.grid_sample(volume, g, mode="bilinear", padding_mode="zeros",
align_corners=True)``: frustum column j sits at u = j (W_img - 1) / (Wf - 1), row i at
v = i (H_img - 1) / (Hf - 1), plane k at z_first + k (z_last - z_first) / (D - 1).
Points with z <= 0 or a non-finite g give exactly 0 (and no gradient). Like
``grid_sample``, an axis of size 1 (D, Hf or Wf = 1) maps every finite coordinate
to index 0: that axis is not interpolated and has no bounds (a frustum with D = 1
is one plane seen at every depth z > 0; ``depth_range`` must still have
z_first != z_last).

Backends: ``"torch"`` (:func:`frustum_to_voxel_reference`, :func:`sample_frustum_reference`:
the authors' way, a grid tensor and ``F.grid_sample``), ``"cpp"`` (fused CPU kernel,
``csrc/frustum_sampling``), ``"triton"`` (fused GPU kernel, also on CPU tensors under
``TRITON_INTERPRET=1``), ``"auto"`` (cpp on CPU, triton on CUDA). The fused paths
project each point on the fly (no grid tensor), sample features and density in
one pass and compute the coordinates in float64 (the samples in the input dtype).

Layouts and CPU paths: inputs may have any strides. With the default camera
(``cam_from_grid=None``, or any map under which the camera depth depends on the grid's x
alone, the image row on (z, x) and the image column on (y, x)) and NCDHW features, the
trilinear weights factor per axis and the cpp kernels sample each grid column as a blend
of rows of the frustum planes followed by a 1-D interpolation
(``csrc/frustum_sampling/separable_cpu.cpp``): no channel transposes. Channels-last-3d
features (``features.to(memory_format=torch.channels_last_3d)``) make every trilinear
corner C contiguous values, so the gather, the gated store and the backward scatter are
vector loops over C in place. NCDHW features under any other camera go through small
channels-last copies of each tile's box of frustum cells (transposed in and, for the
feature gradient, added out). See the README table for the measured ratios at the KITTI
size. ``frustum_to_voxel`` returns its output in the memory format of ``features``
(channels-last-3d in, channels-last-3d out; ``sample_frustum`` returns a contiguous
[B, C, N]), and the input gradients come back in the memory format of the inputs.
Memory, for either layout: the forward allocates its output and the backward the
input gradients (large CPU ones from the buffer cache of ``mononerd/ops/_buffers.py``),
plus per-thread buffers for one tile of items or one block of grid columns (their size
grows with C, the tile and the grid's y-z cross-section, not with the frustum's depth or
the grid's x); no temporary of the size of the output or of the frustum.

Precision: the fused kernels compute the projection and the sampling coordinates
in float64 and the weighted sums in the input dtype. In float32 they are therefore
closer to the float64 result than the reference is: ``F.grid_sample`` takes float32
normalised coordinates, about 2e-5 of a column at a 1248-pixel image, which puts the
float32 reference itself ~1e-5 (relative) from float64 at the KITTI size.

Gradients flow to ``features``, ``density`` and ``volume`` only (``proj``, ``points``,
``cam_from_grid`` and the grid are constants). The CPU backward is deterministic,
bitwise the same for any thread count and any run: the D axis of the gradients is
cut into fixed slabs of 4 planes and each slab has one writer that adds its terms in
a fixed order (no atomics). The backward does not read the forward's output (the
density gradient re-gathers the feature samples s_c for sum_c G_c s_c), so the output
may be modified in place (``out.relu_()``) before it runs. Every backend takes the
gate's derivative as sech^2(x) = 4 e / (1 + e)^2, e = exp(-2|x|), which stays accurate
where the gate saturates. The upstream gradient may have any strides (a broadcast
one, from ``out.sum()``, included). The Triton backward uses atomic adds (not bitwise
reproducible on a GPU).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import NamedTuple, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from mononerd.ops import _buffers, _ext
from mononerd.ops._checks import check_dims, check_tensor

_OP_V = "frustum_to_voxel"
_OP_S = "sample_frustum"
# Most voxels a VoxelGrid may have (per axis and in all): the kernels index the items
# of one batch item with 32-bit integers (the Triton program offsets).
MAX_VOXELS = 2**31 - 1


# --------------------------------------------------------------------------- the voxel grid


def _pair(name: str, value: object) -> tuple[float, float]:
    if (not isinstance(value, (tuple, list)) or len(value) != 2
            or not all(_is_real(v) for v in value)):
        raise TypeError(f"VoxelGrid: {name} must be a pair of numbers ({name}0, {name}1), "
                        f"got {value!r}")
    a, b = float(value[0]), float(value[1])
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"VoxelGrid: {name} must be finite, got {value!r}")
    return a, b


def _is_real(v: object) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


@dataclass(frozen=True)
class VoxelGrid:
    """A regular voxel grid: centres at ``x0 + (i + 0.5) sx`` (likewise y, z).

    ``VoxelGrid(x=(x0, x1), y=(y0, y1), z=(z0, z1), voxel_size=(sx, sy, sz))``; the
    grid has ``NX = round((x1 - x0) / sx)`` voxels along x (likewise NY, NZ) and
    :func:`frustum_to_voxel` lays its output out as [B, C, NZ, NY, NX]. The KITTI
    grid of MonoNeRD (pseudo-LiDAR frame: x forward, y left, z up) is
    ``VoxelGrid(x=(2, 59.6), y=(-30.4, 30.4), z=(-3, 1), voxel_size=(0.2, 0.2, 0.2))``,
    288 x 304 x 20 voxels. ``voxel_size`` may also be one number for cubic voxels.
    Every extent ``x1 - x0`` must be finite (the voxel centres then lie in [x0, x1]), and
    the grid may have at most ``MAX_VOXELS`` = 2**31 - 1 voxels (ValueError otherwise).
    """

    x: tuple[float, float]
    y: tuple[float, float]
    z: tuple[float, float]
    voxel_size: tuple[float, float, float]

    def __post_init__(self) -> None:
        vs = self.voxel_size
        if _is_real(vs):
            vs = (vs, vs, vs)
        if not isinstance(vs, (tuple, list)) or len(vs) != 3 or not all(_is_real(v) for v in vs):
            raise TypeError(f"VoxelGrid: voxel_size must be three numbers (sx, sy, sz), "
                            f"got {self.voxel_size!r}")
        vs = tuple(float(v) for v in vs)
        if not all(math.isfinite(v) and v > 0 for v in vs):
            raise ValueError(f"VoxelGrid: voxel_size must be > 0 and finite, got {vs}")
        object.__setattr__(self, "voxel_size", vs)
        total = 1
        for name, size in zip(("x", "y", "z"), vs):
            lo, hi = _pair(name, getattr(self, name))
            object.__setattr__(self, name, (lo, hi))
            if not math.isfinite(hi - lo):
                raise ValueError(f"VoxelGrid: {name} = ({lo}, {hi}) has an extent "
                                 f"{name}1 - {name}0 that overflows; it must be finite")
            count = (hi - lo) / size  # inf for a tiny (e.g. subnormal) voxel size
            if not count <= MAX_VOXELS:
                raise ValueError(f"VoxelGrid: {name} = ({lo}, {hi}) with voxel size {size} "
                                 f"gives {count:.4g} voxels along {name}; at most "
                                 f"{MAX_VOXELS} (2**31 - 1) are supported")
            n = round(count)
            if n < 1:
                raise ValueError(f"VoxelGrid: {name} = ({lo}, {hi}) with voxel size {size} "
                                 f"gives an empty grid ({n} voxels); need {name}1 - {name}0 "
                                 f">= voxel size / 2")
            total *= n
        if total > MAX_VOXELS:
            nz, ny, nx = self.shape
            raise ValueError(f"VoxelGrid: {nx} x {ny} x {nz} = {total} voxels (x, y, z); at "
                             f"most {MAX_VOXELS} (2**31 - 1) are supported")

    @property
    def shape(self) -> tuple[int, int, int]:
        """(NZ, NY, NX), the spatial shape of :func:`frustum_to_voxel`'s output."""
        return tuple(int(round((hi - lo) / s)) for (lo, hi), s in
                     zip((self.z, self.y, self.x), self.voxel_size[::-1]))  # type: ignore

    @property
    def origin(self) -> tuple[float, float, float]:
        """Centre of voxel (0, 0, 0), as (x, y, z)."""
        return tuple(lo + 0.5 * s for (lo, _), s in
                     zip((self.x, self.y, self.z), self.voxel_size))  # type: ignore

    def centres(self, dtype: torch.dtype = torch.float32,
                device: Optional[torch.device] = None) -> tuple[Tensor, Tensor, Tensor]:
        """Voxel centre coordinates along x [NX], y [NY] and z [NZ]."""
        nz, ny, nx = self.shape
        out = []
        for (lo, _), s, n in zip((self.x, self.y, self.z), self.voxel_size, (nx, ny, nz)):
            out.append(lo + (torch.arange(n, dtype=dtype, device=device) + 0.5) * s)
        return out[0], out[1], out[2]


def default_cam_from_grid(dtype: torch.dtype = torch.float32,
                          device: Optional[torch.device] = None) -> Tensor:
    """The pseudo-LiDAR convention (x forward, y left, z up) as a [4, 4] transform:
    x_cam = -y, y_cam = -z, z_cam = x."""
    m = torch.zeros((4, 4), dtype=dtype, device=device)
    # fill_ with a Python number is a kernel on the device; ``m[0, 1] = -1.0`` would copy a
    # CPU scalar into a CUDA element (an upload and a host sync, refused in a CUDA graph)
    m[0, 1].fill_(-1.0)
    m[1, 2].fill_(-1.0)
    m[2, 0].fill_(1.0)
    m[3, 3].fill_(1.0)
    return m


# --------------------------------------------------------------------------- reference


def normalised_coords(points: Tensor, proj: Tensor, image_size: tuple[float, float],
                      depth_range: tuple[float, float]) -> tuple[Tensor, Tensor]:
    """grid_sample coordinates g [B, ..., 3] of camera points [B, ..., 3] and their
    validity (z > 0 and g finite) [B, ..., 1]. ``proj`` is [B, 3, 4]."""
    B = points.shape[0]
    flat = points.reshape(B, math.prod(points.shape[1:-1]), 3)
    hom = flat @ proj[:, :, :3].transpose(1, 2) + proj[:, None, :, 3]
    u = hom[..., 0] / hom[..., 2]
    v = hom[..., 1] / hom[..., 2]
    z = flat[..., 2]
    (h_img, w_img), (z_first, z_last) = image_size, depth_range
    g = torch.stack([u / (w_img - 1) * 2 - 1, v / (h_img - 1) * 2 - 1,
                     (z - z_first) / (z_last - z_first) * 2 - 1], dim=-1)
    valid = (z > 0) & torch.isfinite(g).all(dim=-1)
    shape = points.shape[:-1]
    return g.reshape(*shape, 3), valid.reshape(*shape, 1)


def _grid_sample(volume: Tensor, g: Tensor, valid: Tensor) -> Tensor:
    """F.grid_sample at g [B, Z, Y, X, 3]; invalid points are sampled at 0 and zeroed.

    Clamping g to [-4, 4] changes no result (both corners stay outside, a size-1
    axis maps to 0 anyway) but keeps grid_sample's index arithmetic finite.
    """
    g = torch.where(valid, g, torch.zeros_like(g)).clamp(-4.0, 4.0)
    return F.grid_sample(volume, g, mode="bilinear", padding_mode="zeros", align_corners=True)


class _Tanh(torch.autograd.Function):
    """tanh with the derivative sech^2(x) = 4 e / (1 + e)^2, e = exp(-2|x|): as accurate
    as e where the gate saturates (autograd's 1 - tanh(x)^2 of the rounded tanh cancels
    there: float32 x = 7.5 is 2.6% off). Twice differentiable (the backward is torch ops)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: Tensor) -> Tensor:
        return torch.tanh(x)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(inputs[0])

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (x,) = ctx.saved_tensors
        e = torch.exp(-2.0 * x.abs())
        return grad * (4.0 * e / (1.0 + e) ** 2)


def frustum_to_voxel_reference(features: Tensor, proj: Tensor, image_size: tuple[float, float],
                               depth_range: tuple[float, float], grid: VoxelGrid,
                               density: Optional[Tensor] = None,
                               cam_from_grid: Optional[Tensor] = None) -> Tensor:
    """Pure-PyTorch definition of :func:`frustum_to_voxel` (validated arguments).

    Builds the [B, NZ, NY, NX, 3] sampling grid and calls ``F.grid_sample`` for the
    features and the density, as the authors' code does (the tanh's derivative is taken
    as 4 e / (1 + e)^2 rather than 1 - tanh^2, see ``_Tanh``).
    """
    B = features.shape[0]
    dt, dev = features.dtype, features.device
    xs, ys, zs = grid.centres(dt, dev)
    nz, ny, nx = grid.shape
    zz, yy, xx = torch.meshgrid(zs, ys, xs, indexing="ij")
    pts = torch.stack([xx, yy, zz], dim=-1)  # [NZ, NY, NX, 3] as (x, y, z)
    M = default_cam_from_grid(dt, dev) if cam_from_grid is None else cam_from_grid
    M = M.expand(B, 4, 4)
    cam = pts.reshape(1, nz * ny * nx, 3) @ M[:, :3, :3].transpose(1, 2) + M[:, None, :3, 3]
    g, valid = normalised_coords(cam.reshape(B, nz, ny, nx, 3), proj, image_size, depth_range)
    out = _grid_sample(features, g, valid)
    if density is not None:
        out = out * _Tanh.apply(_grid_sample(density, g, valid))
    return torch.where(valid[:, None, ..., 0], out, torch.zeros_like(out))


def sample_frustum_reference(volume: Tensor, points: Tensor, proj: Tensor,
                             image_size: tuple[float, float],
                             depth_range: tuple[float, float]) -> Tensor:
    """Pure-PyTorch definition of :func:`sample_frustum` (validated arguments)."""
    B, N, _ = points.shape
    g, valid = normalised_coords(points, proj, image_size, depth_range)
    out = _grid_sample(volume, g.reshape(B, 1, 1, N, 3), valid.reshape(B, 1, 1, N, 1))
    out = out.reshape(B, volume.shape[1], N)
    return torch.where(valid.reshape(B, 1, N), out, torch.zeros_like(out))


# --------------------------------------------------------------------------- fused custom ops


def _memory_format(x: Tensor) -> torch.memory_format:
    """channels_last_3d when ``x`` is laid out that way (and C > 1), else contiguous."""
    if (x.dim() == 5 and x.shape[1] > 1 and not x.is_contiguous()
            and x.is_contiguous(memory_format=torch.channels_last_3d)):
        return torch.channels_last_3d
    return torch.contiguous_format


def _out_shape(features: Tensor, points: Optional[Tensor], grid_shape: Sequence[int]):
    B, C = features.shape[:2]
    if points is not None:
        return (B, C, 1, 1, points.shape[1])
    return (B, C, *grid_shape)


def _new_out(features: Tensor, points: Optional[Tensor], grid_shape: Sequence[int],
             cached: bool = False) -> Tensor:
    """The output, uninitialised (cached: a large CPU one from ``_buffers``)."""
    fmt = torch.contiguous_format if points is not None else _memory_format(features)
    shape = _out_shape(features, points, grid_shape)
    if cached and features.device.type == "cpu":
        return _buffers.empty(shape, features.dtype, fmt)
    return torch.empty(shape, dtype=features.dtype, device=features.device, memory_format=fmt)


def _new_grad(x: Tensor, fmt: torch.memory_format, cached: bool) -> Tensor:
    """A gradient shaped like x in memory format fmt, uninitialised (cached: see _new_out)."""
    if cached and x.device.type == "cpu":
        return _buffers.empty(x.shape, x.dtype, fmt)
    return torch.empty_like(x, memory_format=fmt)


def _sampling(ext, grid_shape, origin, step, image_size, depth_range):
    """The geometry of a call as the C++ entry points take it (``csrc/frustum_sampling/
    frustum_sampling.h``, ``Sampling``)."""
    return ext.FrustumSampling(grid_shape=tuple(grid_shape), origin=tuple(origin),
                               step=tuple(step), image_size=tuple(image_size),
                               depth_range=tuple(depth_range))


@torch.library.custom_op("mononerd::frustum_sampling_fwd", mutates_args=())
def _fused_forward(features: Tensor, density: Optional[Tensor], mats: Tensor,
                   points: Optional[Tensor], grid_shape: list[int], origin: list[float],
                   step: list[float], image_size: list[float], depth_range: list[float],
                   backend: str) -> Tensor:
    out = _new_out(features, points, grid_shape, cached=backend == "cpp")
    if out.numel() == 0:
        return out
    if backend == "triton":
        from mononerd.ops.triton import frustum_sampling as tri

        tri.forward(features, density, mats, points, origin, step, image_size, depth_range, out)
        return out
    a, ext = _ext.as_array, _ext.ext()
    ext.frustum_sampling_forward(
        features=a(features), density=a(density), mats=a(mats), points=a(points),
        sampling=_sampling(ext, grid_shape, origin, step, image_size, depth_range), out=a(out),
        num_threads=_ext.num_threads())
    return out


@_fused_forward.register_fake
def _(features, density, mats, points, grid_shape, origin, step, image_size, depth_range,
      backend):
    return _new_out(features, points, grid_shape)


@torch.library.custom_op("mononerd::frustum_sampling_bwd", mutates_args=())
def _fused_backward(g_out: Tensor, features: Tensor,
                    density: Optional[Tensor], mats: Tensor,
                    points: Optional[Tensor], grid_shape: list[int], origin: list[float],
                    step: list[float], image_size: list[float], depth_range: list[float],
                    need_features: bool, need_density: bool,
                    backend: str) -> tuple[Tensor, Tensor]:
    need_density = need_density and density is not None
    cached = backend == "cpp"
    grad_f = (_new_grad(features, _memory_format(features), cached)
              if need_features else features.new_empty((0,)))
    grad_d = (_new_grad(density, torch.contiguous_format, cached)
              if need_density else features.new_empty((0,)))
    if not (need_features or need_density):
        return grad_f, grad_d
    if g_out.numel() == 0:
        return grad_f.zero_(), grad_d.zero_()
    if backend == "triton":
        from mononerd.ops.triton import frustum_sampling as tri

        grad_f.zero_()
        grad_d.zero_()
        tri.backward(g_out, features, density, mats, points, origin, step, image_size,
                     depth_range, grad_f if need_features else None,
                     grad_d if need_density else None)
        return grad_f, grad_d
    a, ext = _ext.as_array, _ext.ext()
    ext.frustum_sampling_backward(
        features=a(features), density=a(density), mats=a(mats), points=a(points),
        sampling=_sampling(ext, grid_shape, origin, step, image_size, depth_range),
        g_out=a(g_out), grad_features=a(grad_f) if need_features else None,
        grad_density=a(grad_d) if need_density else None, num_threads=_ext.num_threads())
    return grad_f, grad_d


@_fused_backward.register_fake
def _(g_out, features, density, mats, points, grid_shape, origin, step, image_size,
      depth_range, need_features, need_density, backend):
    need_density = need_density and density is not None
    grad_f = (_new_grad(features, _memory_format(features), cached=False)
              if need_features else features.new_empty((0,)))
    grad_d = (_new_grad(density, torch.contiguous_format, cached=False)
              if need_density else features.new_empty((0,)))
    return grad_f, grad_d


def _setup_context(ctx, inputs, output):
    (features, density, mats, points, grid_shape, origin, step, image_size, depth_range,
     backend) = inputs
    ctx.params = (grid_shape, origin, step, image_size, depth_range, backend)
    # Not the output: the backward re-gathers what it needs from the inputs, so the
    # output may be modified in place (out.relu_()) before the backward runs.
    ctx.save_for_backward(features, density, mats, points)


def _backward(ctx, g_out):
    features, density, mats, points = ctx.saved_tensors
    grid_shape, origin, step, image_size, depth_range, backend = ctx.params
    need_f = ctx.needs_input_grad[0]
    need_d = density is not None and ctx.needs_input_grad[1]
    if not (need_f or need_d):
        return (None,) * 10
    grad_f, grad_d = _fused_backward(g_out, features, density, mats, points, grid_shape,
                                     origin, step, image_size, depth_range, need_f, need_d,
                                     backend)
    return (grad_f if need_f else None, grad_d if need_d else None) + (None,) * 8


_fused_forward.register_autograd(_backward, setup_context=_setup_context)


def _compose(proj: Tensor, cam_from_grid: Optional[Tensor]) -> Tensor:
    """[B, 4, 4] float64: rows 0-2 map a point to the homogeneous pixel
    (proj @ cam_from_grid), row 3 to the camera depth (None: camera-frame points)."""
    P = proj.detach().to(torch.float64)
    B = P.shape[0]
    if cam_from_grid is None:
        depth_row = P.new_zeros((B, 1, 4))
        depth_row[:, :, 2].fill_(1.0)  # on the device (see default_cam_from_grid)
        return torch.cat([P, depth_row], dim=1).contiguous()
    M = cam_from_grid.detach().to(torch.float64).expand(B, 4, 4)
    top = P[:, :, :3] @ M[:, :3, :]
    top = top + torch.cat([torch.zeros_like(P[:, :, :3]), P[:, :, 3:]], dim=2)
    return torch.cat([top, M[:, 2:3, :]], dim=1).contiguous()


# --------------------------------------------------------------------------- validation


def _check_volume(op: str, name: str, x: object, shape_doc: str, *, dtype=None,
                  device=None) -> Tensor:
    x = check_tensor(op, name, x, 5, shape_doc, dtype=dtype, device=device)
    if min(x.shape[1:]) < 1:
        raise ValueError(f"{op}: {name} must have C, D, Hf, Wf >= 1, got shape "
                         f"{tuple(x.shape)}")
    return x


def _check_proj(op: str, proj: object, B: int, dtype, device, like: str) -> Tensor:
    proj = check_tensor(op, "proj", proj, 3, "[B, 3, 4]", dtype=dtype, device=device,
                        like=like)
    check_dims(op, "proj", proj, (B, 3, 4), f"[B, 3, 4] = [{B}, 3, 4]", like)
    if B and _ext.value_checks(proj.device):
        _check_proj_regular(op, proj)
    return proj


SINGULAR_PROJ = 1e-10  # |det P[:, :3]| / (product of its row norms) at or below: singular


def _check_proj_regular(op: str, proj: Tensor) -> None:
    """Refuse a ``proj`` whose left 3x3 is singular (no frustum: rays through a pixel are
    not defined, and the backends round such a case differently): ``|det M| <=
    1e-10 * |m_0| |m_1| |m_2|`` for M = proj[b, :, :3] with rows m_i (the ratio is 1 for
    orthogonal rows, 0 for singular M; one host sync)."""
    M = proj.detach()[:, :, :3].to(torch.float64)
    ratio = torch.linalg.det(M).abs() / torch.linalg.vector_norm(M, dim=2).prod(dim=1)
    bad = ~(ratio > SINGULAR_PROJ)  # NaN (a zero row: 0/0) counts as singular
    if bool(bad.any()):
        b = int(bad.nonzero()[0, 0])
        raise ValueError(f"{op}: proj[{b}][:, :3] must be invertible (a projection defines "
                         f"a frustum only then), got a singular 3x3 (|det| / row norms = "
                         f"{float(ratio[b]):.3g})")


def _check_numbers(op: str, name: str, value: object, doc: str) -> tuple[float, float]:
    if (isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2
            or not all(_is_real(v) for v in value)):
        raise TypeError(f"{op}: {name} must be a pair of numbers {doc}, got {value!r}")
    a, b = float(value[0]), float(value[1])
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"{op}: {name} must be finite, got {value!r}")
    return a, b


def _check_common(op: str, image_size: object, depth_range: object, backend: str,
                  device: torch.device):
    h_img, w_img = _check_numbers(op, "image_size", image_size, "(H_img, W_img)")
    if not (h_img > 1 and w_img > 1):
        raise ValueError(f"{op}: image_size (H_img, W_img) must both be > 1 (the pixel "
                         f"extent spanned by the frustum), got {image_size!r}")
    z_first, z_last = _check_numbers(op, "depth_range", depth_range, "(z_first, z_last)")
    if z_first == z_last:
        raise ValueError(f"{op}: depth_range (z_first, z_last) must have z_first != z_last, "
                         f"got {depth_range!r}")
    span = z_last - z_first
    if not (math.isfinite(span) and math.isfinite(2.0 / span)):
        raise ValueError(f"{op}: depth_range (z_first, z_last) must have a finite difference "
                         f"z_last - z_first with a finite reciprocal (about 1e-308 < "
                         f"|z_last - z_first| < 1.8e308), got {depth_range!r}")
    resolved = _ext.resolve_backend(backend, device, op)
    return (h_img, w_img), (z_first, z_last), resolved


class _Sampled(NamedTuple):
    """The validated arguments of one call (``_validate_voxel`` / ``_validate_points``):
    detached constants, float pairs, and the resolved backend."""

    volume: Tensor  # features (frustum_to_voxel) or volume (sample_frustum)
    density: Optional[Tensor]
    proj: Tensor
    points: Optional[Tensor]
    cam_from_grid: Optional[Tensor]
    image_size: tuple[float, float]
    depth_range: tuple[float, float]
    backend: str


def _validate_voxel(features, proj, image_size, depth_range, grid, density, cam_from_grid,
                    backend) -> _Sampled:
    """The arguments of :func:`frustum_to_voxel`, checked (one exception per mistake)."""
    features = _check_volume(_OP_V, "features", features, "[B, C, D, Hf, Wf]")
    B, C, D, Hf, Wf = features.shape
    dtype, device = features.dtype, features.device
    if density is not None:
        density = check_tensor(_OP_V, "density", density, 5, "[B, 1, D, Hf, Wf]", dtype=dtype,
                               device=device, like=f"features ({dtype})")
        check_dims(_OP_V, "density", density, (B, 1, D, Hf, Wf),
                   f"[B, 1, D, Hf, Wf] = [{B}, 1, {D}, {Hf}, {Wf}] (one channel, the "
                   f"frustum of features)", f"features of shape {tuple(features.shape)}")
    proj = _check_proj(_OP_V, proj, B, dtype, device,
                       f"features ({dtype}, shape {tuple(features.shape)})")
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"{_OP_V}: grid must be a mononerd.ops.VoxelGrid, got "
                        f"{type(grid).__name__}")
    if cam_from_grid is not None:
        if not isinstance(cam_from_grid, torch.Tensor) or cam_from_grid.dim() not in (2, 3):
            raise (TypeError if not isinstance(cam_from_grid, torch.Tensor) else ValueError)(
                f"{_OP_V}: cam_from_grid must be a tensor of shape [4, 4] or [B, 4, 4], got "
                f"{getattr(cam_from_grid, 'shape', type(cam_from_grid).__name__)}")
        nd = cam_from_grid.dim()
        check_tensor(_OP_V, "cam_from_grid", cam_from_grid, nd, "[4, 4] or [B, 4, 4]",
                     dtype=dtype, device=device, like=f"features ({dtype})")
        want = (4, 4) if nd == 2 else (B, 4, 4)
        check_dims(_OP_V, "cam_from_grid", cam_from_grid, want,
                   f"[4, 4] or [B, 4, 4] = [{B}, 4, 4]")
        cam_from_grid = cam_from_grid.detach()
    image_size, depth_range, be = _check_common(_OP_V, image_size, depth_range, backend, device)
    return _Sampled(features, density, proj.detach(), None, cam_from_grid, image_size,
                    depth_range, be)


def _validate_points(volume, points, proj, image_size, depth_range, backend) -> _Sampled:
    """The arguments of :func:`sample_frustum`, checked (one exception per mistake)."""
    volume = _check_volume(_OP_S, "volume", volume, "[B, C, D, Hf, Wf]")
    B = volume.shape[0]
    dtype, device = volume.dtype, volume.device
    like = f"volume ({dtype}, shape {tuple(volume.shape)})"
    points = check_tensor(_OP_S, "points", points, 3, "[B, N, 3]", dtype=dtype, device=device,
                          like=like)
    check_dims(_OP_S, "points", points, (B, None, 3), f"[B, N, 3] = [{B}, N, 3]", like)
    proj = _check_proj(_OP_S, proj, B, dtype, device, like)
    image_size, depth_range, be = _check_common(_OP_S, image_size, depth_range, backend, device)
    return _Sampled(volume, None, proj.detach(), points.detach(), None, image_size,
                    depth_range, be)


# --------------------------------------------------------------------------- public ops


def frustum_to_voxel(features: Tensor, proj: Tensor, image_size: tuple[float, float],
                     depth_range: tuple[float, float], grid: VoxelGrid, *,
                     density: Optional[Tensor] = None, cam_from_grid: Optional[Tensor] = None,
                     backend: str = "auto") -> Tensor:
    """Sample a frustum volume at every voxel centre of ``grid`` (projected on the fly).

    Args:
        features: [B, C, D, Hf, Wf] frustum (D depth planes, Hf x Wf pixels).
        proj: [B, 3, 4] projection from the rectified camera frame to image pixels
            (P2 after crop / scale).
        image_size: (H_img, W_img), the pixel extent spanned by the frustum's H and W
            axes (align-corners: column j at u = j (W_img - 1) / (Wf - 1)), not the
            image's size: ``stride (Wf - 1) + 1`` for a frustum column at every
            ``stride``-th image column; both > 1.
        depth_range: (z_first, z_last), camera depth of plane 0 and plane D - 1
            (planes evenly spaced; z_first != z_last). For MonoNeRD's planes at the
            lower bin boundaries t_k this is (t_0, t_{D-1}), not (t_0, t_D).
        grid: :class:`VoxelGrid`, output [B, C, NZ, NY, NX].
        density: optional [B, 1, D, Hf, Wf]; the output is then
            ``sample(features) * tanh(sample(density))``.
        cam_from_grid: [4, 4] or [B, 4, 4] transform from the grid frame to the camera
            frame (only its top three rows are used: an affine map). None: the
            pseudo-LiDAR convention x_cam = -y, y_cam = -z, z_cam = x.
        backend: "auto", "torch", "cpp" or "triton".

    Returns:
        [B, C, NZ, NY, NX] in the memory format of ``features`` (channels-last-3d in,
        channels-last-3d out). Voxels behind the camera (z <= 0), with a non-finite
        projection or outside the frustum are exactly 0. See the module docstring
        for the sampling equation and the behaviour of size-1 axes.

    Gradients flow to ``features`` and ``density``. All tensors share one dtype
    (float32 or float64) and device.
    """
    v = _validate_voxel(features, proj, image_size, depth_range, grid, density,
                        cam_from_grid, backend)
    if v.backend == "torch":
        return frustum_to_voxel_reference(v.volume, v.proj, v.image_size, v.depth_range, grid,
                                          density=v.density, cam_from_grid=v.cam_from_grid)
    cam = v.cam_from_grid
    if cam is None:
        cam = default_cam_from_grid(torch.float64, v.volume.device)
    return _fused_forward(v.volume, v.density, _compose(v.proj, cam), None, list(grid.shape),
                          list(grid.origin), list(grid.voxel_size), list(v.image_size),
                          list(v.depth_range), v.backend)


def sample_frustum(volume: Tensor, points: Tensor, proj: Tensor,
                   image_size: tuple[float, float], depth_range: tuple[float, float], *,
                   backend: str = "auto") -> Tensor:
    """Sample a frustum volume trilinearly at camera-frame points.

    Args:
        volume: [B, C, D, Hf, Wf] frustum (e.g. the SDF, C = 1).
        points: [B, N, 3] points in the rectified camera frame (N may be 0).
        proj, image_size, depth_range: as in :func:`frustum_to_voxel`.
        backend: "auto", "torch", "cpp" or "triton".

    Returns:
        [B, C, N]; points behind the camera, with a non-finite projection or outside
        the frustum give exactly 0. Gradients flow to ``volume`` only.
    """
    v = _validate_points(volume, points, proj, image_size, depth_range, backend)
    if v.backend == "torch":
        return sample_frustum_reference(v.volume, v.points, v.proj, v.image_size,
                                        v.depth_range)
    B, C = v.volume.shape[:2]
    N = v.points.shape[1]
    out = _fused_forward(v.volume, None, _compose(v.proj, None), v.points, [1, 1, N], [0.0] * 3,
                         [1.0] * 3, list(v.image_size), list(v.depth_range), v.backend)
    return out.reshape(B, C, N)
