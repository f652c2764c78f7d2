// What the CPU forward (forward_cpu.cpp) and backward (backward_cpu.cpp) of
// the frustum sampling ops share: the projection of items to trilinear corners,
// the validated arguments, the gate, and the test hooks. The math is stated in
// frustum_sampling.h; the layouts and the work split here.
//
// Grid items under a separable projection with channel-strided features (the
// default camera with NCDHW arrays) take separable_cpu.cpp instead, chosen per
// call (separable_*_applies below; its own note states its layout and split).
// What follows is about the other paths.
//
// Layouts: every array is a strided NumPy view (element strides); any strides
// work (the upstream gradient G included: stride 0 where it is broadcast, e.g.
// the gradient of out.sum()). Both passes compute with vector loops over C:
// channels-last-3d arrays (unit channel stride) are used in place, each corner
// being C contiguous values; channel-strided (default NCDHW) ones go through a
// small channels-last box of the tile's cells (Box below, 8 x 8 transposes): the
// forward copies the features' box in, the backward copies the features' box in
// (for the density gradient) and accumulates the feature gradient's box, then
// adds it out. A tile whose box would be large compared to its items (sparse)
// runs plane by plane (forward) or channel by channel (backward) instead.
// Channel-strided outputs are staged per tile and written run by run (whole
// cache lines, non-temporal stores). No loop touches C pages per item.
//
// Parallelism (parallel_for_dynamic, common/parallel.h: FTZ/DAZ, an exception in a
// task is rethrown on the calling thread). Forward: one task per tile of items
// (16 x 16 x 8 voxels, or 1024 points), dynamic schedule; each output element is
// written once. Backward (a scatter): the D axis of the gradients is cut into
// fixed slabs of kSlab planes, one task each (dynamic schedule). A task zeroes
// its slab, then walks, in the global item order, the items that have a corner
// in it (grid rows: the ix interval that the row's affine depth puts there;
// points: a stable binning), and adds the contributions of those corners. The
// items are taken in tiles of up to kTileItems, one batch item each. Per tile:
// G of its items is gathered channels-last once; then item by item, the feature
// gradient's terms w_k G_c gate are added per corner (a vector loop over C), and
// the density gradient's sum_c G_c s_c is re-gathered from the features (a vector
// reduction over C per corner; the forward output is not needed). A feature
// gradient box is added into the gradient when its tile is done. The sparse
// fallback runs channel by channel over the tile, reusing its weights and bases
// for every channel, and sums the terms of consecutive items with the same
// corners before adding them. Every gradient element has one writer, and its
// terms are summed in an order fixed by the item order and the tiles: bitwise
// the same result for any thread count, without atomics.
#pragma once

#include <pybind11/numpy.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <climits>
#include <cmath>
#include <cstdint>
#include <new>
#include <optional>
#include <stdexcept>
#include <vector>

#include "common/array.h"
#include "common/transpose.h"
#include "common/vmath.h"
#include "frustum_sampling/frustum_sampling.h"

