"""Benchmark of ``mononerd.ops.frustum_to_voxel`` / ``sample_frustum`` at the KITTI size.

Frustum-to-voxel: features [1, 32, 72, 80, 312] + density [1, 1, 72, 80, 312] sampled
at the 20 x 304 x 288 voxel centres of the MonoNeRD KITTI grid (output
[1, 32, 20, 304, 288]), with the real KITTI P2 of sequence 0000 cropped to 320 x 1248,
float32. Columns: our C++ kernel on the default (NCDHW) layout and on channels-last-3d
features, and the reference: the authors' way (build the [B, Z, Y, X, 3] grid, call
F.grid_sample for the features and for the density, tanh, multiply). Rows: forward,
forward+backward for a random dense upstream gradient, and forward+backward of the
loss ``out.sum()`` (a broadcast, stride-0 upstream gradient, as a loss that sums the
voxels gives), and forward+backward interleaved: each timed call follows a call of
another column, as in a model, where other big tensors are allocated and freed between
two calls of the op, and forward+backward with the ops' buffer cache off
(``MONONERD_BUFFER_CACHE=0``: fresh pages for the output and gradients in every
call; mononerd/ops/_buffers.py). ``floor %`` is
the time the bytes this op must move once (output + inputs, and the same again for the
gradients) take at the copy bandwidth measured just before, as a share of cpp's time.

SDF loss: sample_frustum of a 1-channel volume at 20 000 points in the camera field of
view (LiDAR-like), forward and forward+backward.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Callable, Optional, Union

import torch

from mononerd.benchmarks import Row, copy_bandwidth, peak_in_subprocess, timeit
from mononerd.data.kitti_format import KITTI_P2
from mononerd.ops import VoxelGrid, frustum_to_voxel, sample_frustum

# KITTI's P2 (fx = fy, cx, cy, and the baseline terms tx, ty, tz); the bottom 320 of
# 375 rows are kept, so v shifts by -55 (row 1 of P loses 55 x row 2).
FX, CX, CY = (float(v) for v in KITTI_P2[[0, 0, 1], [0, 2, 2]])
TX, TY, TZ = (float(v) for v in KITTI_P2[:, 3])
CROP = 55
IMAGE = (320, 1248)

KITTI = dict(B=1, C=32, D=72, H=80, W=312, voxel=(0.2, 0.2, 0.2), points=20000)
QUICK = dict(B=1, C=8, D=12, H=8, W=26, voxel=(1.6, 1.6, 0.8), points=500)


def kitti_proj(B: int = 1, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    p = torch.tensor([[FX, 0.0, CX, TX], [0.0, FX, CY - CROP, TY - CROP * TZ],
                      [0.0, 0.0, 1.0, TZ]], dtype=dtype)
    return p.expand(B, 3, 4).contiguous()


def kitti_grid(voxel=(0.2, 0.2, 0.2)) -> VoxelGrid:
    return VoxelGrid(x=(2.0, 59.6), y=(-30.4, 30.4), z=(-3.0, 1.0), voxel_size=voxel)


def depth_range(D: int) -> tuple[float, float]:
    """Planes at the lower boundaries t_k of D bins in [2, 59.6]: (t_0, t_{D-1})."""
    return 2.0, 2.0 + (D - 1) * 57.6 / D


def make_inputs(B: int, C: int, D: int, H: int, W: int, voxel, points: int, *,
                layout: str = "ncdhw", requires_grad: bool = False, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(B, C, D, H, W, generator=g)
    if layout == "channels_last":
        features = features.to(memory_format=torch.channels_last_3d)
    density = torch.randn(B, 1, D, H, W, generator=g)
    sdf = torch.randn(B, 1, D, H, W, generator=g)
    # LiDAR-like points: uniform in the image and in depth, unprojected with P2
    z = 2.0 + 57.6 * torch.rand(B, points, generator=g)
    u = (IMAGE[1] - 1) * torch.rand(B, points, generator=g)
    v = (IMAGE[0] - 1) * torch.rand(B, points, generator=g)
    P = kitti_proj(B, torch.float64)[0]
    x = ((u * (z + TZ) - TX) - CX * z) / FX
    y = ((v * (z + TZ) - (TY - CROP * TZ)) - (CY - CROP) * z) / P[1, 1].item()
    pts = torch.stack([x, y, z], dim=-1).float()
    for t in (features, density, sdf):
        t.requires_grad_(requires_grad)
    grid = kitti_grid(voxel)
    return dict(features=features, density=density, sdf=sdf, points=pts, proj=kitti_proj(B),
                grid=grid, depth=depth_range(D))


def run_voxel(inp: dict, backend: str, g: Optional[Union[torch.Tensor, str]]):
    """frustum_to_voxel with the density gate; with g: also the input gradients, for
    the upstream gradient g, or g = "sum" for the loss out.sum() (a broadcast,
    stride-0 upstream gradient)."""
    out = frustum_to_voxel(inp["features"], inp["proj"], IMAGE, inp["depth"], inp["grid"],
                           density=inp["density"], backend=backend)
    if g is None:
        return out
    if isinstance(g, str):
        return torch.autograd.grad(out.sum(), [inp["features"], inp["density"]])
    return torch.autograd.grad(out, [inp["features"], inp["density"]], g)


def run_sdf(inp: dict, backend: str, backward: bool):
    out = sample_frustum(inp["sdf"], inp["points"], inp["proj"], IMAGE, inp["depth"],
                         backend=backend)
    if not backward:
        return out
    return torch.autograd.grad((out * out).mean(), [inp["sdf"]])


# column -> (backend, features layout)
VOXEL_COLUMNS = {"cpp": ("cpp", "ncdhw"), "cpp channels-last": ("cpp", "channels_last"),
                 "reference": ("torch", "ncdhw")}


def upstream_grad(inp: dict, backend: str) -> torch.Tensor:
    """A random upstream gradient in the memory format of the op's output."""
    with torch.no_grad():
        out = run_voxel(inp, backend, None)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    fmt = (torch.channels_last_3d if out.is_contiguous(memory_format=torch.channels_last_3d)
           and not out.is_contiguous() else torch.contiguous_format)
    return g.to(memory_format=fmt)


