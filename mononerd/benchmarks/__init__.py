"""Benchmark harness: timing, peak extra memory, copy bandwidth, one table.

Each op contributes a module here with ``rows(quick: bool) -> list[Row]``;
``mononerd bench`` (or ``python bench/table.py``) prints all rows as one
Markdown table, the one the README shows. The pytest-benchmark files in
``bench/`` call the same cases.

Timings are medians of repeated runs in one process; compare ratios within a
table, never absolute times across runs or machines.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import os
import platform
import statistics
import subprocess
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import torch

MODULES = (
    "mononerd.benchmarks.volume_render",
    "mononerd.benchmarks.frustum_sampling",
    "mononerd.benchmarks.eval_kitti",
    "mononerd.benchmarks.eval_waymo",
    "mononerd.benchmarks.boxes",
    "mononerd.benchmarks.model",
)


@dataclass
class Row:
    """One table row: an op/case/pass and its measured columns (seconds or bytes)."""

    op: str
    case: str
    metric: str  # "forward", "forward+backward", "peak extra memory", ...
    values: dict[str, Optional[float]] = field(default_factory=dict)  # column -> number
    unit: str = "ms"  # "ms", "MB", "GB/s", "s", "%"
    note: str = ""


def timeit(fn: Callable[[], object], *, repeat: int = 7, warmup: int = 1,
           min_time: float = 0.0) -> float:
    """Median wall time of ``fn()`` in seconds (``warmup`` untimed calls first)."""
    for _ in range(warmup):
        fn()
    times = []
    start = time.perf_counter()
    while len(times) < repeat or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if len(times) >= 10 * repeat:
            break
    return statistics.median(times)


def _set_mmap_threshold(nbytes: int = 1 << 16) -> None:
    """Make glibc return large blocks to the OS on free, so RSS tracks live memory."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, nbytes)  # M_MMAP_THRESHOLD (fixed: disables the dynamic threshold)
    except OSError:  # pragma: no cover - non-glibc platforms
        pass


def _status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


def peak_extra_bytes(fn: Callable[[], object]) -> Optional[int]:
    """Peak resident memory that ``fn()`` adds on top of what is live before it.

    Uses the kernel's high-water mark (VmHWM, reset through /proc/self/clear_refs),
    so every allocation counts, whoever makes it. Exact only in a process whose
    allocator returns freed blocks to the OS (see :func:`peak_in_subprocess`,
    which is what the tables use). Returns None where /proc is not available.
    """
    _set_mmap_threshold()
    gc.collect()
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        base = _status_kb("VmRSS")
    except OSError:
        return None
    result = fn()
    peak = _status_kb("VmHWM")
    del result
    gc.collect()
    return max(0, peak - base) * 1024


def peak_in_subprocess(factory: str, *args: object, threads: Optional[int] = None
                       ) -> Optional[int]:
    """Peak extra memory of one call, measured in a fresh Python process.

    ``factory`` is ``"package.module:function"``; ``function(*args)`` builds the
    inputs and returns the zero-argument callable to measure. The child sets the
    allocator so that freed memory leaves the process before anything is
    allocated, so the high-water mark counts exactly what the call adds; timings
    in the parent keep the default allocator.
    """
    import json
    import sys

    code = ("import sys, json\n"
            "from mononerd.benchmarks import _set_mmap_threshold, peak_extra_bytes\n"
            "_set_mmap_threshold()\n"
            "import importlib, torch\n"
            f"torch.set_num_threads({threads or torch.get_num_threads()})\n"
            "mod, fn = sys.argv[1].split(':')\n"
            "args = json.loads(sys.argv[2])\n"
            "call = getattr(importlib.import_module(mod), fn)(*args)\n"
            "call()\n"
            "print(peak_extra_bytes(call))\n")
    # The ops' buffer cache (mononerd/ops/_buffers.py) would keep the warm-up call's
    # output and gradients resident, hiding them from the high-water mark: off here.
    env = dict(os.environ, MONONERD_BUFFER_CACHE="0")
    proc = subprocess.run([sys.executable, "-c", code, factory, json.dumps(list(args))],
                          capture_output=True, text=True, check=False, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"peak_in_subprocess({factory}) failed:\n{proc.stderr[-2000:]}")
    last = proc.stdout.strip().splitlines()[-1]
    return None if last == "None" else int(last)


def copy_bandwidth(nbytes: int = 256 << 20) -> float:
    """Achieved bytes/s of a large tensor copy (read + write counted), all threads."""
    src = torch.ones(nbytes // 4, dtype=torch.float32)
    dst = torch.empty_like(src)
    sec = timeit(lambda: dst.copy_(src), repeat=5)
    return 2 * src.numel() * 4 / sec


def machine_summary() -> str:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=False).stdout.strip() or "unknown"
    except OSError:
        commit = "unknown"
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    from mononerd.ops import backends

    isa = backends().get("cpp_isa") or "none"
    return (f"commit {commit}, {cpu}, {torch.get_num_threads()} threads, "
            f"torch {torch.__version__}, C++ kernels: {isa} build")


def _fmt(v: Optional[float], unit: str) -> str:
    if v is None:
        return "n/a"
    if unit in ("MB", "GB/s", "%"):
        return f"{v:.1f}"
    if unit == "x":
        return f"{v:.1f}x"
    return f"{v:.1f}" if v >= 10 else f"{v:.2f}"


def _one_table(rows: list[Row]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        for c in r.values:
            if c not in cols:
                cols.append(c)
    head = "| op | case | metric | unit | " + " | ".join(cols) + " | note |"
    sep = "|" + "---|" * (len(cols) + 5)
    lines = [head, sep]
    for r in rows:
        cells = [_fmt(r.values.get(c), r.unit) if c in r.values else "" for c in cols]
        lines.append(f"| {r.op} | {r.case} | {r.metric} | {r.unit} | " + " | ".join(cells)
                     + f" | {r.note} |")
    return lines


def format_table(rows: list[Row]) -> str:
    """Markdown: one table per op (rows grouped by ``op`` in the order they first
    appear), each with only the columns its rows have."""
    groups: dict[str, list[Row]] = {}
    for r in rows:
        groups.setdefault(r.op, []).append(r)
    return "\n\n".join("\n".join(_one_table(g)) for g in groups.values())


def collect(quick: bool = False, only: Optional[str] = None) -> list[Row]:
    import importlib
    import sys

    rows: list[Row] = []
    for name in MODULES:
        if only and only not in name:
            continue
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        rows += importlib.import_module(name).rows(quick=quick)
        print(f"[bench] {name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return rows


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="small sizes (a smoke test of the harness, not real numbers)")
    parser.add_argument("--only", default=None, help="run only modules whose name contains this")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--readme", default=None, metavar="README.md",
                        help="also write the table between the BENCH-TABLE markers of this file")


def run_cli(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    rows = collect(quick=args.quick, only=args.only)
    text = f"Measured on {machine_summary()}.\n\n{format_table(rows)}"
    print(text)
    if args.readme:
        write_readme_table(args.readme, text)
    return 0


def write_readme_table(path: str, text: str) -> None:
    """Replace what stands between the BENCH-TABLE markers of ``path`` with ``text``."""
    start, end = "<!-- BENCH-TABLE-START -->", "<!-- BENCH-TABLE-END -->"
    with open(path) as f:
        doc = f.read()
    if start not in doc or end not in doc:
        raise ValueError(f"{path}: no {start} ... {end} markers")
    head, rest = doc.split(start, 1)
    _, tail = rest.split(end, 1)
    with open(path, "w") as f:
        f.write(f"{head}{start}\n{text}\n{end}{tail}")