namespace mononerd {
namespace frustum_sampling {

constexpr int64_t kTileItems = 2048;  // items per list (a few hundred KB: stays in L2)
constexpr int64_t kSlab = 4;          // backward: planes per task
constexpr int64_t kBoxMaxCells = 1 << 15;  // largest box of cells copied channels-last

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

// The projection of one item: frustum index coordinates (fd, fh, fw) from its
// homogeneous pixel (h0, h1, h2) and camera depth zc, by the formula above
// (written once, here). Far outside the volume the indices are clamped to
// [-2, size + 1]: that changes no result (both corners stay outside, a size-1
// axis still maps to 0) and keeps floor() representable. An invalid item has
// ok = false and indices (0, 0, 0). Branch-free, so that row_coords vectorises.
struct Index {
  double d, h, w;
  bool ok;
};

// The normalised coordinates of the formula above, one per axis (rh = 1 / h2).
inline double norm_x(double h0, double rh, const Geometry& g) { return (h0 * rh) * g.sx - 1.0; }
inline double norm_y(double h1, double rh, const Geometry& g) { return (h1 * rh) * g.sy - 1.0; }
inline double norm_z(double zc, const Geometry& g) { return (zc - g.z_first) * g.sz - 1.0; }

// The index along an axis of `size` cells of normalised coordinate gc (0 where
// !ok), clamped to [-2, size + 1].
inline double unnormalise(double gc, bool ok, int64_t size) {
  double f = ((gc + 1.0) * 0.5) * static_cast<double>(size - 1);
  const double hi = static_cast<double>(size) + 1.0;
  f = ok ? f : 0.0;
  f = f < -2.0 ? -2.0 : f;
  return f > hi ? hi : f;
}

inline Index frustum_index(double h0, double h1, double h2, double zc, const Geometry& g) {
  const double rh = 1.0 / h2;
  const double gx = norm_x(h0, rh, g), gy = norm_y(h1, rh, g), gz = norm_z(zc, g);
  // x - x == 0 is false exactly for inf and NaN; !(zc > 0): behind the camera or NaN.
  const bool ok = (zc > 0.0) & (gx - gx == 0.0) & (gy - gy == 0.0) & (gz - gz == 0.0);
  return Index{unnormalise(gz, ok, g.D), unnormalise(gy, ok, g.H), unnormalise(gx, ok, g.W), ok};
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

// Corners of the point (x, y, z) under Q = q[16]; false for an invalid point (mask 0 then).
inline bool make_corners(const double* q, double x, double y, double z, const Geometry& g,
                         Corners* s) {
  const double h0 = q[0] * x + q[1] * y + q[2] * z + q[3];
  const double h1 = q[4] * x + q[5] * y + q[6] * z + q[7];
  const double h2 = q[8] * x + q[9] * y + q[10] * z + q[11];
  const double zc = q[12] * x + q[13] * y + q[14] * z + q[15];
  const Index f = frustum_index(h0, h1, h2, zc, g);
  s->mask = 0;
  if (!f.ok) return false;
  const double d0 = std::floor(f.d), h0i = std::floor(f.h), w0 = std::floor(f.w);
  s->td = f.d - d0;
  s->th = f.h - h0i;
  s->tw = f.w - w0;
  s->d0 = static_cast<int64_t>(d0);
  s->h0 = static_cast<int64_t>(h0i);
  s->w0 = static_cast<int64_t>(w0);
  s->mask = corner_mask(axis_bits(s->d0, 0, g.D), axis_bits(s->h0, 0, g.H),
                        axis_bits(s->w0, 0, g.W));
  return true;
}

// Frustum coordinates of the items ix0 .. ix0 + n - 1 of one grid row, whose
// linear forms (h0, h1, h2, zc) are c[j] + ix * e[j] (frustum_index, vectorised).
// Out: floor indices (as doubles), fractions, and ok = 1 (valid) / 0 (invalid;
// then all zeros).
struct RowCoords {
  double *d0, *h0, *w0, *td, *th, *tw, *ok;  // [n] each
};

inline void row_coords(const double* c, const double* e, int64_t ix0, int n, const Geometry& geo,
                       const RowCoords& r) {
  const Geometry g = geo;  // a local copy: provably not aliased by the stores below
  const double c0 = c[0], c1 = c[1], c2 = c[2], c3 = c[3];
  const double e0 = e[0], e1 = e[1], e2 = e[2], e3 = e[3];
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
    const Index f = frustum_index(c0 + t * e0, c1 + t * e1, c2 + t * e2, c3 + t * e3, g);
    const double a = std::floor(f.d), b = std::floor(f.h), cc = std::floor(f.w);
    d0[i] = a;
    h0[i] = b;
    w0[i] = cc;
    td[i] = f.d - a;
    th[i] = f.h - b;
    tw[i] = f.w - cc;
    okp[i] = f.ok ? 1.0 : 0.0;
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

// tanh through the vectorisable expm1 (a few ulp; +-1 for large |x|, NaN stays NaN).
template <typename T>
inline T fast_tanh(T x) {
  const T ax = std::fabs(x);
  const T e = vmath::expm1(T(-2) * ax);  // in (-1, 0]
  const T t = -e / (T(2) + e);
  return x < T(0) ? -t : t;
}

// x[i] = tanh(x[i]), vectorised.
template <typename T>
void tanh_list(T* x, int64_t n) {
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) x[i] = fast_tanh(x[i]);
}

// x[i] = tanh(x[i]) and d[i] = tanh'(x[i]) = sech^2(x[i]), vectorised. With
// e = exp(-2|x|): tanh = (1 - e) / (1 + e) (through expm1, as fast_tanh) and
// sech^2 = 4 e / (1 + e)^2, which keeps the relative accuracy of e where the gate
// saturates (1 - tanh^2 from a rounded tanh cancels there). NaN stays NaN.
template <typename T>
void tanh_sech2_list(T* x, T* d, int64_t n) {
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) {
    const T v = x[i];
    const vmath::ExpPair<T> p = vmath::exp_pair(T(-2) * std::fabs(v));
    const T t = -p.expm1 / (T(2) + p.expm1);
    const T q = T(1) + p.exp;
    x[i] = v < T(0) ? -t : t;
    d[i] = T(4) * p.exp / (q * q);
  }
}

// Offsets of the 8 corners relative to corner 0, for strides (sd, sh, sw).
struct CornerOffsets {
  int64_t o[8];
  CornerOffsets(int64_t sd, int64_t sh, int64_t sw) {
    for (int k = 0; k < 8; ++k) o[k] = (k & 4 ? sd : 0) + (k & 2 ? sh : 0) + (k & 1 ? sw : 0);
  }
};

template <typename T>
struct Args {
  View<const T, 5> feat;                // [B, C, D, H, W]
  std::optional<View<const T, 5>> den;  // [B, 1, D, H, W]
  std::optional<View<const T, 3>> pts;  // [B, N, 3]
  std::vector<double> q;                // [B][16], row-major 4x4 per batch item
  int64_t B = 0, C = 0, NZ = 1, NY = 1, NX = 0;
  double origin[3] = {0, 0, 0}, step[3] = {1, 1, 1};
  Geometry geo;
  CornerOffsets den_offsets{0, 0, 0};

