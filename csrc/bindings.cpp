// The Python extension module: `mononerd._C` (portable baseline) or, built
// from the same sources with AVX-512 enabled, `mononerd._C_avx512`; setup.py
// passes the name as MONONERD_MODULE. Each op folder provides a
// `bind_<op>(module)` function with its `m.def`s; this file only lists them.
#include <pybind11/pybind11.h>

#include "common/simd.h"
#include "common/vmath.h"
#include "volume_render/volume_render.h"

namespace py = pybind11;

namespace mononerd {
void bind_volume_render(py::module_& m);
void bind_frustum_sampling(py::module_& m);
void bind_boxes(py::module_& m);
}  // namespace mononerd

#ifndef MONONERD_MODULE
#define MONONERD_MODULE _C
#endif

namespace {

// The instruction set this module was compiled for (the widest one it may use).
const char* compiled_isa() {
#if defined(__AVX512F__)
  return "avx512";
#elif defined(__AVX2__)
  return "avx2";
#elif defined(__aarch64__)
  return "neon";
#else
  return "generic";
#endif
}

// True when the CPU and the OS (saved register state) support everything
// mononerd._C_avx512 is compiled for. Called in the baseline module, before
// the AVX-512 one is loaded.
bool cpu_has_avx512() {
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
         __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512bw");
#else
  return false;
#endif
}

}  // namespace

PYBIND11_MODULE(MONONERD_MODULE, m) {
  m.doc() = "mononerd CPU kernels (pybind11, OpenMP; no torch headers)";
  m.attr("isa") = compiled_isa();
  m.attr("simd_bytes") = MONONERD_SIMD_BYTES;
  m.def("cpu_has_avx512", &cpu_has_avx512,
        "True if this CPU and OS can run mononerd._C_avx512 (AVX-512 F, VL, DQ, BW).");
#ifdef MONONERD_DEBUG
  m.attr("debug") = true;
#else
  m.attr("debug") = false;
#endif
  // Exposed for tests of the vectorised math used by the kernels.
  m.def("vexp_f32", [](float x) { return mononerd::vmath::exp(x); });
  m.def("vexp_f64", [](double x) { return mononerd::vmath::exp(x); });
  m.def("vexpm1_f32", [](float x) { return mononerd::vmath::expm1(x); });
  m.def("vexpm1_f64", [](double x) { return mononerd::vmath::expm1(x); });
  // Constants of the volume_render contract (volume_render.h), keyed by dtype name;
  // mononerd/ops/volume_render.py holds the same values and a test ties them.
  {
    namespace vr = mononerd::volume_render;
    py::dict cutoff, beta_min;
    cutoff["float32"] = vr::Cutoff<float>::value;
    cutoff["float64"] = vr::Cutoff<double>::value;
    beta_min["float32"] = vr::BetaMin<float>::value;
    beta_min["float64"] = vr::BetaMin<double>::value;
    m.attr("volume_render_cutoff") = cutoff;
    m.attr("volume_render_beta_min") = beta_min;
  }
  mononerd::bind_volume_render(m);
  mononerd::bind_frustum_sampling(m);
  mononerd::bind_boxes(m);
}
