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
// Layouts: every array is a strided NumPy view (element strides); any strides
// work (the upstream gradient G included: stride 0 where it is broadcast, e.g. the
// gradient of out.sum()). Channels-last-3d features (unit channel stride) are the fast path: each
// corner is C contiguous values, so the gather, the gated store and the backward
// scatter are vector loops over C. With channel-strided (default NCDHW)
// features the forward copies each tile's bounding box of the frustum into a
// small channels-last buffer (8 x 8 transposes; sparse tiles gather plane by
// plane instead), and channel-strided outputs are staged per tile and written
// run by run (whole cache lines, non-temporal stores); the backward runs over
// channel-strided arrays channel by channel (below). No loop touches C pages
// per item.
//
// Parallelism (parallel_for_dynamic, common/parallel.h: FTZ/DAZ, an exception in a
// task is rethrown on the calling thread). Forward: one task per tile of items
// (16 x 16 x 8 voxels, or 1024 points), dynamic schedule; each output element is
// written once. Backward (a
// scatter): the D axis of the gradients is cut into fixed slabs of kSlab
// planes, one task each (dynamic schedule). A task zeroes its slab, then walks,
// in the global item order, the items that have a corner in it (grid rows: the
// ix interval that the row's affine depth puts there; points: a stable
// binning), and adds the contributions of those corners. Every gradient element
// has one writer and sums its terms in the global item order: bitwise the same
// result for any thread count, without atomics. The items are taken in tiles
// of a few thousand. Channels-last feature gradients: item by item, a vector
// loop over C per corner. Channel-strided (NCDHW) ones: channel by channel over
// the tile, reusing its weights and bases for every channel, so that one
// channel's pass touches only the few lines of that channel's planes around the
// tile's corners; the terms of consecutive items with the same corners are
// summed before they are added (a fixed grouping: still the same bits for any
// thread count), and the density gradient's sum_c G_c s_c accumulates in the same
// pass (per group of items with the same corners, the 8 values F_c[corner] are
// loaded once per channel; per item, sum_c G_c F_c[corner k] for each corner).
// Channels-last: a vector reduction over C per corner, next to the scatter. Both
// write straight into the gradients: the backward's temporaries are the tile's
// lists.
#pragma once

#include <cmath>
#include <cstdint>