def peak_case(column: str, quick: bool, backward: bool) -> Callable[[], object]:
    """One call of a column, for :func:`peak_in_subprocess` (inputs and g preallocated)."""
    size = QUICK if quick else KITTI
    backend, layout = VOXEL_COLUMNS[column]
    inp = make_inputs(**size, layout=layout, requires_grad=backward)
    g = upstream_grad(inp, backend) if backward else None
    if not backward:
        def call():
            with torch.no_grad():
                return run_voxel(inp, backend, None)
        return call
    return lambda: run_voxel(inp, backend, g)


def voxel_nbytes(size: dict, out_numel: int) -> int:
    """Bytes the forward must move once: output, features and density (float32)."""
    B, C, D, H, W = (size[k] for k in ("B", "C", "D", "H", "W"))
    return 4 * (out_numel + B * (C + 1) * D * H * W)


def interleaved_row(grads: dict, gouts: dict, case: str, repeat: int, floor_ms: float) -> Row:
    """forward+backward as a model sees it: each timed call of a column follows a call of
    another one (the reference between the cpp calls, a cpp call before each reference
    call), so that it gets fresh output and gradient pages after other big allocations,
    not the pages its own previous call just freed. Median of ``repeat`` calls each."""
    times: dict[str, list[float]] = {k: [] for k in VOXEL_COLUMNS}
    fast = [k for k, (backend, _) in VOXEL_COLUMNS.items() if backend != "torch"]
    for i in range(repeat + 1):  # the first round is a warm-up
        for k in fast:
            for col in ("reference", k):
                backend = VOXEL_COLUMNS[col][0]
                t0 = time.perf_counter()
                run_voxel(grads[col], backend, gouts[col])
                if i > 0 and (col != "reference" or k == fast[0]):
                    times[col].append(time.perf_counter() - t0)
    vals: dict[str, Optional[float]] = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    for k in fast:
        vals[f"reference/{k}"] = vals["reference"] / vals[k]
        vals[f"floor % ({k})"] = 100 * floor_ms / vals[k]
    return Row("frustum_to_voxel", case, "forward+backward, interleaved", vals, "ms",
               "each call after a call of another column (the reference between cpp calls)")


def uncached_row(grads: dict, gouts: dict, case: str, repeat: int, times_ref: float,
                 floor_ms: float) -> Row:
    """forward+backward with the ops' buffer cache off (MONONERD_BUFFER_CACHE=0): every
    call writes its output and gradients into fresh pages. The reference column is the
    forward+backward row's (it never uses the cache)."""
    vals: dict[str, Optional[float]] = {"reference": times_ref}
    saved = os.environ.get("MONONERD_BUFFER_CACHE")
    os.environ["MONONERD_BUFFER_CACHE"] = "0"
    try:
        for k, (backend, _) in VOXEL_COLUMNS.items():
            if backend == "torch":
                continue
            vals[k] = timeit(lambda k=k, backend=backend: run_voxel(grads[k], backend, gouts[k]),
                             repeat=repeat) * 1e3
    finally:
        if saved is None:
            del os.environ["MONONERD_BUFFER_CACHE"]
        else:
            os.environ["MONONERD_BUFFER_CACHE"] = saved
    for k in ("cpp", "cpp channels-last"):
        vals[f"reference/{k}"] = times_ref / vals[k]
        vals[f"floor % ({k})"] = 100 * floor_ms / vals[k]
    return Row("frustum_to_voxel", case, "forward+backward, no buffer cache", vals, "ms",
               "MONONERD_BUFFER_CACHE=0: fresh output and gradient pages in every call; "
               "reference: the forward+backward row's")


