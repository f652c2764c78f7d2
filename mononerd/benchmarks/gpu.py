"""The timed GPU targets of the Triton kernels, on a CUDA device.

    python -m mononerd.benchmarks.gpu           # KITTI sizes, B = 1 and 4
    python -m mononerd.benchmarks.gpu --json    # one JSON object instead of lines

Times are medians of ``triton.testing.do_bench`` (CUDA events; it flushes the L2 cache
before every run, so inputs that fit in L2, 30 MB at B = 1, are read from HBM as in a
training step). The bandwidth reference is the device's copy bandwidth, measured first
the same way: a 2 GiB device-to-device copy, bytes read + written.

- ``volume_render`` forward and backward kernels (the launch wrappers of
  ``mononerd.ops.triton.volume_render``, outputs allocated by the caching allocator):
  the fewest bytes each must move (:func:`render_bytes`: every input read once, every
  output written once) over its time, as a share of the copy bandwidth. Target: each
  >= 70% at B = 1 and B = 4 (K = 3, D = 72, 80 x 312 pixels, float32).
- ``frustum_to_voxel`` forward and forward + backward through the public op, triton
  against the PyTorch reference (``backend="torch"``: the authors' grid_sample way) on
  the same device. The kernels gather 8 corners per voxel, so their bytes exceed the
  minimum; the share of the copy bandwidth that the minimum makes is printed for
  information. Target: faster than the reference.

Exits 0 when every target is met, 1 when one is missed, 2 without a CUDA device.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from typing import Callable, Optional

import torch

__all__ = ["GpuRow", "render_bytes", "frustum_bytes", "copy_bandwidth_gpu", "rows", "main"]

RENDER_TARGET = 0.70  # share of the copy bandwidth, volume_render forward and backward


@dataclass
class GpuRow:
    """One timed case: ``ms`` is the median time; ``gbps`` the minimum bytes over it;
    ``share`` that over the copy bandwidth; ``vs_reference`` the reference's time over
    ours (frustum rows); ``target_met`` None where the row has no target."""

    op: str
    case: str
    ms: float
    min_bytes: int
    gbps: float
    share: float
    vs_reference: Optional[float] = None
    target_met: Optional[bool] = None

    def line(self) -> str:
        ref = f" | {self.vs_reference:5.2f}x the reference" if self.vs_reference else ""
        verdict = {None: "", True: " | target met", False: " | TARGET MISSED"}[self.target_met]
        return (f"{self.op:<34} {self.case:<26} {self.ms:8.3f} ms | {self.min_bytes / 1e6:7.1f} MB"
                f" | {self.gbps:7.1f} GB/s = {100 * self.share:5.1f}% of copy{ref}{verdict}")


def render_bytes(B: int, K: int, D: int, H: int, W: int, itemsize: int = 4,
                 backward: bool = False) -> int:
    """Fewest bytes the volume_render kernel moves in SDF mode with values and no
    returned weights. Forward: values [B, K, D, HW] and the sdf [B, D, HW] read, ray
    norms read; out [B, K, HW], depth and opacity written, the int32 stop index and the
    float64 log-transmittance at it written. Backward (for dL/d out and dL/d depth):
    values, sdf, ray norms, the stop index and value, dL/d out, dL/d depth and
    dL/d opacity read; dL/d values and dL/d sdf written. The plane bounds t [B, D + 1]
    are counted too."""
    pix = B * H * W
    volume = pix * D * itemsize
    plane = pix * itemsize
    t = B * (D + 1) * itemsize
    stop = pix * (4 + 8)
    if not backward:
        return K * volume + volume + plane + t + K * plane + 2 * plane + stop
    return (K * volume + volume + plane + stop + t + K * plane + 2 * plane
            + K * volume + volume)


def frustum_bytes(features: torch.Tensor, density: torch.Tensor, out_numel: int,
                  backward: bool = False) -> int:
    """Fewest bytes frustum_to_voxel moves: features and density read, the output
    written; with the backward also the output gradient read and both input gradients
    written."""
    s = features.element_size()
    once = (features.numel() + density.numel() + out_numel) * s
    return 2 * once if backward else once


def _bench(fn: Callable[[], object]) -> float:
    """Median milliseconds of ``fn`` (do_bench: warm-up, L2 flushed before each run)."""
    from triton.testing import do_bench

    return float(do_bench(fn, warmup=25, rep=200, return_mode="median"))


def copy_bandwidth_gpu(nbytes: int = 2 << 30) -> float:
    """Bytes per second of a device-to-device copy of ``nbytes`` (read + written)."""
    x = torch.empty(nbytes // 4, dtype=torch.float32, device="cuda")
    y = torch.empty_like(x)
    ms = _bench(lambda: y.copy_(x))
    return 2 * nbytes / (ms * 1e-3)


def _render_rows(B: int, copy_bps: float, device) -> list[GpuRow]:
    from mononerd.benchmarks.volume_render import KITTI, make_inputs
    from mononerd.ops.triton import volume_render as tv
    from mononerd.ops.volume_render import _CUTOFF, _validate

    size = dict(KITTI, B=B)
    inp = {k: v.to(device) for k, v in make_inputs(**size).items()}
    r = _validate(inp["values"], inp["t"], inp["ray_norm"], inp["sdf"], inp["beta"], None,
                  None, None, "triton")
    r = r._replace(bg_depth=r.bg_depth.contiguous())  # t[:, D], as volume_render passes it
    cutoff = _CUTOFF[r.field.dtype]

    def forward():
        return tv.forward(r.values, r.field, True, r.beta, r.t, r.ray_norm, r.bg_value,
                          r.bg_depth, False, cutoff)

    out_v, depth, opacity, _, kstop, pstop, _ = forward()
    g_v, g_d, g_o = torch.ones_like(out_v), torch.ones_like(depth), torch.zeros_like(opacity)

    def backward():
        return tv.backward(r.values, r.field, True, r.beta, r.t, r.ray_norm, r.bg_value,
                           r.bg_depth, kstop, pstop, g_v, g_d, g_o, None, True)

    case = f"B={B} K=3 D=72 80x312 f32"
    out = []
    for name, fn, bwd in (("volume_render fwd kernel", forward, False),
                          ("volume_render bwd kernel", backward, True)):
        ms = _bench(fn)
        nbytes = render_bytes(**size, backward=bwd)
        gbps = nbytes / (ms * 1e-3)
        share = gbps / copy_bps
        out.append(GpuRow(name, case, ms, nbytes, gbps / 1e9, share,
                          target_met=share >= RENDER_TARGET))
    return out


def _frustum_rows(copy_bps: float, device) -> list[GpuRow]:
    from mononerd.benchmarks.frustum_sampling import KITTI, make_inputs, run_voxel

    inp = {k: (v.to(device) if isinstance(v, torch.Tensor) else v)
           for k, v in make_inputs(**KITTI).items()}
    for k in ("features", "density"):
        inp[k].requires_grad_()
    with torch.no_grad():
        sample = run_voxel(inp, "triton", None)
    g = torch.randn(sample.shape, device=device)  # a dense upstream gradient
    out = []
    for label, grad in (("forward", None), ("forward+backward", g)):
        times = {}
        for backend in ("triton", "torch"):
            def call(b=backend, grad=grad):
                if grad is None:
                    with torch.no_grad():
                        return run_voxel(inp, b, None)
                return run_voxel(inp, b, grad)
            times[backend] = _bench(call)
        nbytes = frustum_bytes(inp["features"], inp["density"], sample.numel(),
                               backward=grad is not None)
        gbps = nbytes / (times["triton"] * 1e-3)
        ratio = times["torch"] / times["triton"]
        out.append(GpuRow(f"frustum_to_voxel {label}", "KITTI B=1 C=32 f32", times["triton"],
                          nbytes, gbps / 1e9, gbps / copy_bps, vs_reference=ratio,
                          target_met=ratio > 1.0))
    return out


def rows(batch_sizes=(1, 4), device="cuda") -> tuple[float, list[GpuRow]]:
    """(copy bandwidth in bytes/s, the timed rows). Another device than CUDA is for the
    tests of this code alone (with a stand-in timer)."""
    torch.manual_seed(0)
    copy_bps = copy_bandwidth_gpu()
    torch.cuda.empty_cache()  # the copy's 4 GiB back to the device
    out = []
    for B in batch_sizes:
        out += _render_rows(B, copy_bps, device)
    out += _frustum_rows(copy_bps, device)
    return copy_bps, out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        print("mononerd.benchmarks.gpu: needs a CUDA device (torch.cuda.is_available() is "
              "False); the compile-only report is python -m mononerd.benchmarks.triton_compile",
              file=sys.stderr)
        return 2
    copy_bps, result = rows()
    device = torch.cuda.get_device_name()
    if args.json:
        print(json.dumps({"device": device, "copy_gbps": copy_bps / 1e9,
                          "rows": [asdict(r) for r in result]}))
    else:
        print(f"{device}: device-to-device copy {copy_bps / 1e9:.0f} GB/s (read + written)")
        for r in result:
            print(r.line(), flush=True)
    return 0 if all(r.target_met is not False for r in result) else 1


if __name__ == "__main__":
    raise SystemExit(main())
