// Trilinear sampling of a camera frustum at projected 3-D points, with an
// optional tanh(density) gate (MonoNeRD "Voxel Features Generation", and the
// SDF loss at LiDAR points). The Python side (mononerd/ops/frustum_sampling.py)
// documents the op; this header states only what the kernels need.
//
// Items. Item (b, iz, iy, ix) is the point
//   grid:   p = origin + (ix, iy, iz) * step           (voxel centres, NZ x NY x NX)
//   points: p = points[b, ix]   with NZ = NY = 1, NX = N
// and Q[b] (float64 [B, 4, 4], composed on the Python side) maps it to
//   (h0, h1, h2) = Q[b][0..2] . [p, 1]   (homogeneous pixel: P2 cam_from_grid)
//   zc           = Q[b][3]    . [p, 1]   (camera depth)
//   u = h0 / h2, v = h1 / h2.
// An item is *valid* iff zc > 0 and the normalised coordinates
//   gx = u / (W_img - 1) * 2 - 1, gy = v / (H_img - 1) * 2 - 1,
//   gz = (zc - z_first) / (z_last - z_first) * 2 - 1
// are finite; an invalid item gives exactly 0 (never NaN) and no gradient.
// Frustum indices (align_corners=True, exactly as F.grid_sample unnormalises):
//   fw = ((gx + 1) / 2) (W - 1), fh = ((gy + 1) / 2) (H - 1), fd = ((gz + 1) / 2) (D - 1)
// (a size-1 axis maps every finite coordinate to index 0), then the 8 corners
// floor(f) + {0, 1} per axis with weights (1 - t, t), t = f - floor(f); corners
// outside [0, size) are skipped (zero padding). The coordinate arithmetic is in
// float64 for both dtypes (one reciprocal of h2 per point, the normalisations as
// multiplications); the gathers and sums are in the tensor dtype T.
//
// Output, per channel c, with s_c = sum_k w_k F[b, c, corner_k]:
//   out[b, c, iz, iy, ix] = s_c * gate,  gate = tanh(sum_k w_k density[b, 0, corner_k])
//   (gate = 1 without density).
// Backward, upstream gradient G:
//   dF[b, c, corner_k]   += w_k * (G_c * gate)
//   dden[b, 0, corner_k] += w_k * (sum_c G_c s_c) * sech^2(x),  x = the density sample
// where sum_c G_c s_c is re-gathered from F (the forward output is not read, so it
// may be modified in place before the backward) and sech^2(x) = 4 e / (1 + e)^2,
// e = exp(-2|x|) (not 1 - gate^2, which cancels where the gate saturates).
//
//
// This header is the contract of the two entry points below (bound as
// mononerd._C.frustum_sampling_forward / _backward, called with keywords from
// mononerd/ops/frustum_sampling.py). kernel_cpu.h holds what the forward
// (forward_cpu.cpp) and the backward (backward_cpu.cpp) share, and how they lay
// out and split the work.
#pragma once

#include <pybind11/numpy.h>

#include <array>
#include <cstdint>
#include <optional>

namespace mononerd {
namespace frustum_sampling {

namespace py = pybind11;

// The geometry of one call: what the items are and how they project.
//   grid_shape   (NZ, NY, NX): grid mode, items at origin + (ix, iy, iz) * step;
//                ignored with points
//   origin, step (x, y, z) of voxel (0, 0, 0) and the voxel size (grid mode)
//   image_size   (H_img, W_img), both finite and > 1
//   depth_range  (z_first, z_last), finite, z_first != z_last
struct Sampling {
  std::array<int64_t, 3> grid_shape;
  std::array<double, 3> origin, step;
  std::array<double, 2> image_size, depth_range;
};

// Forward: out[b, c, item] = s_c * gate (see above).
// Args:
//   features  [B, C, D, H, W] float32 or float64, any strides, C, D, H, W >= 1
//   density   [B, 1, D, H, W] like features, or None (gate = 1)
//   mats      [B, 4, 4] float64: Q[b]
//   points    [B, N, 3] like features (sample_frustum items), or None (grid items)
//   sampling  the geometry (above)
//   out       [B, C, NZ, NY, NX] (points: [B, C, 1, 1, N]) like features, writable,
//             any strides; every element is written
//   num_threads  OpenMP threads (>= 1)
// Raises ValueError (std::invalid_argument) naming the argument for a wrong dtype,
// rank, shape or geometry; MemoryError for a failed buffer allocation.
void forward(const py::array& features, const std::optional<py::array>& density,
             const py::array& mats, const std::optional<py::array>& points,
             const Sampling& sampling, const py::array& out, int num_threads);

// Backward: the gradients of the forward's inputs for an upstream gradient G.
// Args:
//   features, density, mats, points, sampling  as given to forward()
//   g_out          [B, C, NZ, NY, NX] (points: [B, C, 1, 1, N]): G, any strides
//                  (stride 0 where broadcast)
//   grad_features  [B, C, D, H, W] like features, dense NCDHW or NDHWC, or None
//   grad_density   [B, 1, D, H, W], contiguous, or None (needs density)
//   num_threads    OpenMP threads (>= 1)
// Overwrites each given gradient (no accumulation); bitwise the same result for
// any num_threads. The forward's output is not needed. Raises as forward().
void backward(const py::array& features, const std::optional<py::array>& density,
              const py::array& mats, const std::optional<py::array>& points,
              const Sampling& sampling, const py::array& g_out,
              const std::optional<py::array>& grad_features,
              const std::optional<py::array>& grad_density, int num_threads);

}  // namespace frustum_sampling
}  // namespace mononerd