  // Linear forms (h0, h1, h2, zc) of grid row (b, iz, iy): c[j] + ix * e[j].
  inline void row_lin(int64_t b, int64_t iz, int64_t iy, double* c, double* e) const {
    const double* m = q.data() + 16 * b;
    const double x = origin[0];
    const double y = origin[1] + static_cast<double>(iy) * step[1];
    const double z = origin[2] + static_cast<double>(iz) * step[2];
    for (int j = 0; j < 4; ++j) {
      c[j] = m[4 * j] * x + m[4 * j + 1] * y + m[4 * j + 2] * z + m[4 * j + 3];
      e[j] = m[4 * j] * step[0];
    }
  }
  // Corners of point n of batch item b (sample_frustum).
  inline bool point_corners(int64_t b, int64_t n, Corners* s) const {
    const T* p = pts->ptr(b, n, 0);
    const int64_t st = pts->stride[2];
    return make_corners(q.data() + 16 * b, static_cast<double>(p[0]),
                        static_cast<double>(p[st]), static_cast<double>(p[2 * st]), geo, s);
  }
  // The density sample sum_k w_k density[corner_k] (0 without density); the gate is
  // its tanh, taken later for a whole list at once (tanh_list, vectorised).
  inline T density_sample(int64_t b, const Corners& s, const T* w) const {
    if (!den) return T(0);
    // Offsets as integers first: corner 0 itself may lie outside the volume.
    const int64_t base = b * den->stride[0] + s.d0 * den->stride[2] + s.h0 * den->stride[3] +
                         s.w0 * den->stride[4];
    const T* p = den->data;
    const int64_t* o = den_offsets.o;
    if (s.mask == 0xFFu)
      return w[0] * p[base + o[0]] + w[1] * p[base + o[1]] + w[2] * p[base + o[2]] +
             w[3] * p[base + o[3]] + w[4] * p[base + o[4]] + w[5] * p[base + o[5]] +
             w[6] * p[base + o[6]] + w[7] * p[base + o[7]];
    T sd = T(0);
    for (int k = 0; k < 8; ++k)
      if (s.mask >> k & 1u) sd += w[k] * p[base + o[k]];
    return sd;
  }
  inline int64_t feat_base(int64_t b, const Corners& s) const {
    return b * feat.stride[0] + s.d0 * feat.stride[2] + s.h0 * feat.stride[3] +
           s.w0 * feat.stride[4];
  }
};

// Storage for one row_coords call of up to n items.
struct RowBuffer {
  std::vector<double> buf;
  RowCoords rc;
  explicit RowBuffer(int64_t n) : buf(static_cast<size_t>(7 * std::max<int64_t>(n, 1))) {
    double* p = buf.data();
    const size_t m = buf.size() / 7;
    rc = RowCoords{p, p + m, p + 2 * m, p + 3 * m, p + 4 * m, p + 5 * m, p + 6 * m};
  }
  RowBuffer(const RowBuffer&) = delete;  // rc points into buf: a copy would alias it
  RowBuffer(RowBuffer&&) = default;      // moving the vector keeps its storage
  RowBuffer& operator=(const RowBuffer&) = delete;
};

template <typename T>
inline Args<T> make_args(const py::array& features, const std::optional<py::array>& density,
                         const py::array& mats, const std::optional<py::array>& points,
                         const Sampling& sampling) {
  const auto& [grid_shape, origin, step, image_size, depth_range] = sampling;
  Args<T> a;
  a.feat = view<const T, 5>(features, "features");
  a.B = a.feat.size[0];
  a.C = a.feat.size[1];
  a.geo.D = a.feat.size[2];
  a.geo.H = a.feat.size[3];
  a.geo.W = a.feat.size[4];
  if (a.C < 1 || a.geo.D < 1 || a.geo.H < 1 || a.geo.W < 1)
    throw std::invalid_argument("features: C, D, H and W must be >= 1");
  if (density) {
    a.den = view<const T, 5>(*density, "density");
    check_dim(*a.den, 0, a.B, "density");
    check_dim(*a.den, 1, 1, "density");
    for (int d = 2; d < 5; ++d) check_dim(*a.den, d, a.feat.size[d], "density");
    a.den_offsets = CornerOffsets(a.den->stride[2], a.den->stride[3], a.den->stride[4]);
  }
  auto qv = view<const double, 3>(mats, "mats");
  check_dim(qv, 0, a.B, "mats");
  check_dim(qv, 1, 4, "mats");
  check_dim(qv, 2, 4, "mats");
  a.q.resize(static_cast<size_t>(16 * a.B));
  for (int64_t b = 0; b < a.B; ++b)
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) a.q[static_cast<size_t>(16 * b + 4 * i + j)] = qv(b, i, j);
  if (points) {
    a.pts = view<const T, 3>(*points, "points");
    check_dim(*a.pts, 0, a.B, "points");
    check_dim(*a.pts, 2, 3, "points");
    a.NZ = a.NY = 1;
    a.NX = a.pts->size[1];
  } else {
    a.NZ = grid_shape[0];
    a.NY = grid_shape[1];
    a.NX = grid_shape[2];
    if (a.NZ < 1 || a.NY < 1 || a.NX < 1)
      throw std::invalid_argument("grid: every dimension must be >= 1");
  }
  for (int i = 0; i < 3; ++i) {
    a.origin[i] = origin[i];
    a.step[i] = step[i];
  }
  a.geo.h_img1 = image_size[0] - 1.0;
  a.geo.w_img1 = image_size[1] - 1.0;
  if (!(a.geo.h_img1 > 0.0) || !(a.geo.w_img1 > 0.0) || !std::isfinite(a.geo.h_img1) ||
      !std::isfinite(a.geo.w_img1))
    throw std::invalid_argument("image_size: both sizes must be finite and > 1");
  a.geo.z_first = depth_range[0];
  a.geo.z_span = depth_range[1] - depth_range[0];
  if (!(a.geo.z_span != 0.0) || !std::isfinite(a.geo.z_span) || !std::isfinite(a.geo.z_first))
    throw std::invalid_argument("depth_range: z_first and z_last must be finite and differ");
  a.geo.sx = 2.0 / a.geo.w_img1;
  a.geo.sy = 2.0 / a.geo.h_img1;
  a.geo.sz = 2.0 / a.geo.z_span;
  return a;
}

// Offset of item (b, iz, iy, ix) in an array shaped like the output.
template <typename V>
inline int64_t item_offset(const V& v, int64_t b, int64_t iz, int64_t iy, int64_t ix) {
  return b * v.stride[0] + iz * v.stride[2] + iy * v.stride[3] + ix * v.stride[4];
}

// The gradients the backward writes, and the upstream gradient it reads.
template <typename T>
struct Grads {
  View<const T, 5> g;               // upstream gradient, shaped like out (any strides)
  std::optional<View<T, 5>> gfeat;  // like features (dense)
  std::optional<View<T, 5>> gden;   // like density (dense)
};

// ----------------------------------------------------------------------------- separable path

// separable_cpu.cpp: grid items whose projection is separable (each frustum axis
// depends on ix and at most one other grid axis) with channel-strided features,
// rows of unit stride (the default NCDHW layout). Chosen per call, before the
// other paths; the *_applies tests depend on the geometry and layouts only.
template <typename T>
bool separable_forward_applies(const Args<T>& a, const View<T, 5>& out);
template <typename T>
bool separable_backward_applies(const Args<T>& a, const Grads<T>& gr);
template <typename T>
void forward_separable(const Args<T>& a, const View<T, 5>& out, int num_threads);
template <typename T>
void backward_separable(const Args<T>& a, const Grads<T>& gr, int num_threads);

// ----------------------------------------------------------------------------- boxes

// A box of frustum cells of one batch item, [lo, hi] per axis (d, h, w), held
// channels-last in a buffer: cell (d, h, w) at
//   ((d - lo_d) nh + (h - lo_h)) nw + (w - lo_w),  C values each.
// Both passes use one for channel-strided (NCDHW) arrays, so that their inner
// loops are vector loops over C: the forward copies the tile's box of the
// features in, the backward also accumulates its feature gradient in one and adds
// it out.
struct Box {
  int64_t lo[3] = {INT64_MAX, INT64_MAX, INT64_MAX}, hi[3] = {-1, -1, -1};

