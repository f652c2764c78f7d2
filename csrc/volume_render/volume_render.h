// Fused volume rendering along camera rays (MonoNeRD Eqs. 3, 4, 11, 12).
//
// Per pixel (b, h, w) with D planes, delta_k = (t[b,k+1] - t[b,k]) * ray_norm:
//   sigma_k = density_k                                      (mode DENSITY)
//           = (1/beta) * 0.5 * exp(-|s|/beta)       s > 0     (mode SDF)
//             (1/beta) * (1 - 0.5 * exp(-|s|/beta)) s <= 0
//   tau_k = sigma_k delta_k,  P_k = sum_{j<k} tau_j,  T_k = exp(-P_k)
//   w_k = T_k (1 - exp(-tau_k)),  O = sum_k w_k
//   out_c = sum_k w_k v_{c,k} + (1 - O) bg_c
//   depth = sum_k w_k (t_k + t_{k+1}) / 2 + (1 - O) bg_depth[b]
//
// Stop index: kstop = first k with P_{k+1} > CUTOFF (the log-transmittance
// below which exp underflows to 0 in the working precision) or P_{k+1} NaN (a
// NaN sdf or density at plane k), D if none; pstop = P_kstop (P_D if kstop == D;
// finite unless an input is infinite). Both are per-pixel forward outputs, so the
// backward replays the ray backwards from kstop with
//   T_k = exp(-P_k),  P_k = P_{k+1} - tau_k  (a compensated hi + lo pair in T),
//   R_k = alpha_k e_k + (1 - alpha_k) R_{k+1}            (stable, convex)
//   dL/dtau_k = T_{k+1} (e_k - R_{k+1})
// where e_k = dL/dw_k is the upstream gradient seen by weight k. Nothing per
// sample is stored between the passes. Behind kstop T_k is taken as 0 after the
// cutoff (zero gradient) and as NaN after a NaN tau (the backward recomputes
// tau_kstop to tell them apart), which gives the reference's pattern: the value
// gradients of the planes before the NaN stay finite, the rest of the ray is NaN.
//
// beta (SDF mode) must be >= BetaMin<T> after rounding to T: then 1/beta and
// 1/beta^2, the scales of sigma, dsigma/ds and dsigma/dbeta, are finite normal
// numbers (a subnormal beta would also read as 0 under the kernels' DAZ mode).
//
// The entry points below are bound (bind.cpp) as mononerd._C.volume_render_forward /
// _backward, keyword-only, and called with keywords from mononerd/ops/volume_render.py.
//
// Layouts (element strides; the last axis W must have unit stride):
//   values [B,K,D,H,W] (K may be 0), field [B,D,H,W], t [B,D+1], ray_norm [B,H,W]
//   bg_value [K], bg_depth [B]; outputs out [B,K,H,W], depth/opacity [B,H,W],
//   weights [B,D,H,W] (optional), kstop int32 [B,H,W], pstop float64 [B,H,W].
#pragma once

#include <pybind11/numpy.h>

#include <cstdint>
#include <optional>

namespace mononerd {
namespace volume_render {

enum Mode : int { kSdf = 0, kDensity = 1 };

template <typename T>
struct Cutoff;
template <>
struct Cutoff<float> {
  static constexpr double value = 87.0;  // exp(-87) ~ 1.6e-38, FLT_MIN ~ 1.2e-38
};
template <>
struct Cutoff<double> {
  static constexpr double value = 708.0;  // exp(-708) ~ 3.3e-308
};

template <typename T>
struct BetaMin;
template <>
struct BetaMin<float> {
  static constexpr double value = 1e-18;  // 1/beta^2 = 1e36 < FLT_MAX ~ 3.4e38
};
template <>
struct BetaMin<double> {
  static constexpr double value = 1e-150;  // 1/beta^2 = 1e300 < DBL_MAX ~ 1.8e308
};

namespace py = pybind11;

// Forward: renders every pixel (see above).
// Args:
//   values     [B, K, D, H, W] float32 or float64, or None (no values: K = 0)
//   field      [B, D, H, W] like values: the sdf (mode kSdf) or the density (kDensity)
//   mode       kSdf (0) or kDensity (1)
//   beta       SDF mode: >= BetaMin<T> after rounding to T (ignored in density mode)
//   t          [B, D + 1] plane boundaries;  ray_norm  [B, H, W]
//   bg_value   [K];  bg_depth  [B]
//   out_values [B, K, H, W] (None when K = 0), out_depth / out_opacity [B, H, W],
//   out_weights [B, D, H, W] or None, out_kstop int32 [B, H, W], out_pstop float64
//              [B, H, W]: written, any strides with a unit W stride
//   num_threads OpenMP threads (>= 1)
// Returns whether a density was negative (density mode: an invalid input, which the
// caller rejects; the outputs are then undefined). Raises ValueError
// (std::invalid_argument) naming the argument for a wrong dtype, rank or shape, or a
// too small beta.
bool forward(const std::optional<py::array>& values, const py::array& field, int mode,
             double beta, const py::array& t, const py::array& ray_norm,
             const py::array& bg_value, const py::array& bg_depth,
             const std::optional<py::array>& out_values, const py::array& out_depth,
             const py::array& out_opacity, const std::optional<py::array>& out_weights,
             const py::array& out_kstop, const py::array& out_pstop, int num_threads);

// Backward: the gradients for upstream gradients of the forward's outputs.
// Args:
//   values .. bg_depth  as given to forward();  kstop, pstop  the forward's outputs
//   g_values   [B, K, H, W] or None (no gradient of the rendered values)
//   g_depth, g_opacity  [B, H, W];  g_weights  [B, D, H, W] or None
//   grad_values [B, K, D, H, W] or None (not needed);  grad_field  [B, D, H, W]:
//              overwritten
//   num_threads OpenMP threads (>= 1)
// Returns dL/dbeta (0 in density mode); bitwise the same for any num_threads.
double backward(const std::optional<py::array>& values, const py::array& field, int mode,
                double beta, const py::array& t, const py::array& ray_norm,
                const py::array& bg_value, const py::array& bg_depth, const py::array& kstop,
                const py::array& pstop, const std::optional<py::array>& g_values,
                const py::array& g_depth, const py::array& g_opacity,
                const std::optional<py::array>& g_weights,
                const std::optional<py::array>& grad_values, const py::array& grad_field,
                int num_threads);

}  // namespace volume_render
}  // namespace mononerd
