"""Build script for the C++ CPU kernels (``mononerd._C``).

The extension uses pybind11 only: no torch headers, no ABI tie to a torch
version. Tensors cross the boundary as zero-copy NumPy views.

Environment switches:
  MONONERD_NATIVE=1   compile with -march=native instead of the portable baseline
  MONONERD_DEBUG=1    -O1 -g, bounds checks in the kernels (MONONERD_DEBUG macro)
  MONONERD_ASAN=1     AddressSanitizer + UBSan (implies MONONERD_DEBUG)
"""

import glob
import os
import platform

from pybind11.setup_helpers import Pybind11Extension, build_ext
from setuptools import setup


def _flag(name: str) -> bool:
    return os.environ.get(name, "0").lower() in ("1", "true", "yes", "on")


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
    elif platform.machine().lower() in ("x86_64", "amd64"):
        # Portable SIMD baseline: every x86-64 CPU since 2013 (Haswell / Zen).
        cflags += ["-mavx2", "-mfma"]
    return cflags, lflags, macros


cflags, lflags, macros = compile_args()
ext = Pybind11Extension(
    "mononerd._C",
    sorted(glob.glob("csrc/**/*.cpp", recursive=True)),
    include_dirs=["csrc"],
    extra_compile_args=cflags,
    extra_link_args=lflags,
    define_macros=macros,
    cxx_std=17,
)

setup(ext_modules=[ext], cmdclass={"build_ext": build_ext})