  void clear() {
    for (int j = 0; j < 3; ++j) lo[j] = INT64_MAX, hi[j] = -1;
  }
  // Extend by the corners in `mask` of the stencil at (d0, h0, w0).
  void extend(int64_t d0, int64_t h0, int64_t w0, unsigned mask) {
    if (mask == 0) return;
    const int64_t i0[3] = {d0, h0, w0};
    const unsigned lo_bits[3] = {0x0Fu, 0x33u, 0x55u};  // corners at offset 0 along the axis
    for (int j = 0; j < 3; ++j) {
      const int64_t a = mask & lo_bits[j] ? i0[j] : i0[j] + 1;
      const int64_t b = mask & ~lo_bits[j] & 0xFFu ? i0[j] + 1 : i0[j];
      lo[j] = std::min(lo[j], a);
      hi[j] = std::max(hi[j], b);
    }
  }
  bool empty() const { return hi[0] < lo[0]; }
  int64_t nd() const { return hi[0] - lo[0] + 1; }
  int64_t nh() const { return hi[1] - lo[1] + 1; }
  int64_t nw() const { return hi[2] - lo[2] + 1; }
  int64_t cells() const { return empty() ? 0 : nd() * nh() * nw(); }
  // Corner offsets and the offset of corner 0 of the stencil at (d0, h0, w0) (it may
  // lie outside the box: the offsets are plain integers), in a buffer of C channels.
  CornerOffsets offsets(int64_t C) const { return CornerOffsets(nh() * nw() * C, nw() * C, C); }
  int64_t base(int64_t d0, int64_t h0, int64_t w0, int64_t C) const {
    return (((d0 - lo[0]) * nh() + (h0 - lo[1])) * nw() + (w0 - lo[2])) * C;
  }
  // base[i] = the offset in the box of item i, whose corner 0 is at dhw[3i .. 3i + 2].
  template <typename I>
  void rebase(const I* dhw, int64_t n, int64_t C, int64_t* out) const {
    for (int64_t i = 0; i < n; ++i) out[i] = base(dhw[3 * i], dhw[3 * i + 1], dhw[3 * i + 2], C);
  }
  // Whether copying the box pays for a tile of `items` items: not larger than
  // kBoxMaxCells cells, nor than 4 cells per item (else the tile is sparse).
  bool worth_copying(int64_t items) const {
    return cells() <= std::min(kBoxMaxCells, 4 * items);
  }
};

// buf = the box of batch item b of X, channels-last (X channel-strided, any strides:
// plane rows transposed in 8 x 8 blocks where the w axis has unit stride).
template <typename T>
void load_box(const View<const T, 5>& X, int64_t b, const Box& box, T* buf) {
  const int64_t C = X.size[1], nd = box.nd(), nh = box.nh(), nw = box.nw();
  for (int64_t d = 0; d < nd; ++d)
    for (int64_t h = 0; h < nh; ++h) {
      T* dst = buf + ((d * nh + h) * nw) * C;
      const T* src = X.ptr(b, 0, box.lo[0] + d, box.lo[1] + h, box.lo[2]);
      if (X.stride[4] == 1 || nw == 1) {
        transpose(src, X.stride[1], dst, C, C, nw);
      } else {
        for (int64_t c = 0; c < C; ++c)
          for (int64_t w = 0; w < nw; ++w) dst[w * C + c] = src[c * X.stride[1] + w * X.stride[4]];
      }
    }
}

// The box of batch item b of a dense NCDHW gradient G += buf (channels-last).
template <typename T>
void add_box(const T* buf, const Box& box, const View<T, 5>& G, int64_t b) {
  const int64_t C = G.size[1], nd = box.nd(), nh = box.nh(), nw = box.nw();
  for (int64_t d = 0; d < nd; ++d)
    for (int64_t h = 0; h < nh; ++h)
      transpose_add(buf + ((d * nh + h) * nw) * C, C,
                    G.ptr(b, 0, box.lo[0] + d, box.lo[1] + h, box.lo[2]), G.stride[1], nw, C);
}

// ----------------------------------------------------------------------------- test hooks

// frustum_sampling_fail_task: task k of every later forward and backward call
// throws std::bad_alloc, as a failed buffer allocation would; -1: off.
inline std::atomic<int64_t> g_fail_task{-1};

inline void maybe_fail(int64_t task) {
  if (task == g_fail_task.load(std::memory_order_relaxed)) throw std::bad_alloc();
}

// The kernels' code paths (layout and sparsity cases), counted as they run (per
// call or per tile: a relaxed atomic add each), so that a test can show that it
// reaches every one (frustum_sampling_path_counts).
enum Path : int {
  kFwdSeparable,             // separable geometry, channel-strided features (separable_cpu.cpp)
  kFwdChannelsLastRows,      // channels-last features and output: staged rows, streamed out
  kFwdChannelsLastDirect,    // channels-last features, unit channel stride output
  kFwdChannelsLastToStrided, // channels-last features, channel-strided output (staged)
  kFwdBox,                   // channel-strided features, tile: box copied channels-last
  kFwdSparseTile,            // channel-strided features, sparse tile: plane by plane
  kFwdOneChannel,            // C = 1: plane by plane
  kFwdEmptyTile,             // tile without a visible item
  kBwdSeparable,             // separable geometry, channel-strided features and dF
  kBwdSeparableGLines,       // ... G with unit x stride: lines along ix, transposed
  kBwdSeparableGFill,        // ... G broadcast over (z, y, x): one value per channel
  kBwdSeparableGStrided,     // ... G with other strides: element by element
  kBwdGatherRows,            // G with unit channel stride (or C = 1): one row per item
  kBwdGatherFill,            // G with channel stride 0: one value per item
  kBwdGatherTranspose,       // G channel-strided, unit x stride: 8 x 8 transposes
  kBwdGatherStrided,         // G with other strides: element by element
  kBwdVectorGradDot,         // dF and the density gradient: vector loops over C
  kBwdVectorGrad,            // dF alone: vector loops over C
  kBwdVectorDot,             // the density gradient alone: vector loops over C
  kBwdBox,                   // ... through a channels-last box of channel-strided F / dF
  kBwdChannelGradDot,        // sparse tile, channel-strided: dF + density gradient, by channel
  kBwdChannelGrad,           // sparse tile, channel-strided: dF alone
  kBwdChannelDot,            // sparse tile, channel-strided: density gradient alone
  kNumPaths
};

inline constexpr const char* kPathNames[] = {
    "forward_separable", "forward_channels_last_rows", "forward_channels_last_direct",
    "forward_channels_last_to_strided", "forward_box", "forward_sparse_tile", "forward_one_channel",
    "forward_empty_tile",
    "backward_separable", "backward_separable_g_lines", "backward_separable_g_fill",
    "backward_separable_g_strided", "backward_gather_rows", "backward_gather_fill", "backward_gather_transpose",
    "backward_gather_strided", "backward_vector_grad_dot", "backward_vector_grad",
    "backward_vector_dot", "backward_box",
    "backward_channel_grad_dot", "backward_channel_grad", "backward_channel_dot"};
static_assert(sizeof(kPathNames) / sizeof(kPathNames[0]) == kNumPaths, "one name per Path");

inline std::atomic<int64_t> g_path_count[kNumPaths] = {};

inline void count_path(Path p) { g_path_count[p].fetch_add(1, std::memory_order_relaxed); }

}  // namespace frustum_sampling
}  // namespace mononerd
