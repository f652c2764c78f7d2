"""Benchmark of ``mononerd.ops.volume_render`` at the MonoNeRD KITTI size.

B=1, D=72, H=80, W=312, K=3, float32, SDF input. Columns: our C++ kernel, the
PyTorch reference (what the authors' code does), and nerfacc's dense
``render_weight_from_density`` + ``accumulate_along_rays`` (same work; skipped
if nerfacc is not installed).
"""

from __future__ import annotations

import itertools
from typing import Callable, Optional

import torch

from mononerd.benchmarks import Row, copy_bandwidth, peak_in_subprocess, timeit
from mononerd.ops import volume_render

KITTI = dict(B=1, K=3, D=72, H=80, W=312)
QUICK = dict(B=1, K=3, D=16, H=8, W=40)


def make_inputs(B: int, K: int, D: int, H: int, W: int, *, requires_grad: bool = False,
                dtype: torch.dtype = torch.float32, seed: int = 0) -> dict:
    """Frustum-like inputs: a surface at a random depth per pixel, RGB in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(2.0, 59.6, D + 1, dtype=dtype).expand(B, D + 1).contiguous()
    surf = 2.0 + 57.6 * torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    mid = 0.5 * (t[:, 1:] + t[:, :-1])
    sdf = (surf - mid[:, :, None, None]) + 0.05 * torch.randn(B, D, H, W, generator=g,
                                                              dtype=dtype)
    values = torch.rand(B, K, D, H, W, generator=g, dtype=dtype)
    ray_norm = 1.0 + 0.1 * torch.rand(B, H, W, generator=g, dtype=dtype)
    beta = torch.tensor(0.05, dtype=dtype)
    for x in (sdf, values, beta):
        x.requires_grad_(requires_grad)
    return dict(values=values, t=t, ray_norm=ray_norm, sdf=sdf, beta=beta)


def run_ours(inp: dict, backend: str, backward: bool):
    out = volume_render(inp["values"], inp["t"], inp["ray_norm"], sdf=inp["sdf"],
                        beta=inp["beta"], backend=backend)
    if backward:
        loss = out.values.sum() + out.depth.sum()
        return torch.autograd.grad(loss, [inp["values"], inp["sdf"], inp["beta"]])
    return out


def nerfacc_fn() -> Optional[Callable]:
    """The nerfacc peer on the same inputs, or None if nerfacc is missing."""
    try:
        from nerfacc import accumulate_along_rays, render_weight_from_density
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return None
    from mononerd.ops.volume_render import sdf_to_density

    def run(inp: dict, backward: bool):
        B, D, H, W = inp["sdf"].shape
        K = inp["values"].shape[1]
        # nerfacc works on [n_rays, n_samples] with distances along the ray
        sigma = sdf_to_density(inp["sdf"], inp["beta"]).permute(0, 2, 3, 1).reshape(-1, D)
        tt = inp["t"][:, None, None, :] * inp["ray_norm"][..., None]
        tt = tt.expand(B, H, W, D + 1).reshape(-1, D + 1)
        w, _, _ = render_weight_from_density(tt[:, :-1], tt[:, 1:], sigma)
        vals = inp["values"].permute(0, 3, 4, 2, 1).reshape(-1, D, K)
        rgb = accumulate_along_rays(w, vals) + (1 - w.sum(-1, keepdim=True))
        mid = 0.5 * (inp["t"][:, 1:] + inp["t"][:, :-1])[:, None, None, :].expand(B, H, W, D)
        depth = (w * mid.reshape(-1, D)).sum(-1) + (1 - w.sum(-1)) * inp["t"][0, -1]
        if backward:
            return torch.autograd.grad(rgb.sum() + depth.sum(),
                                       [inp["values"], inp["sdf"], inp["beta"]])
        return rgb, depth

    return run


def peak_case(column: str, quick: bool) -> Callable[[], object]:
    """The forward+backward call of one column, for :func:`peak_in_subprocess`."""
    inp = make_inputs(**(QUICK if quick else KITTI), requires_grad=True)
    if column == "nerfacc":
        peer = nerfacc_fn()
        return lambda: peer(inp, True)
    return lambda: run_ours(inp, column, True)


def rows(quick: bool = False) -> list[Row]:
    size = QUICK if quick else KITTI
    repeat = 3 if quick else 7
    inp = make_inputs(**size)
    inp_g = make_inputs(**size, requires_grad=True)
    peer = nerfacc_fn()
    fns: dict[str, Callable[[bool], object]] = {
        "cpp": lambda bw: run_ours(inp_g if bw else inp, "cpp", bw),
        "torch": lambda bw: run_ours(inp_g if bw else inp, "torch", bw),
    }
    if peer is not None:
        fns["nerfacc"] = lambda bw: peer(inp_g if bw else inp, bw)
    case = "B={B} K={K} D={D} H={H} W={W} f32 sdf".format(**size)
    copy_gbs = copy_bandwidth() / 1e9
    out: list[Row] = []
    for metric, bw in (("forward", False), ("forward+backward", True)):
        with torch.no_grad() if not bw else torch.enable_grad():
            times = {k: timeit(lambda f=f, bw=bw: f(bw), repeat=repeat) * 1e3
                     for k, f in fns.items()}
        vals: dict[str, Optional[float]] = dict(times)
        vals["torch/cpp"] = times["torch"] / times["cpp"]
        vals["nerfacc/cpp"] = times["nerfacc"] / times["cpp"] if "nerfacc" in times else None
        out.append(Row("volume_render", case, metric, vals, "ms", "ratio columns: time / cpp time"))
    mem: dict[str, Optional[float]] = {}
    for k in fns:
        b = peak_in_subprocess("mononerd.benchmarks.volume_render:peak_case", k, quick)
        mem[k] = b / 2**20 if b is not None else None
    grads_mb = sum(inp_g[k].numel() * 4 for k in ("values", "sdf")) / 2**20
    out.append(Row("volume_render", case, "peak extra memory, fwd+bwd", mem, "MB",
                   f"input gradients alone: {grads_mb:.1f} MB"))
    # bandwidth: bytes the forward must move once, at the forward's measured time. As
    # timed above, the 30 MB of inputs stay in the L3 cache between calls; the DRAM
    # row cycles through 16 copies of them (480 MB, more than this VM's 300 MB L3), so
    # that every call reads its inputs from DRAM, like the copy.
    B, K, D, H, W = (size[k] for k in ("B", "K", "D", "H", "W"))
    nbytes = 4 * (B * D * H * W * (K + 1) + B * H * W * (K + 3)) + 12 * B * H * W
    n_copies = 2 if quick else 16
    copies = itertools.cycle([{k: v.clone() for k, v in inp.items()} for _ in range(n_copies)])
    with torch.no_grad():
        cold_ms = timeit(lambda: run_ours(next(copies), "cpp", False), repeat=2 * repeat) * 1e3
    for metric, ms, note in (
            ("cpp forward bandwidth", out[0].values["cpp"], "inputs in cache"),
            ("cpp forward bandwidth, inputs from DRAM", cold_ms,
             f"{n_copies} input copies in turn")):
        bw = nbytes / (ms * 1e-3) / 1e9
        out.append(Row("volume_render", case, metric,
                       {"cpp": bw, "copy": copy_gbs, "cpp/copy %": 100 * bw / copy_gbs}, "GB/s",
                       f"{nbytes / 1e6:.1f} MB moved once, {note}; copy measured before"))
    return out