def rows(quick: bool = False) -> list[Row]:
    size = QUICK if quick else KITTI
    repeat = 2 if quick else 5
    ref_repeat = 2 if quick else 3
    inputs = {k: make_inputs(**size, layout=layout) for k, (_, layout) in VOXEL_COLUMNS.items()}
    grads = {k: make_inputs(**size, layout=layout, requires_grad=True)
             for k, (_, layout) in VOXEL_COLUMNS.items()}
    gouts = {k: upstream_grad(grads[k], VOXEL_COLUMNS[k][0]) for k in VOXEL_COLUMNS}
    nz, ny, nx = inputs["cpp"]["grid"].shape
    B, C = size["B"], size["C"]
    case = (f"[{B},{C},{size['D']},{size['H']},{size['W']}]+density -> "
            f"[{B},{C},{nz},{ny},{nx}] f32")
    copy_gbs = copy_bandwidth() / 1e9
    nbytes = voxel_nbytes(size, B * C * nz * ny * nx)
    out: list[Row] = []
    for metric, bw in (("forward", False), ("forward+backward", True),
                       ("forward+backward, out.sum()", "sum")):
        times: dict[str, Optional[float]] = {}
        for k, (backend, _) in VOXEL_COLUMNS.items():
            r = ref_repeat if backend == "torch" else repeat
            if bw:
                g = gouts[k] if bw is True else "sum"
                times[k] = timeit(lambda k=k, backend=backend, g=g:
                                  run_voxel(grads[k], backend, g), repeat=r) * 1e3
            else:
                with torch.no_grad():
                    times[k] = timeit(lambda k=k, backend=backend:
                                      run_voxel(inputs[k], backend, None), repeat=r) * 1e3
        if bw is True:
            fb_reference_ms = times["reference"]
        moved = nbytes * (2 if bw else 1)
        floor_ms = moved / (copy_gbs * 1e9) * 1e3
        vals = dict(times)
        vals["reference/cpp"] = times["reference"] / times["cpp"]
        vals["reference/cpp channels-last"] = times["reference"] / times["cpp channels-last"]
        vals["floor % (cpp)"] = 100 * floor_ms / times["cpp"]
        vals["floor % (cpp channels-last)"] = 100 * floor_ms / times["cpp channels-last"]
        note = f"floor: {moved / 1e6:.0f} MB at {copy_gbs:.1f} GB/s = {floor_ms:.0f} ms"
        if bw == "sum":
            note += "; upstream gradient broadcast (stride 0), not read as a dense array"
        out.append(Row("frustum_to_voxel", case, metric, vals, "ms", note))
    fb_floor_ms = 2 * nbytes / (copy_gbs * 1e9) * 1e3
    out.append(interleaved_row(grads, gouts, case, ref_repeat, floor_ms=fb_floor_ms))
    out.append(uncached_row(grads, gouts, case, repeat, times_ref=fb_reference_ms,
                            floor_ms=fb_floor_ms))
    out_mb = 4 * B * C * nz * ny * nx / 2**20
    grad_mb = 4 * B * (C + 1) * size["D"] * size["H"] * size["W"] / 2**20
    for metric, bw, note in (
            ("peak extra memory, forward", False, f"output alone: {out_mb:.1f} MB"),
            ("peak extra memory, fwd+bwd", True,
             f"output + input gradients: {out_mb + grad_mb:.1f} MB")):
        mem: dict[str, Optional[float]] = {}
        for k in VOXEL_COLUMNS:
            b = peak_in_subprocess("mononerd.benchmarks.frustum_sampling:peak_case", k, quick, bw)
            mem[k] = b / 2**20 if b is not None else None
        out.append(Row("frustum_to_voxel", case, metric, mem, "MB", note))
    # SDF loss at LiDAR-like points
    sdf_in = make_inputs(**size)
    sdf_g = make_inputs(**size, requires_grad=True)
    case = f"sdf [{B},1,{size['D']},{size['H']},{size['W']}] at {size['points']} points"
    for metric, bw in (("forward", False), ("forward+backward", True)):
        times = {}
        for k, backend in (("cpp", "cpp"), ("reference", "torch")):
            inp = sdf_g if bw else sdf_in
            with torch.enable_grad() if bw else torch.no_grad():
                times[k] = timeit(lambda inp=inp, backend=backend, bw=bw:
                                  run_sdf(inp, backend, bw), repeat=repeat) * 1e3
        vals = dict(times)
        vals["reference/cpp"] = times["reference"] / times["cpp"]
        out.append(Row("sample_frustum", case, metric, vals, "ms", "mean(sdf^2) loss"))
    return out
