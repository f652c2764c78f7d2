"""Build script for the C++ CPU kernels (``mononerd._C``).

The extension uses pybind11 only: no torch headers, no ABI tie to a torch
version. Tensors cross the boundary as zero-copy NumPy views.

On x86-64 the kernels are built twice from the same sources: ``mononerd._C``
for the portable baseline (AVX2 + FMA) and ``mononerd._C_avx512`` with
AVX-512 (F, VL, DQ, BW; 16-lane float vectors in csrc/common/simd.h).
``mononerd.ops`` loads the AVX-512 module only when the CPU and the OS support
it (asked through the baseline module), else the baseline; MONONERD_ISA=avx2
at run time forces the baseline.

Environment switches:
  MONONERD_NATIVE=1   one module, compiled with -march=native instead of the portable baseline
  MONONERD_DEBUG=1    -O1 -g, bounds checks in the kernels (MONONERD_DEBUG macro)
  MONONERD_ASAN=1     AddressSanitizer + UBSan (implies MONONERD_DEBUG)
  MONONERD_BUILD_JOBS=N  parallel compile jobs (default: one per core)
"""

import glob
import os
import platform

from pybind11.setup_helpers import ParallelCompile, Pybind11Extension, build_ext
from setuptools import setup


def _flag(name: str) -> bool:
    return os.environ.get(name, "0").lower() in ("1", "true", "yes", "on")


X86_64 = platform.machine().lower() in ("x86_64", "amd64")
AVX512 = ["-mavx512f", "-mavx512vl", "-mavx512dq", "-mavx512bw"]  # x86-64-v4


def compile_args() -> tuple[list[str], list[str], list[tuple[str, str]]]:
    cflags = ["-std=c++17", "-fopenmp", "-fno-math-errno", "-fno-trapping-math", "-Wall", "-Wextra",
              "-Wno-psabi"]  # simd.h vectors pass only between functions of one file
    lflags = ["-fopenmp"]
    macros: list[tuple[str, str]] = []
    debug = _flag("MONONERD_DEBUG") or _flag("MONONERD_ASAN")
    if debug:
        cflags += ["-O1", "-g", "-fno-omit-frame-pointer", "-D_GLIBCXX_ASSERTIONS"]
        macros.append(("MONONERD_DEBUG", "1"))
    else:
        cflags += ["-O3", "-g0"]
    if _flag("MONONERD_ASAN"):
        san = ["-fsanitize=address,undefined"]
        cflags += san
        lflags += san
    if _flag("MONONERD_NATIVE"):
        cflags.append("-march=native")
    elif X86_64:
        # Portable SIMD baseline: every x86-64 CPU since 2013 (Haswell / Zen).
        cflags += ["-mavx2", "-mfma"]
    return cflags, lflags, macros


def extension(name: str, extra_cflags: list[str], optional: bool = False) -> Pybind11Extension:
    """The kernels as the module mononerd.<name> (PYBIND11_MODULE takes its name from a macro).

    optional: a compile failure skips this module (with setuptools' warning) instead of
    failing the install."""
    cflags, lflags, macros = compile_args()
    return Pybind11Extension(
        f"mononerd.{name}",
        sorted(glob.glob("csrc/**/*.cpp", recursive=True)),
        depends=sorted(glob.glob("csrc/**/*.h", recursive=True)),  # rebuild on header edits
        include_dirs=["csrc"],
        extra_compile_args=cflags + extra_cflags,
        extra_link_args=lflags,
        define_macros=macros + [("MONONERD_MODULE", name)],
        cxx_std=17,
        optional=optional,
    )


ext_modules = [extension("_C", [])]
if X86_64 and not _flag("MONONERD_NATIVE"):
    # optional: a toolchain without AVX-512 support still installs the baseline
    ext_modules.append(extension("_C_avx512", AVX512, optional=True))


class BuildExt(build_ext):
    """build_ext with one temporary folder per module: the modules compile the
    same sources with different flags, so their object files must not mix. The modules
    build one after the other (``-j`` would run them in threads that share
    ``build_temp``); the files of each module still compile in parallel (ParallelCompile)."""

    def finalize_options(self):
        super().finalize_options()
        self.parallel = None

    def build_extension(self, ext):
        base = self.build_temp
        self.build_temp = os.path.join(base, ext.name)
        try:
            super().build_extension(ext)
        finally:
            self.build_temp = base


ParallelCompile("MONONERD_BUILD_JOBS", default=0).install()  # default: one job per core
setup(ext_modules=ext_modules, cmdclass={"build_ext": BuildExt})
