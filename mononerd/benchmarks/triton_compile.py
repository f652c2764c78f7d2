"""Compile the Triton kernels for an H100 (sm_90) without a GPU and report what the
compiled code costs: registers, spills, shared memory, atomics (by memory semantics),
barriers and global loads (in all, and inside loops), loads a loop waits for in the
iteration that issues them, and approximate exponentials per kernel.

``python -m mononerd.benchmarks.triton_compile`` prints one line per kernel and case.
Run it whenever a Triton kernel changes (``tests/ops/test_triton_compile.py`` checks the
properties that matter on every run of the suite).

How: each case calls the public op with ``backend="triton"`` on CPU tensors of the given
size while the module's kernels are replaced by recorders, so the wrapper picks its GPU
block sizes and launch arguments but nothing runs. Each recorded launch is then
specialised as Triton's launcher would (argument dtypes, 16-byte alignment and
divisibility) and compiled for ``GPUTarget("cuda", 90, 32)``; the bundled ``ptxas -v``
gives registers, spills and stack, and the PTX is scanned for ``atom`` / ``red``
instructions (with their ``.relaxed`` / ``.acq_rel`` / ... semantics), ``bar.sync`` and
``ld.global`` (in all, and inside loops: between a block label and a branch back to it)
and ``ex2.approx``; in the SASS (the bundled ``cuobjdump -sass``), the loads in a loop
that the same iteration reads (:func:`loop_loads_waited`: the warp waits for them there,
where a prefetch is read only in a later iteration). The counts are static
(instructions in the code, not executions). Timings are not measured: nothing here
runs on a GPU.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import re
import subprocess
import tempfile
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import torch

__all__ = ["KernelReport", "Launch", "capture_launches", "compile_launch", "kitti_cases",
           "report", "main"]


@dataclass
class Launch:
    """One recorded kernel launch: the kernel (a ``triton.JITFunction``), its grid and
    its arguments as the wrapper passed them."""

    name: str
    kernel: Any
    grid: tuple
    args: tuple
    kwargs: dict


@dataclass
class KernelReport:
    """What ``ptxas`` and the PTX say about one compiled kernel."""

    case: str
    kernel: str
    num_warps: int
    registers: int
    spill_stores: int
    spill_loads: int
    stack: int
    shared: int
    atomics: dict[str, int] = field(default_factory=dict)  # semantics -> count in PTX
    barriers: int = 0
    loop_barriers: int = 0  # bar.sync inside a loop (executed once per iteration or more)
    global_loads: int = 0
    loop_loads: int = 0  # ld.global inside a loop
    loop_loads_waited: int = 0  # SASS loads in a loop read before its back edge
    approx_exp: int = 0

    def line(self) -> str:
        atoms = ", ".join(f"{k} {v}" for k, v in sorted(self.atomics.items())) or "none"
        return (f"{self.case:<34} {self.kernel:<16} warps {self.num_warps:<2} "
                f"regs {self.registers:<3} spills {self.spill_stores}/{self.spill_loads} B "
                f"stack {self.stack} B smem {self.shared} B | atomics: {atoms} | "
                f"bar.sync {self.barriers} ({self.loop_barriers} in loops) | "
                f"ld.global {self.global_loads} ({self.loop_loads} in loops, "
                f"{self.loop_loads_waited} waited in their iteration) | "
                f"ex2.approx {self.approx_exp}")


class _Recorder:
    def __init__(self, name: str, kernel: Any, sink: list[Launch]):
        self.name, self.kernel, self.sink = name, kernel, sink

    def __getitem__(self, grid):
        def launch(*args, **kwargs):
            self.sink.append(Launch(self.name, self.kernel, tuple(grid), args, kwargs))
        return launch


@contextlib.contextmanager
def capture_launches(module) -> Iterator[list[Launch]]:
    """Within the block, every ``triton.jit`` kernel of ``module`` records its launches
    instead of running (and the module sees GPU block sizes, not the interpreter's)."""
    import triton

    launches: list[Launch] = []
    saved = {}
    for name, obj in list(vars(module).items()):
        if isinstance(obj, triton.runtime.jit.JITFunction) and name.endswith("_kernel"):
            saved[name] = obj
            setattr(module, name, _Recorder(name, obj, launches))
    old_env = os.environ.get("TRITON_INTERPRET")
    old_interp = getattr(module, "_interpret", None)
    os.environ["TRITON_INTERPRET"] = "1"  # lets the dispatcher accept CPU tensors
    if old_interp is not None:
        module._interpret = lambda: False
    try:
        yield launches
    finally:
        for name, obj in saved.items():
            setattr(module, name, obj)
        if old_interp is not None:
            module._interpret = old_interp
        if old_env is None:
            os.environ.pop("TRITON_INTERPRET", None)
        else:
            os.environ["TRITON_INTERPRET"] = old_env


def _ptxas() -> str:
    import triton

    return os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "ptxas")