namespace mononerd {
namespace frustum_sampling {

constexpr int64_t kSlab = 4;  // backward: planes per task

// Geometry shared by all items of one call.
struct Geometry {
  int64_t D = 1, H = 1, W = 1;     // frustum sizes
  double w_img1 = 1, h_img1 = 1;   // W_img - 1, H_img - 1
  double z_first = 0, z_span = 1;  // z_first, z_last - z_first
  double sx = 2, sy = 2, sz = 2;   // 2 / (W_img - 1), 2 / (H_img - 1), 2 / (z_last - z_first)
};

// The trilinear stencil of one point. Corner k = 4a + 2b + c sits at
// (d0 + a, h0 + b, w0 + c) with weight (a ? td : 1 - td)(b ? th : 1 - th)(c ? tw : 1 - tw);
// bit k of `mask` says it is inside the frustum.
struct Corners {
  int64_t d0 = 0, h0 = 0, w0 = 0;
  double td = 0, th = 0, tw = 0;
  unsigned mask = 0;
};

// Frustum index coordinates of a point; false for an invalid point.
inline bool frustum_coords(const double* q, double x, double y, double z, const Geometry& g,
                           double* fd, double* fh, double* fw) {
  const double zc = q[12] * x + q[13] * y + q[14] * z + q[15];
  if (!(zc > 0.0)) return false;  // behind the camera, z = 0, or NaN
  const double rh = 1.0 / (q[8] * x + q[9] * y + q[10] * z + q[11]);
  const double u = (q[0] * x + q[1] * y + q[2] * z + q[3]) * rh;
  const double v = (q[4] * x + q[5] * y + q[6] * z + q[7]) * rh;
  const double gx = u * g.sx - 1.0;
  const double gy = v * g.sy - 1.0;
  const double gz = (zc - g.z_first) * g.sz - 1.0;
  if (!std::isfinite(gx) || !std::isfinite(gy) || !std::isfinite(gz)) return false;
  // Clamping far outside the volume keeps floor() representable; it changes no
  // result (both corners stay outside, and a size-1 axis still maps to 0).
  auto unnorm = [](double gc, int64_t size) {
    const double f = ((gc + 1.0) * 0.5) * static_cast<double>(size - 1);
    const double hi = static_cast<double>(size) + 1.0;
    return f < -2.0 ? -2.0 : (f > hi ? hi : f);
  };
  *fw = unnorm(gx, g.W);
  *fh = unnorm(gy, g.H);
  *fd = unnorm(gz, g.D);
  return true;
}

// Bits of the corners whose index along one axis (i0 + a, a = 0, 1) is in [lo, hi):
// 1 for a = 0, 2 for a = 1.
inline unsigned axis_bits(int64_t i0, int64_t lo, int64_t hi) {
  return (i0 >= lo && i0 < hi ? 1u : 0u) | (i0 + 1 >= lo && i0 + 1 < hi ? 2u : 0u);
}

// Expand per-axis bits to the 8-corner mask (k = 4a + 2b + c).
inline unsigned corner_mask(unsigned bd, unsigned bh, unsigned bw) {
  const unsigned md = ((bd & 1u) ? 0x0Fu : 0u) | ((bd & 2u) ? 0xF0u : 0u);
  const unsigned mh = ((bh & 1u) ? 0x33u : 0u) | ((bh & 2u) ? 0xCCu : 0u);
  const unsigned mw = ((bw & 1u) ? 0x55u : 0u) | ((bw & 2u) ? 0xAAu : 0u);
  return md & mh & mw;
}

// Corners of a point; false for an invalid point (mask 0 then).
inline bool make_corners(const double* q, double x, double y, double z, const Geometry& g,
                         Corners* s) {
  double fd, fh, fw;
  s->mask = 0;
  if (!frustum_coords(q, x, y, z, g, &fd, &fh, &fw)) return false;
  const double d0 = std::floor(fd), h0 = std::floor(fh), w0 = std::floor(fw);
  s->td = fd - d0;
  s->th = fh - h0;
  s->tw = fw - w0;
  s->d0 = static_cast<int64_t>(d0);
  s->h0 = static_cast<int64_t>(h0);
  s->w0 = static_cast<int64_t>(w0);
  s->mask = corner_mask(axis_bits(s->d0, 0, g.D), axis_bits(s->h0, 0, g.H),
                        axis_bits(s->w0, 0, g.W));
  return true;
}

// Frustum coordinates of the items ix0 .. ix0 + n - 1 of one grid row, whose
// linear forms (h0, h1, h2, zc) are c[j] + ix * e[j]: the arithmetic of
// frustum_coords, written branch-free so that it vectorises. Out: floor indices
// (as doubles), fractions, and ok = 1 (valid) / 0 (invalid; then all zeros).
struct RowCoords {
  double *d0, *h0, *w0, *td, *th, *tw, *ok;  // [n] each
};

inline void row_coords(const double* c, const double* e, int64_t ix0, int n, const Geometry& g,
                       const RowCoords& r) {
  const double c0 = c[0], c1 = c[1], c2 = c[2], c3 = c[3];
  const double e0 = e[0], e1 = e[1], e2 = e[2], e3 = e[3];
  const double sx = g.sx, sy = g.sy, sz = g.sz, zf = g.z_first;
  const double sW = static_cast<double>(g.W - 1), sH = static_cast<double>(g.H - 1),
               sD = static_cast<double>(g.D - 1);
  const double hW = static_cast<double>(g.W) + 1.0, hH = static_cast<double>(g.H) + 1.0,
               hD = static_cast<double>(g.D) + 1.0;
  const double t0 = static_cast<double>(ix0);
  double* __restrict d0 = r.d0;
  double* __restrict h0 = r.h0;
  double* __restrict w0 = r.w0;
  double* __restrict td = r.td;
  double* __restrict th = r.th;
  double* __restrict tw = r.tw;
  double* __restrict okp = r.ok;
#pragma omp simd
  for (int i = 0; i < n; ++i) {
    const double t = t0 + static_cast<double>(i);
    const double zc = c3 + t * e3, rh = 1.0 / (c2 + t * e2);
    const double u = (c0 + t * e0) * rh, v = (c1 + t * e1) * rh;
    const double gx = u * sx - 1.0, gy = v * sy - 1.0;
    const double gz = (zc - zf) * sz - 1.0;
    // x - x == 0 is false exactly for inf and NaN.
    const bool ok = (zc > 0.0) & (gx - gx == 0.0) & (gy - gy == 0.0) & (gz - gz == 0.0);
    double fw = ((gx + 1.0) * 0.5) * sW, fh = ((gy + 1.0) * 0.5) * sH;
    double fd = ((gz + 1.0) * 0.5) * sD;
    fw = ok ? fw : 0.0;
    fh = ok ? fh : 0.0;
    fd = ok ? fd : 0.0;
    fw = fw < -2.0 ? -2.0 : fw;
    fw = fw > hW ? hW : fw;
    fh = fh < -2.0 ? -2.0 : fh;
    fh = fh > hH ? hH : fh;
    fd = fd < -2.0 ? -2.0 : fd;
    fd = fd > hD ? hD : fd;
    const double a = std::floor(fd), b = std::floor(fh), cc = std::floor(fw);
    d0[i] = a;
    h0[i] = b;
    w0[i] = cc;
    td[i] = fd - a;
    th[i] = fh - b;
    tw[i] = fw - cc;
    okp[i] = ok ? 1.0 : 0.0;
  }
}

// Corners of item i of a row_coords result; false for an invalid item.
inline bool row_corners(const RowCoords& r, int i, const Geometry& g, Corners* s) {
  s->mask = 0;
  if (r.ok[i] == 0.0) return false;
  s->d0 = static_cast<int64_t>(r.d0[i]);
  s->h0 = static_cast<int64_t>(r.h0[i]);
  s->w0 = static_cast<int64_t>(r.w0[i]);
  s->td = r.td[i];
  s->th = r.th[i];
  s->tw = r.tw[i];
  s->mask = corner_mask(axis_bits(s->d0, 0, g.D), axis_bits(s->h0, 0, g.H),
                        axis_bits(s->w0, 0, g.W));
  return true;
}

// The 8 corner weights, in the tensor dtype.
template <typename T>
inline void corner_weights(const Corners& s, T* w) {
  const double wd[2] = {1.0 - s.td, s.td}, wh[2] = {1.0 - s.th, s.th},
               ww[2] = {1.0 - s.tw, s.tw};
  for (int k = 0; k < 8; ++k)
    w[k] = static_cast<T>(wd[k >> 2] * wh[(k >> 1) & 1] * ww[k & 1]);
}

}  // namespace frustum_sampling
}  // namespace mononerd