def compile_launch(launch: Launch, capability: int = 90):
    """Compile a recorded launch for ``sm_<capability>``; returns Triton's compiled kernel
    (``.asm["ptx"]``, ``.metadata``)."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource, make_backend
    from triton.runtime.jit import create_function_from_signature

    k = launch.kernel
    target = GPUTarget("cuda", capability, 32)
    backend = make_backend(target)
    binder = create_function_from_signature(k.signature, k.params, backend)
    kwargs = dict(launch.kwargs)
    kwargs.setdefault("debug", False)
    bound, specialization, options = binder(*launch.args, **kwargs)
    options, signature, constexprs, attrs = k._pack_args(backend, kwargs, bound,
                                                         specialization, options)
    src = ASTSource(k, signature, constexprs, attrs)
    return triton.compile(src, target=target, options=options.__dict__)


_INFO = re.compile(r"Used (\d+) registers")
_BARRIER = re.compile(r"\bbar\.sync\b|\bbarrier\.sync\b")
_LOAD = re.compile(r"\bld\.global")
_LABEL = re.compile(r"^(\$L__BB\w+):")
_BRANCH = re.compile(r"\bbra(?:\.uni)?\s+(\$L__BB\w+);")
_SPILL = re.compile(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads")
_ATOM = re.compile(r"\b(?:atom|red)\.global(?:\.gpu|\.sys|\.cta)?\.?(relaxed|acq_rel|acquire|"
                   r"release|sc)?\.")


def loop_lines(ptx: str) -> list[str]:
    """The PTX lines inside a loop: between a block label and a later branch back to it
    (each line once, however many loops hold it)."""
    lines = ptx.splitlines()
    labels = {}
    inside = set()
    for i, line in enumerate(lines):
        m = _LABEL.match(line.strip())
        if m:
            labels[m.group(1)] = i
        for target in _BRANCH.findall(line):
            if target in labels:  # defined above: a back edge
                inside.update(range(labels[target], i + 1))
    return [lines[i] for i in sorted(inside)]


_SASS = re.compile(r"/\*([0-9a-f]{4,})\*/\s+(.*?)\s*;")
_SASS_BRANCH = re.compile(r"\bBRA\s+(?:`\(\.L_x_\d+\)\s*)?0x([0-9a-f]+)")
_SASS_REG = re.compile(r"\bR(\d+)(\.64|\.128)?")
_SASS_WIDTH = {None: 1, ".64": 2, ".128": 4}


def sass_instructions(cubin: str) -> list[tuple[int, str]]:
    """(address, instruction text) of each instruction of a cubin, read with the bundled
    ``cuobjdump -sass``."""
    tool = os.path.join(os.path.dirname(_ptxas()), "cuobjdump")
    text = subprocess.run([tool, "-sass", cubin], capture_output=True, text=True,
                          check=True).stdout
    return [(int(a, 16), t) for a, t in _SASS.findall(text)]


def _registers(operands: str) -> set[int]:
    out: set[int] = set()
    for m in _SASS_REG.finditer(operands):
        first = int(m.group(1))
        out.update(range(first, first + _SASS_WIDTH[m.group(2)]))
    return out


def _operands(insn: str) -> tuple[str, list[str]]:
    """Opcode and operands of a SASS instruction (its guard predicate dropped)."""
    op, _, rest = re.sub(r"^@!?U?P\w+\s+", "", insn).partition(" ")
    return op, [o.strip() for o in rest.split(",")] if rest else []


def loop_loads_waited(insns: list[tuple[int, str]]) -> int:
    """Global loads inside a SASS loop whose result is read before the loop's back-edge
    branch: the warp waits there for them in the iteration that issued them. A load that
    prefetches for the next iteration is read only after the branch. (Straight-line
    scan of each loop body, from its target to its backward branch.)"""
    waited, seen = 0, set()
    for i, (addr, text) in enumerate(insns):
        m = _SASS_BRANCH.search(text)
        if not m or int(m.group(1), 16) >= addr:
            continue
        start = next(j for j, (a, _) in enumerate(insns) if a >= int(m.group(1), 16))
        for k in range(start, i + 1):
            op, ops = _operands(insns[k][1])
            if k in seen or not op.startswith("LDG"):
                continue
            seen.add(k)
            first = int(re.match(r"R(\d+)", ops[0]).group(1))
            width = 4 if ".128" in op else 2 if ".64" in op else 1
            pending = set(range(first, first + width))
            for j in range(k + 1, i + 1):
                op2, ops2 = _operands(insns[j][1])
                writes = (bool(ops2) and re.match(r"R\d+", ops2[0]) is not None
                          and not op2.startswith(("ST", "RED", "ATOM")))
                if _registers(", ".join(ops2[1:] if writes else ops2)) & pending:
                    waited += 1
                    break
                if writes:
                    pending -= _registers(ops2[0])
                if not pending:
                    break
    return waited


def report(case: str, launch: Launch, capability: int = 90) -> KernelReport:
    """Compile ``launch`` and read its costs (see the module docstring)."""
    compiled = compile_launch(launch, capability)
    ptx = compiled.asm["ptx"]
    loop = loop_lines(ptx)
    arch = f"sm_{capability}a" if capability == 90 else f"sm_{capability}"
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "k.ptx")
        with open(path, "w") as f:
            f.write(ptx)
        cubin = os.path.join(tmp, "k.cubin")
        out = subprocess.run([_ptxas(), "-v", f"--gpu-name={arch}", path, "-o", cubin],
                             capture_output=True, text=True, check=True)
        waited = loop_loads_waited(sass_instructions(cubin))
    info = out.stderr + out.stdout
    regs = int(_INFO.search(info).group(1))
    stack, spill_st, spill_ld = (int(x) for x in _SPILL.search(info).groups())
    atomics: dict[str, int] = {}
    for m in _ATOM.finditer(ptx):
        sem = m.group(1) or "default (relaxed)"
        atomics[sem] = atomics.get(sem, 0) + 1
    return KernelReport(case=case, kernel=launch.name.strip("_"),
                        num_warps=compiled.metadata.num_warps, registers=regs,
                        spill_stores=spill_st, spill_loads=spill_ld, stack=stack,
                        shared=compiled.metadata.shared, atomics=atomics,
                        barriers=len(_BARRIER.findall(ptx)),
                        loop_barriers=sum(1 for x in loop if _BARRIER.search(x)),
                        global_loads=len(_LOAD.findall(ptx)),
                        loop_loads=sum(1 for x in loop if _LOAD.search(x)),
                        loop_loads_waited=waited,
                        approx_exp=len(re.findall(r"\bex2\.approx", ptx)))


# --------------------------------------------------------------------------- the cases


def _frustum_case(dtype, channels_last: bool, shape=(1, 32, 72, 80, 312),
                  grid_shape=(20, 304, 288)) -> Callable[[], None]:
    def run():
        from mononerd.ops import VoxelGrid, frustum_to_voxel

        B, C, D, H, W = shape
        nz, ny, nx = grid_shape
        features = torch.empty(shape, dtype=dtype)
        if channels_last:
            features = features.to(memory_format=torch.channels_last_3d)
        features.requires_grad_()
        density = torch.zeros((B, 1, D, H, W), dtype=dtype, requires_grad=True)
        grid = VoxelGrid(x=(2.0, 2.0 + 0.2 * nx), y=(-0.1 * ny, 0.1 * ny),
                         z=(-3.0, -3.0 + 0.2 * nz), voxel_size=0.2)
        proj = torch.tensor([[[180.0, 0.0, 156.0, 11.2], [0.0, 180.0, 40.0, 0.05],
                              [0.0, 0.0, 1.0, 0.003]]], dtype=dtype).expand(B, 3, 4)
        out = frustum_to_voxel(features, proj, (4.0 * H, 4.0 * W), (2.0, 59.6), grid,
                               density=density, backend="triton")
        out.backward(torch.ones_like(out))
    return run


def _render_case(dtype, shape=(1, 3, 72, 80, 312)) -> Callable[[], None]:
    def run():
        from mononerd.ops import volume_render

        B, K, D, H, W = shape
        values = torch.empty(shape, dtype=dtype, requires_grad=True)
        sdf = torch.zeros((B, D, H, W), dtype=dtype, requires_grad=True)
        t = torch.linspace(2.0, 59.6, D + 1, dtype=dtype).expand(B, D + 1).contiguous()
        ray_norm = torch.ones((B, H, W), dtype=dtype)
        beta = torch.tensor(0.01, dtype=dtype, requires_grad=True)
        out = volume_render(values, t, ray_norm, sdf=sdf, beta=beta, backend="triton")
        (out.values.sum() + out.depth.sum()).backward()
    return run


def kitti_cases() -> list[tuple[str, Any, Callable[[], None]]]:
    """``(case name, Triton module, call)`` at the KITTI sizes."""
    from mononerd.ops.triton import frustum_sampling as tf
    from mononerd.ops.triton import volume_render as tv

    return [
        ("frustum_to_voxel f32 NCDHW", tf, _frustum_case(torch.float32, False)),
        ("frustum_to_voxel f32 channels-last", tf, _frustum_case(torch.float32, True)),
        ("frustum_to_voxel f64 NCDHW", tf, _frustum_case(torch.float64, False)),
        ("frustum_to_voxel f32 NCDHW C=64", tf,
         _frustum_case(torch.float32, False, shape=(1, 64, 72, 80, 312))),
        ("volume_render f32 K=3 sdf", tv, _render_case(torch.float32)),
        ("volume_render f64 K=3 sdf", tv, _render_case(torch.float64)),
    ]


def collect(cases=None) -> list[KernelReport]:
    """Reports of every kernel launched by each case (forward and backward)."""
    out = []
    for name, module, call in (cases if cases is not None else kitti_cases()):
        with capture_launches(module) as launches:
            call()
        for launch in launches:
            out.append(report(name, launch))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="one JSON list instead of lines")
    args = parser.parse_args(argv)
    if os.environ.get("TRITON_INTERPRET") == "1":
        parser.error("unset TRITON_INTERPRET: the report compiles the kernels, the "
                     "interpreter does not")
    reports = collect()
    if args.json:
        print(json.dumps([dataclasses.asdict(r) for r in reports]))
    else:
        for r in reports:
            print(r.line(), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
