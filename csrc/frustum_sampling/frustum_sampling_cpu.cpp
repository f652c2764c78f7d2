// CPU kernels of the fused frustum sampling ops; the math, the layouts and the
// work split are documented in frustum_sampling.h.
//
// Both passes first turn a tile of items into flat lists (corner bases, weights,
// density sample, output slot), then run tight loops over the lists.
#include "frustum_sampling/frustum_sampling.h"

#include <omp.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#if defined(__AVX__)
#include <immintrin.h>
#endif
#if defined(__linux__)
#include <sys/mman.h>
#endif

#include <algorithm>
#include <array>
#include <atomic>
#include <climits>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <new>
#include <optional>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

#include "common/array.h"
#include "common/parallel.h"
#include "common/prefetch.h"
#include "common/vmath.h"

namespace mononerd {
namespace frustum_sampling {
namespace {

constexpr int64_t kTileItems = 2048;       // items per list (a few hundred KB: stays in L2)
constexpr int64_t kTileX = 16;             // forward grid tile, voxels along x, y, z
constexpr int64_t kTileY = 16;
constexpr int64_t kTileZ = 8;
constexpr int64_t kBoxMaxCells = 1 << 15;  // forward, NC input: largest box copied (cells)
constexpr int64_t kPointChunk = 1024;      // forward: points per task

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

// dst[j * dld + i] = src[i * sld + j] for i < rows, j < cols (unit strides along
// the rows of both); 8 x 8 AVX blocks for float.
#if defined(__AVX__)
inline void transpose8x8(const float* s, int64_t sld, float* d, int64_t dld) {
  const __m256 r0 = _mm256_loadu_ps(s), r1 = _mm256_loadu_ps(s + sld);
  const __m256 r2 = _mm256_loadu_ps(s + 2 * sld), r3 = _mm256_loadu_ps(s + 3 * sld);
  const __m256 r4 = _mm256_loadu_ps(s + 4 * sld), r5 = _mm256_loadu_ps(s + 5 * sld);
  const __m256 r6 = _mm256_loadu_ps(s + 6 * sld), r7 = _mm256_loadu_ps(s + 7 * sld);
  const __m256 t0 = _mm256_unpacklo_ps(r0, r1), t1 = _mm256_unpackhi_ps(r0, r1);
  const __m256 t2 = _mm256_unpacklo_ps(r2, r3), t3 = _mm256_unpackhi_ps(r2, r3);
  const __m256 t4 = _mm256_unpacklo_ps(r4, r5), t5 = _mm256_unpackhi_ps(r4, r5);
  const __m256 t6 = _mm256_unpacklo_ps(r6, r7), t7 = _mm256_unpackhi_ps(r6, r7);
  const __m256 u0 = _mm256_shuffle_ps(t0, t2, 0x44), u1 = _mm256_shuffle_ps(t0, t2, 0xEE);
  const __m256 u2 = _mm256_shuffle_ps(t1, t3, 0x44), u3 = _mm256_shuffle_ps(t1, t3, 0xEE);
  const __m256 u4 = _mm256_shuffle_ps(t4, t6, 0x44), u5 = _mm256_shuffle_ps(t4, t6, 0xEE);
  const __m256 u6 = _mm256_shuffle_ps(t5, t7, 0x44), u7 = _mm256_shuffle_ps(t5, t7, 0xEE);
  _mm256_storeu_ps(d, _mm256_permute2f128_ps(u0, u4, 0x20));
  _mm256_storeu_ps(d + dld, _mm256_permute2f128_ps(u1, u5, 0x20));
  _mm256_storeu_ps(d + 2 * dld, _mm256_permute2f128_ps(u2, u6, 0x20));
  _mm256_storeu_ps(d + 3 * dld, _mm256_permute2f128_ps(u3, u7, 0x20));
  _mm256_storeu_ps(d + 4 * dld, _mm256_permute2f128_ps(u0, u4, 0x31));
  _mm256_storeu_ps(d + 5 * dld, _mm256_permute2f128_ps(u1, u5, 0x31));
  _mm256_storeu_ps(d + 6 * dld, _mm256_permute2f128_ps(u2, u6, 0x31));
  _mm256_storeu_ps(d + 7 * dld, _mm256_permute2f128_ps(u3, u7, 0x31));
}
#endif

template <typename T>
void transpose(const T* src, int64_t sld, T* dst, int64_t dld, int64_t rows, int64_t cols) {
  int64_t i0 = 0;
#if defined(__AVX__)
  if (std::is_same<T, float>::value) {
    const float* s = reinterpret_cast<const float*>(src);
    float* d = reinterpret_cast<float*>(dst);
    for (; i0 + 8 <= rows; i0 += 8) {
      int64_t j0 = 0;
      for (; j0 + 8 <= cols; j0 += 8) transpose8x8(s + i0 * sld + j0, sld, d + j0 * dld + i0, dld);
      for (int64_t j = j0; j < cols; ++j)
        for (int64_t i = i0; i < i0 + 8; ++i) d[j * dld + i] = s[i * sld + j];
    }
  }
#endif
  for (int64_t j = 0; j < cols; ++j)
    for (int64_t i = i0; i < rows; ++i) dst[j * dld + i] = src[i * sld + j];
}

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

  int64_t rows() const { return B * NZ * NY; }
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

// Test hook (frustum_sampling_fail_task): task k of every later forward and
// backward call throws std::bad_alloc, as a failed buffer allocation would; -1: off.
std::atomic<int64_t> g_fail_task{-1};

inline void maybe_fail(int64_t task) {
  if (task == g_fail_task.load(std::memory_order_relaxed)) throw std::bad_alloc();
}

template <typename T>
Args<T> make_args(const py::array& features, const std::optional<py::array>& density,
                  const py::array& mats, const std::optional<py::array>& points,
                  const std::array<int64_t, 3>& grid_shape, const std::array<double, 3>& origin,
                  const std::array<double, 3>& step, const std::array<double, 2>& image_size,
                  const std::array<double, 2>& depth_range) {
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

template <typename V>
void check_shape(const V& v, std::initializer_list<int64_t> shape, const char* name) {
  int d = 0;
  for (int64_t s : shape) check_dim(v, d++, s, name);
}

// Offset of item (b, iz, iy, ix) in an array shaped like the output.
template <typename V>
inline int64_t item_offset(const V& v, int64_t b, int64_t iz, int64_t iy, int64_t ix) {
  return b * v.stride[0] + iz * v.stride[2] + iy * v.stride[3] + ix * v.stride[4];
}

// ----------------------------------------------------------------------------- forward

// One tile of items, split by how many of their corners are inside the frustum.
template <typename T>
struct FwdTile {
  int64_t cap = 0, nfull = 0, npart = 0, nzero = 0;
  std::vector<int64_t> fb_full, out_full, fb_part, out_part, out_zero;
  std::vector<int32_t> dhw_full, dhw_part;                   // (d0, h0, w0) per item
  std::vector<T> w_full, w_part, gate_full, gate_part, tmp;  // weights: SoA, [8][cap]
  std::vector<unsigned char> mask_part;
  int64_t lo[3] = {0, 0, 0}, hi[3] = {-1, -1, -1};  // bounding box of the corners used
  // Items in tile order ("slots"): runs of consecutive outputs (one per grid row).
  int64_t nslot = 0, nrun = 0;
  std::vector<int32_t> slot_full, slot_part, slot_zero;
  std::vector<int64_t> run_out, run_slot, run_len;

  explicit FwdTile(int64_t n) : cap(n) {
    const size_t c = static_cast<size_t>(n);
    fb_full.resize(c), out_full.resize(c), fb_part.resize(c), out_part.resize(c);
    out_zero.resize(c), w_full.resize(8 * c), w_part.resize(8 * c), gate_full.resize(c);
    gate_part.resize(c), tmp.resize(c), mask_part.resize(c);
    dhw_full.resize(3 * c), dhw_part.resize(3 * c);
    slot_full.resize(c), slot_part.resize(c), slot_zero.resize(c);
    run_out.resize(c), run_slot.resize(c), run_len.resize(c);
  }
  bool track_box = false;  // NC features: the box path needs the corners' bounding box

  // Turn the density samples into gates (once per tile, vectorised).
  void finish(bool gated) {
    if (!gated) return;
    tanh_list(gate_full.data(), nfull);
    tanh_list(gate_part.data(), npart);
  }
  void clear() {
    nfull = npart = nzero = nslot = nrun = 0;
    for (int j = 0; j < 3; ++j) lo[j] = INT64_MAX, hi[j] = -1;
  }
  // Start a run of items whose outputs follow each other (stride out.stride[4]).
  void begin_run(int64_t out_off) {
    run_out[static_cast<size_t>(nrun)] = out_off;
    run_slot[static_cast<size_t>(nrun)] = nslot;
    run_len[static_cast<size_t>(nrun)] = 0;
    ++nrun;
  }
  void extend_box(const Corners& s) {
    const int64_t i0[3] = {s.d0, s.h0, s.w0};
    const unsigned lo_bits[3] = {0x0Fu, 0x33u, 0x55u};  // corners at offset 0 along the axis
    for (int j = 0; j < 3; ++j) {
      const int64_t a = s.mask & lo_bits[j] ? i0[j] : i0[j] + 1;
      const int64_t b = s.mask & ~lo_bits[j] & 0xFFu ? i0[j] + 1 : i0[j];
      lo[j] = std::min(lo[j], a);
      hi[j] = std::max(hi[j], b);
    }
  }

  // Item with corners s (valid or not) whose output sits at out_off.
  void add(const Args<T>& a, int64_t b, bool valid, const Corners& s, int64_t out_off) {
    const int32_t slot = static_cast<int32_t>(nslot++);
    ++run_len[static_cast<size_t>(nrun - 1)];
    if (!valid || s.mask == 0) {
      slot_zero[static_cast<size_t>(nzero)] = slot;
      out_zero[static_cast<size_t>(nzero++)] = out_off;
      return;
    }
    T w[8];
    corner_weights(s, w);
    const T g = a.density_sample(b, s, w);  // tanh taken in finish()
    if (track_box) extend_box(s);
    const bool full = s.mask == 0xFFu;
    const int64_t i = full ? nfull++ : npart++;
    const size_t u = static_cast<size_t>(i);
    (full ? fb_full : fb_part)[u] = a.feat_base(b, s);
    (full ? out_full : out_part)[u] = out_off;
    (full ? slot_full : slot_part)[u] = slot;
    (full ? gate_full : gate_part)[u] = g;
    int32_t* dhw = (full ? dhw_full : dhw_part).data() + 3 * u;
    dhw[0] = static_cast<int32_t>(s.d0);
    dhw[1] = static_cast<int32_t>(s.h0);
    dhw[2] = static_cast<int32_t>(s.w0);
    T* wl = (full ? w_full : w_part).data();
    for (int k = 0; k < 8; ++k) wl[static_cast<size_t>(k * cap + i)] = w[k];
    if (!full) mask_part[u] = static_cast<unsigned char>(s.mask);
  }
};

// Vector over C: every item reads C contiguous values per corner from `F` (the
// features, or a channels-last copy of the tile's box) at bases fb_full / fb_part,
// and writes C contiguous values: to the output itself (channels-last output), or
// to the staging rows sbuf [slot][C] (kStaged; written out by write_runs_t).
template <typename T, bool kStaged>
void forward_tile_cl(int64_t C, const T* F, const FwdTile<T>& t, const CornerOffsets& co,
                     T* dst, bool gated) {
  const int64_t cap = t.cap;
  for (int64_t i = 0; i < t.nfull; ++i) {
    const T* p = F + t.fb_full[static_cast<size_t>(i)];
    T w[8];
    for (int k = 0; k < 8; ++k) w[k] = t.w_full[static_cast<size_t>(k * cap + i)];
    const T g = gated ? t.gate_full[static_cast<size_t>(i)] : T(1);
    const T *p0 = p + co.o[0], *p1 = p + co.o[1], *p2 = p + co.o[2], *p3 = p + co.o[3];
    const T *p4 = p + co.o[4], *p5 = p + co.o[5], *p6 = p + co.o[6], *p7 = p + co.o[7];
    T* o = dst + (kStaged ? t.slot_full[static_cast<size_t>(i)] * C
                          : t.out_full[static_cast<size_t>(i)]);
#pragma omp simd
    for (int64_t c = 0; c < C; ++c) {
      const T s = w[0] * p0[c] + w[1] * p1[c] + w[2] * p2[c] + w[3] * p3[c] + w[4] * p4[c] +
                  w[5] * p5[c] + w[6] * p6[c] + w[7] * p7[c];
      o[c] = s * g;
    }
  }
  for (int64_t i = 0; i < t.npart; ++i) {
    const int64_t fb = t.fb_part[static_cast<size_t>(i)];  // corner 0 may be outside
    const unsigned m = t.mask_part[static_cast<size_t>(i)];
    const T g = gated ? t.gate_part[static_cast<size_t>(i)] : T(1);
    T* o = dst + (kStaged ? t.slot_part[static_cast<size_t>(i)] * C
                          : t.out_part[static_cast<size_t>(i)]);
    std::fill(o, o + C, T(0));
    for (int k = 0; k < 8; ++k) {
      if (!(m >> k & 1u)) continue;
      const T wk = t.w_part[static_cast<size_t>(k * cap + i)];
      const T* pk = F + (fb + co.o[k]);
#pragma omp simd
      for (int64_t c = 0; c < C; ++c) o[c] += wk * pk[c];
    }
    if (gated) {
#pragma omp simd
      for (int64_t c = 0; c < C; ++c) o[c] *= g;
    }
  }
  for (int64_t i = 0; i < t.nzero; ++i) {
    T* o = dst + (kStaged ? t.slot_zero[static_cast<size_t>(i)] * C
                          : t.out_zero[static_cast<size_t>(i)]);
    std::fill(o, o + C, T(0));
  }
}

// Copy n values to dst with non-temporal stores where possible (outputs that this
// op writes once and does not read back: no read-for-ownership of their lines).
template <typename T>
inline void stream_copy(const T* src, T* dst, int64_t n) {
#if defined(__AVX__)
  if (std::is_same<T, float>::value) {
    const float* s = reinterpret_cast<const float*>(src);
    float* d = reinterpret_cast<float*>(dst);
    int64_t i = 0;
    for (; i < n && (reinterpret_cast<uintptr_t>(d + i) & 31u) != 0; ++i) d[i] = s[i];
    for (; i + 8 <= n; i += 8) _mm256_stream_ps(d + i, _mm256_loadu_ps(s + i));
    for (; i < n; ++i) d[i] = s[i];
    return;
  }
#endif
  std::copy(src, src + n, dst);
}

// Write staged rows sbuf [slot][C] to a channels-last output (runs are contiguous).
template <typename T>
void write_runs_cl(int64_t C, const FwdTile<T>& t, const T* sbuf, T* out) {
  for (int64_t r = 0; r < t.nrun; ++r) {
    const size_t u = static_cast<size_t>(r);
    stream_copy(sbuf + t.run_slot[u] * C, out + t.run_out[u], t.run_len[u] * C);
  }
}

// Write staged rows sbuf [slot][C] to a channel-strided output, run by run.
template <typename T>
void write_runs_t(int64_t C, const FwdTile<T>& t, const T* sbuf, T* out, int64_t osc,
                  int64_t osx) {
  for (int64_t r = 0; r < t.nrun; ++r) {
    const size_t u = static_cast<size_t>(r);
    const T* sp = sbuf + t.run_slot[u] * C;
    T* dp = out + t.run_out[u];
    const int64_t n = t.run_len[u];
#if defined(__AVX__)
    // A run of 16 floats per channel that starts a cache line: stage 8 channels x 16
    // in L1, then write whole lines with non-temporal stores (no read-for-ownership).
    if (std::is_same<T, float>::value && osx == 1 && n == 16 && C % 8 == 0 &&
        (reinterpret_cast<uintptr_t>(dp) & 63u) == 0 && (osc * sizeof(T)) % 64 == 0) {
      alignas(64) float blk[8 * 16];
      const float* s = reinterpret_cast<const float*>(sp);
      float* d = reinterpret_cast<float*>(dp);
      for (int64_t c0 = 0; c0 < C; c0 += 8) {
        transpose8x8(s + c0, C, blk, 16);
        transpose8x8(s + 8 * C + c0, C, blk + 8, 16);
        for (int k = 0; k < 8; ++k) {
          float* line = d + (c0 + k) * osc;
          _mm256_stream_ps(line, _mm256_load_ps(blk + 16 * k));
          _mm256_stream_ps(line + 8, _mm256_load_ps(blk + 16 * k + 8));
        }
      }
      continue;
    }
#endif
    if (osx == 1) {
      transpose(sp, C, dp, osc, n, C);
    } else {
      for (int64_t j = 0; j < n; ++j)
        for (int64_t c = 0; c < C; ++c) dp[c * osc + j * osx] = sp[j * C + c];
    }
  }
}

// Write a tile staged channel-major in obuf [C][cap] (by slot), run by run.
template <typename T>
void write_runs(int64_t C, const FwdTile<T>& t, const T* obuf, T* out, int64_t osc,
                int64_t osx) {
  for (int64_t c = 0; c < C; ++c) {
    const T* src = obuf + c * t.cap;
    T* oc = out + c * osc;
    for (int64_t r = 0; r < t.nrun; ++r) {
      const size_t u = static_cast<size_t>(r);
      const T* sp = src + t.run_slot[u];
      T* dp = oc + t.run_out[u];
      const int64_t n = t.run_len[u];
      for (int64_t j = 0; j < n; ++j) dp[j * osx] = sp[j];
    }
  }
}

// Any layout: one channel plane at a time, vectorised over the items (gathers).
template <typename T>
void forward_tile_planes(const Args<T>& a, FwdTile<T>& t, const CornerOffsets& co, T* obuf,
                         bool gated) {
  const int64_t C = a.C, cap = t.cap, nf = t.nfull;
  const int64_t o0 = co.o[0], o1 = co.o[1], o2 = co.o[2], o3 = co.o[3], o4 = co.o[4],
                o5 = co.o[5], o6 = co.o[6], o7 = co.o[7];
  const T* w0 = t.w_full.data();
  const T *w1 = w0 + cap, *w2 = w0 + 2 * cap, *w3 = w0 + 3 * cap, *w4 = w0 + 4 * cap;
  const T *w5 = w0 + 5 * cap, *w6 = w0 + 6 * cap, *w7 = w0 + 7 * cap;
  const int64_t* fb = t.fb_full.data();
  const T* gf = t.gate_full.data();
  T* tmp = t.tmp.data();
  for (int64_t c = 0; c < C; ++c) {
    const T* p = a.feat.data + c * a.feat.stride[1];
    T* oc = obuf + c * cap;
#pragma omp simd
    for (int64_t i = 0; i < nf; ++i) {
      const int64_t b = fb[i];
      tmp[i] = w0[i] * p[b + o0] + w1[i] * p[b + o1] + w2[i] * p[b + o2] + w3[i] * p[b + o3] +
               w4[i] * p[b + o4] + w5[i] * p[b + o5] + w6[i] * p[b + o6] + w7[i] * p[b + o7];
    }
    if (gated) {
#pragma omp simd
      for (int64_t i = 0; i < nf; ++i) tmp[i] *= gf[i];
    }
    for (int64_t i = 0; i < nf; ++i) oc[t.slot_full[static_cast<size_t>(i)]] = tmp[i];
    for (int64_t i = 0; i < t.npart; ++i) {
      const int64_t b = t.fb_part[static_cast<size_t>(i)];
      const unsigned m = t.mask_part[static_cast<size_t>(i)];
      T s = T(0);
      for (int k = 0; k < 8; ++k)
        if (m >> k & 1u) s += t.w_part[static_cast<size_t>(k * cap + i)] * p[b + co.o[k]];
      oc[t.slot_part[static_cast<size_t>(i)]] = gated ? s * t.gate_part[static_cast<size_t>(i)] : s;
    }
    for (int64_t i = 0; i < t.nzero; ++i) oc[t.slot_zero[static_cast<size_t>(i)]] = T(0);
  }
}

// Channel-strided features: copy the tile's bounding box of the frustum into a
// channels-last scratch (plane rows read contiguously, transposed in 8 x 8
// blocks), then gather as for channels-last input into the staging rows.
// False (nothing done) when the box is large compared to the tile (sparse).
template <typename T>
bool forward_tile_box(const Args<T>& a, FwdTile<T>& t, int64_t b, std::vector<T>& box,
                      T* sbuf, bool gated) {
  const int64_t C = a.C;
  const int64_t used = t.nfull + t.npart;
  if (used == 0) {
    forward_tile_cl<T, true>(C, a.feat.data, t, CornerOffsets(0, 0, 0), sbuf, gated);
    return true;
  }
  const int64_t nd = t.hi[0] - t.lo[0] + 1, nh = t.hi[1] - t.lo[1] + 1,
                nw = t.hi[2] - t.lo[2] + 1;
  const int64_t cells = nd * nh * nw;
  if (cells > kBoxMaxCells || cells > 4 * used) return false;
  box.resize(static_cast<size_t>(cells * C));
  const View<const T, 5>& F = a.feat;
  for (int64_t d = 0; d < nd; ++d)
    for (int64_t h = 0; h < nh; ++h) {
      T* dst = box.data() + ((d * nh + h) * nw) * C;
      const T* src = F.ptr(b, 0, t.lo[0] + d, t.lo[1] + h, t.lo[2]);
      if (F.stride[4] == 1 || nw == 1) {
        transpose(src, F.stride[1], dst, C, C, nw);
      } else {
        for (int64_t c = 0; c < C; ++c)
          for (int64_t w = 0; w < nw; ++w) dst[w * C + c] = src[c * F.stride[1] + w * F.stride[4]];
      }
    }
  const int64_t sbd = nh * nw * C, sbh = nw * C, sbw = C;
  auto rebase = [&](const std::vector<int32_t>& dhw, std::vector<int64_t>& fb, int64_t n) {
    for (int64_t i = 0; i < n; ++i) {
      const int32_t* q = dhw.data() + 3 * i;
      fb[static_cast<size_t>(i)] =
          (q[0] - t.lo[0]) * sbd + (q[1] - t.lo[1]) * sbh + (q[2] - t.lo[2]) * sbw;
    }
  };
  rebase(t.dhw_full, t.fb_full, t.nfull);
  rebase(t.dhw_part, t.fb_part, t.npart);
  forward_tile_cl<T, true>(C, box.data(), t, CornerOffsets(sbd, sbh, sbw), sbuf, gated);
  return true;
}

// Forward tasks: grid tiles of kTileX x kTileY x kTileZ voxels (all in one batch
// item), or chunks of kPointChunk points. A compact tile reads a compact box of
// the frustum (few planes, rows and columns for the default frame).
struct FwdTiling {
  int64_t tx = 1, ty = 1, tz = 1, nbx = 1, nby = 1, nbz = 1, tasks = 0, cap = 1;
};

template <typename T>
FwdTiling fwd_tiling(const Args<T>& a) {
  FwdTiling f;
  if (a.pts) {
    f.tx = kPointChunk;
    f.nbx = (a.NX + kPointChunk - 1) / kPointChunk;
    f.tasks = a.B * f.nbx;
    f.cap = std::min(kPointChunk, std::max<int64_t>(a.NX, 1));
    return f;
  }
  f.tx = std::min(kTileX, a.NX);
  f.ty = std::min(kTileY, a.NY);
  f.tz = std::min(kTileZ, a.NZ);
  f.nbx = (a.NX + f.tx - 1) / f.tx;
  f.nby = (a.NY + f.ty - 1) / f.ty;
  f.nbz = (a.NZ + f.tz - 1) / f.tz;
  f.tasks = a.B * f.nbz * f.nby * f.nbx;
  f.cap = f.tx * f.ty * f.tz;
  return f;
}

template <typename T>
void forward_impl(const Args<T>& a, const View<T, 5>& out, int num_threads) {
  const View<const T, 5>& F = a.feat;
  const CornerOffsets co(F.stride[2], F.stride[3], F.stride[4]);
  const bool unit_c = a.C > 1 && F.stride[1] == 1;
  const int64_t osc = out.stride[1];
  const bool gated = a.den.has_value();
  const FwdTiling f = fwd_tiling(a);
  auto run = [&](int64_t task, FwdTile<T>& t, RowBuffer& rb, std::vector<T>& box,
                 std::vector<T>& obuf) {
    t.clear();
    t.track_box = !unit_c && a.C > 1;
    Corners s;
    int64_t b = 0;
    if (a.pts) {
      b = task / f.nbx;
      const int64_t n0 = (task % f.nbx) * f.tx, n1 = std::min(a.NX, n0 + f.tx);
      t.begin_run(item_offset(out, b, 0, 0, n0));
      for (int64_t n = n0; n < n1; ++n) {
        const bool ok = a.point_corners(b, n, &s);
        t.add(a, b, ok, s, item_offset(out, b, 0, 0, n));
      }
    } else {
      int64_t r = task;
      const int64_t bx = r % f.nbx;
      r /= f.nbx;
      const int64_t by = r % f.nby;
      r /= f.nby;
      const int64_t bz = r % f.nbz;
      b = r / f.nbz;
      const int64_t ix0 = bx * f.tx, ix1 = std::min(a.NX, ix0 + f.tx);
      double c[4], e[4];
      for (int64_t iz = bz * f.tz; iz < std::min(a.NZ, (bz + 1) * f.tz); ++iz)
        for (int64_t iy = by * f.ty; iy < std::min(a.NY, (by + 1) * f.ty); ++iy) {
          a.row_lin(b, iz, iy, c, e);
          row_coords(c, e, ix0, static_cast<int>(ix1 - ix0), a.geo, rb.rc);
          t.begin_run(item_offset(out, b, iz, iy, ix0));
          for (int64_t ix = ix0; ix < ix1; ++ix) {
            const bool ok = row_corners(rb.rc, static_cast<int>(ix - ix0), a.geo, &s);
            t.add(a, b, ok, s, item_offset(out, b, iz, iy, ix));
          }
        }
    }
    t.finish(gated);
    if (unit_c && osc == 1 && out.stride[4] == a.C) {  // channels-last in and out
      forward_tile_cl<T, true>(a.C, F.data, t, co, obuf.data(), gated);
      write_runs_cl(a.C, t, obuf.data(), out.data);
    } else if (unit_c && osc == 1) {
      forward_tile_cl<T, false>(a.C, F.data, t, co, out.data, gated);
    } else if (unit_c) {
      forward_tile_cl<T, true>(a.C, F.data, t, co, obuf.data(), gated);
      write_runs_t(a.C, t, obuf.data(), out.data, osc, out.stride[4]);
    } else if (a.C > 1 && forward_tile_box(a, t, b, box, obuf.data(), gated)) {
      write_runs_t(a.C, t, obuf.data(), out.data, osc, out.stride[4]);
    } else {
      forward_tile_planes(a, t, co, obuf.data(), gated);
      write_runs(a.C, t, obuf.data(), out.data, osc, out.stride[4]);
    }
#if defined(__AVX__)
    _mm_sfence();  // order the non-temporal stores before the task ends
#endif
  };
  // Dynamic schedule: tiles differ a lot in how many points are visible. Each
  // output element is still written by exactly one task with fixed arithmetic.
  struct State {
    FwdTile<T> t;
    RowBuffer rb;
    std::vector<T> box, obuf;
  };
  parallel_for_dynamic(
      f.tasks, num_threads,
      [&] { return State{FwdTile<T>(f.cap), RowBuffer(f.tx), {}, std::vector<T>(static_cast<size_t>(f.cap * a.C))}; },
      [&](int64_t k, State& st) {
        maybe_fail(k);
        run(k, st.t, st.rb, st.box, st.obuf);
      });
}

// ----------------------------------------------------------------------------- backward

// Dense NCDHW or dense NDHWC (what the Python side allocates for gradients).
template <typename V>
bool dense_nc(const V& v) {
  const int64_t W = v.size[4], H = v.size[3], D = v.size[2], C = v.size[1];
  return (W == 1 || v.stride[4] == 1) && (H == 1 || v.stride[3] == W) &&
         (D == 1 || v.stride[2] == H * W) && (C == 1 || v.stride[1] == D * H * W) &&
         (v.size[0] == 1 || v.stride[0] == C * D * H * W);
}
template <typename V>
bool dense_cl(const V& v) {
  const int64_t W = v.size[4], H = v.size[3], D = v.size[2], C = v.size[1];
  return (C == 1 || v.stride[1] == 1) && (W == 1 || v.stride[4] == C) &&
         (H == 1 || v.stride[3] == W * C) && (D == 1 || v.stride[2] == H * W * C) &&
         (v.size[0] == 1 || v.stride[0] == D * H * W * C);
}

// Zero planes [lo, hi) of batch item b of a dense gradient.
template <typename T>
void zero_planes(const View<T, 5>& v, int64_t b, int64_t lo, int64_t hi) {
  if (hi <= lo) return;
  const int64_t C = v.size[1], H = v.size[3], W = v.size[4];
  const size_t plane = static_cast<size_t>(H * W);
  if (C == 1 || !dense_cl(v)) {  // dense NC: one run per channel
    for (int64_t c = 0; c < C; ++c)
      std::memset(v.ptr(b, c, lo, 0, 0), 0, sizeof(T) * plane * static_cast<size_t>(hi - lo));
  } else {  // dense NDHWC: one run
    std::memset(v.ptr(b, 0, lo, 0, 0), 0, sizeof(T) * plane * static_cast<size_t>((hi - lo) * C));
  }
}

template <typename T>
struct Grads {
  View<const T, 5> g;               // upstream gradient, shaped like out (any strides)
  std::optional<View<T, 5>> gfeat;  // like features (dense)
  std::optional<View<T, 5>> gden;   // like density (dense)
};

// The ix interval of a grid row whose items can have a corner in planes [lo, hi):
// the camera depth is affine along a row, so is the D index; a margin of a
// voxel and a relative 1e-6 covers the rounding of the per-item arithmetic.
template <typename T>
void row_range(const Args<T>& a, const double* c, const double* e, int64_t lo, int64_t hi,
               int64_t* ib, int64_t* ie) {
  *ib = 0;
  *ie = a.NX;
  if (lo == 0 && hi == a.geo.D) return;
  const double scale = static_cast<double>(a.geo.D - 1) / a.geo.z_span;
  const double A = (c[3] - a.geo.z_first) * scale;
  const double S = e[3] * scale;
  if (!std::isfinite(A) || !std::isfinite(S)) return;
  const double n = static_cast<double>(a.NX);
  const double eps = 1e-6 * (1.0 + std::fabs(A) + std::fabs(S) * n);
  const double lo_f = static_cast<double>(lo) - 1.0 - eps, hi_f = static_cast<double>(hi) + eps;
  if (std::fabs(S) * n <= eps) {  // (nearly) constant depth along the row
    const double slack = std::fabs(S) * n;
    if (!(A >= lo_f - slack && A <= hi_f + slack)) *ie = 0;
    return;
  }
  double t1 = (lo_f - A) / S, t2 = (hi_f - A) / S;
  if (t1 > t2) std::swap(t1, t2);
  t1 = std::min(std::max(t1, -2.0), n + 2.0);
  t2 = std::min(std::max(t2, -2.0), n + 2.0);
  *ib = std::max<int64_t>(0, static_cast<int64_t>(std::floor(t1)) - 1);
  *ie = std::min<int64_t>(a.NX, static_cast<int64_t>(std::ceil(t2)) + 2);
  if (*ie < *ib) *ie = *ib;
}


// The items of one slab that have a corner in it, in the global item order.
template <typename T>
struct BwdTile {
  int64_t cap = 0, n = 0;
  std::vector<int64_t> fb, gfb, gdb, goff;     // bases: features, dF, dden; offset in G
  std::vector<int64_t> cell;                   // corner 0's (d0, h0, w0) as one key
  std::vector<T> w, gate, dgate, dot;          // weights [cap][8]; tanh, sech^2; sum_c G_c s_c
  std::vector<T> dv;                           // [cap][8]: sum_c G_c F_c[corner k]
  std::vector<unsigned char> mask, slab_mask;  // in-bounds corners; those also in the slab
  std::vector<T> gbuf;                         // [cap][C]: G of the items, channels-last
  int64_t nrun = 0;                            // runs of items along G's x axis
  std::vector<int64_t> run_start, run_len;
  int64_t ngroup = 0;                          // groups of items with the same corners
  std::vector<int64_t> group_start;            // [ngroup + 1]

  BwdTile(int64_t c, int64_t channels) : cap(c) {
    const size_t s = static_cast<size_t>(c);
    fb.resize(s), gfb.resize(s), gdb.resize(s), goff.resize(s), cell.resize(s);
    w.resize(8 * s), gate.resize(s), dgate.resize(s), dot.resize(s), dv.resize(8 * s);
    mask.resize(s), slab_mask.resize(s);
    gbuf.resize(s * static_cast<size_t>(channels));
    run_start.resize(s), run_len.resize(s), group_start.resize(s + 1);
  }

  // Split the items into groups of consecutive items with the same corner cells
  // (and the same corners in the slab): far from the camera, a few voxels in a row
  // share them. A tile holds one batch item, so the cell identifies the corners.
  void find_groups() {
    ngroup = 0;
    for (int64_t i = 0; i < n; ++i)
      if (i == 0 || cell[static_cast<size_t>(i)] != cell[static_cast<size_t>(i - 1)] ||
          slab_mask[static_cast<size_t>(i)] != slab_mask[static_cast<size_t>(i - 1)])
        group_start[static_cast<size_t>(ngroup++)] = i;
    group_start[static_cast<size_t>(ngroup)] = n;
  }

  // Split the items into runs whose G offsets follow each other by `step` (G's
  // stride along x): one grid-row segment (or a stretch of points) each.
  void find_runs(int64_t step) {
    nrun = 0;
    for (int64_t i = 0; i < n;) {
      int64_t j = i + 1;
      while (j < n && goff[static_cast<size_t>(j)] == goff[static_cast<size_t>(j - 1)] + step)
        ++j;
      run_start[static_cast<size_t>(nrun)] = i;
      run_len[static_cast<size_t>(nrun++)] = j - i;
      i = j;
    }
  }
};

// Per-thread buffers of the backward.
template <typename T>
struct BwdWork {
  BwdTile<T> tile;
  RowBuffer rows;
  std::vector<T> gv;  // [C]
  BwdWork(int64_t cap, int64_t nx, int64_t C) : tile(cap, C), rows(nx), gv(static_cast<size_t>(C)) {}
};

template <typename T>
struct Backward {
  typedef T V8 __attribute__((vector_size(8 * sizeof(T))));  // one value per corner

  const Args<T>& a;
  const Grads<T>& gr;
  CornerOffsets cof, cog, cod;
  // How the feature gradient is scattered (both read G from gbuf [n][C], gathered
  // once per tile). Unit channel stride (or C = 1): item by item, a vector loop over
  // C per corner (vector_pass). Channel-strided (dense NCDHW), or no feature
  // gradient: channel by channel over the tile (channel_pass), so that no
  // temporary beyond the tile's lists is needed.
  bool vector_c = false;

  Backward(const Args<T>& args, const Grads<T>& grads)
      : a(args),
        gr(grads),
        cof(args.feat.stride[2], args.feat.stride[3], args.feat.stride[4]),
        cog(grads.gfeat ? grads.gfeat->stride[2] : 0, grads.gfeat ? grads.gfeat->stride[3] : 0,
            grads.gfeat ? grads.gfeat->stride[4] : 0),
        cod(grads.gden ? grads.gden->stride[2] : 0, grads.gden ? grads.gden->stride[3] : 0,
            grads.gden ? grads.gden->stride[4] : 0),
        vector_c(grads.gfeat && (args.C == 1 || grads.gfeat->stride[1] == 1)) {}

  // Append an item if it has a corner in [lo, hi).
  inline void add(BwdTile<T>& t, int64_t b, const Corners& s, int64_t goff, int64_t lo,
                  int64_t hi) const {
    const unsigned sm = s.mask & corner_mask(axis_bits(s.d0, lo, hi), 3u, 3u);
    if (sm == 0) return;
    const size_t i = static_cast<size_t>(t.n++);
    T w[8];
    corner_weights(s, w);
    std::copy(w, w + 8, t.w.data() + 8 * i);
    t.gate[i] = a.density_sample(b, s, w);  // tanh taken in flush()
    t.mask[i] = static_cast<unsigned char>(s.mask);
    t.slab_mask[i] = static_cast<unsigned char>(sm);
    t.fb[i] = a.feat_base(b, s);
    // make_corners clamps the indices to [-2, size + 1]: the key is unique per cell.
    t.cell[i] = ((s.d0 + 2) * (a.geo.H + 4) + (s.h0 + 2)) * (a.geo.W + 4) + (s.w0 + 2);
    if (gr.gfeat) {
      const View<T, 5>& G = *gr.gfeat;
      t.gfb[i] = b * G.stride[0] + s.d0 * G.stride[2] + s.h0 * G.stride[3] + s.w0 * G.stride[4];
    }
    if (gr.gden) {
      const View<T, 5>& G = *gr.gden;
      t.gdb[i] = b * G.stride[0] + s.d0 * G.stride[2] + s.h0 * G.stride[3] + s.w0 * G.stride[4];
    }
    t.goff[i] = goff;
  }

  // G of the tile's items into gbuf [n][C]: a row copy per item with unit channel
  // stride, a fill with channel stride 0 (G broadcast over the channels, e.g. the
  // gradient of a sum); otherwise run by run along G's x axis (prefetched first:
  // many misses in flight), transposed in 8 x 8 blocks where that axis has unit
  // stride (dense NCDHW), element by element for any other stride (sliced, 0).
  void gather_g(BwdTile<T>& t) const {
    const int64_t C = a.C, n = t.n;
    const int64_t gsc = gr.g.stride[1];
    T* gb = t.gbuf.data();
    if (gsc == 1 || C == 1) {
      for (int64_t i = 0; i < n; ++i) {
        const T* gp = gr.g.data + t.goff[static_cast<size_t>(i)];
        std::copy(gp, gp + C, gb + i * C);
      }
      return;
    }
    if (gsc == 0) {
      for (int64_t i = 0; i < n; ++i)
        std::fill(gb + i * C, gb + (i + 1) * C, gr.g.data[t.goff[static_cast<size_t>(i)]]);
      return;
    }
    const int64_t gx = gr.g.stride[4];
    t.find_runs(gx);
    for (int64_t c = 0; c < C; ++c)
      for (int64_t r = 0; r < t.nrun; ++r)
        prefetch_run(gr.g.data + c * gsc + t.goff[static_cast<size_t>(t.run_start[static_cast<size_t>(r)])],
                     (t.run_len[static_cast<size_t>(r)] - 1) * gx + 1);
    for (int64_t r = 0; r < t.nrun; ++r) {
      const int64_t i0 = t.run_start[static_cast<size_t>(r)], len = t.run_len[static_cast<size_t>(r)];
      const T* src = gr.g.data + t.goff[static_cast<size_t>(i0)];
      if (gx == 1) {
        transpose(src, gsc, gb + i0 * C, C, C, len);
      } else {
        for (int64_t j = 0; j < len; ++j)
          for (int64_t c = 0; c < C; ++c) gb[(i0 + j) * C + c] = src[c * gsc + j * gx];
      }
    }
  }

  // Item by item over gbuf (unit channel stride gradient). kGrad: the feature
  // gradient, a vector loop over C per corner in the slab. kDot: dot_i =
  // sum_k w_k (sum_c G_c F_c[corner k]) over the in-bounds corners, re-gathered
  // from the features (a vector reduction over C per corner).
  template <bool kGrad, bool kDot>
  void vector_pass(BwdTile<T>& t, T* gv) const {
    const int64_t C = a.C, fsc = a.feat.stride[1];
    for (int64_t i = 0; i < t.n; ++i) {
      const size_t u = static_cast<size_t>(i);
      const T* gp = t.gbuf.data() + i * C;
      const T* wi = t.w.data() + 8 * i;
      if (kGrad) {
        const T g = t.gate[u];
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) gv[c] = gp[c] * g;
        const unsigned m = t.slab_mask[u];
        const int64_t base = t.gfb[u];  // corner 0 may be outside
        T* dst = gr.gfeat->data;
        for (int k = 0; k < 8; ++k) {
          if (!(m >> k & 1u)) continue;
          const T wk = wi[k];
          T* q = dst + (base + cog.o[k]);
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) q[c] += wk * gv[c];
        }
      }
      if (kDot) {
        const unsigned m = t.mask[u];
        const int64_t base = t.fb[u];
        T dot = T(0);
        for (int k = 0; k < 8; ++k) {
          if (!(m >> k & 1u)) continue;
          const T* fk = a.feat.data + (base + cof.o[k]);
          T dk = T(0);
          if (fsc == 1) {
#pragma omp simd reduction(+ : dk)
            for (int64_t c = 0; c < C; ++c) dk += gp[c] * fk[c];
          } else {
            for (int64_t c = 0; c < C; ++c) dk += gp[c] * fk[c * fsc];
          }
          dot += wi[k] * dk;
        }
        t.dot[u] = dot;
      }
    }
  }

  // Channel by channel over the tile (any layout of the features; G from gbuf).
  // Per group of items with the same corners and per channel c: kDot loads the 8
  // feature values F_c[corner k] once and adds G_c F_c[corner k] to each item's
  // dv (then dot_i = sum_k w_k dv_ik); kScatter sums the items' terms
  // w_k G_c gate into one read-modify-write per corner of dF_c. The tile's weights
  // and bases serve every channel, and one channel's targets are the few lines of
  // its planes around the tile's corners.
  template <bool kDot, bool kScatter>
  void channel_pass(BwdTile<T>& t) const {
    const int64_t C = a.C, n = t.n, fsc = a.feat.stride[1];
    const int64_t* oF = cof.o;
    const int64_t* oG = cog.o;
    T* dv = t.dv.data();
    if (kDot) std::fill(dv, dv + 8 * n, T(0));
    t.find_groups();
    const T* gb = t.gbuf.data();
    for (int64_t c = 0; c < C; ++c) {
      const T* Fc = a.feat.data + c * fsc;
      T* dF = kScatter ? gr.gfeat->data + c * gr.gfeat->stride[1] : nullptr;
      for (int64_t gi = 0; gi < t.ngroup; ++gi) {
        const int64_t i0 = t.group_start[static_cast<size_t>(gi)];
        const int64_t i1 = t.group_start[static_cast<size_t>(gi) + 1];
        V8 f = {};
        if (kDot) {
          const unsigned m = t.mask[static_cast<size_t>(i0)];
          const int64_t b = t.fb[static_cast<size_t>(i0)];  // corner 0 may be outside
          if (m == 0xFFu) {
            for (int k = 0; k < 8; ++k) f[k] = Fc[b + oF[k]];
          } else {
            for (int k = 0; k < 8; ++k)
              if (m >> k & 1u) f[k] = Fc[b + oF[k]];
          }
        }
        V8 acc = {};  // a register: no round trip through the stack per group
        for (int64_t i = i0; i < i1; ++i) {
          const T gval = gb[i * C + c];
          if (kDot) {
            V8 d;
            std::memcpy(&d, dv + 8 * i, sizeof(V8));
            d += f * gval;
            std::memcpy(dv + 8 * i, &d, sizeof(V8));
          }
          if (kScatter) {
            V8 wi;
            std::memcpy(&wi, t.w.data() + 8 * i, sizeof(V8));
            acc += wi * (gval * t.gate[static_cast<size_t>(i)]);
          }
        }
        if (kScatter) {
          const unsigned m = t.slab_mask[static_cast<size_t>(i0)];
          const int64_t b = t.gfb[static_cast<size_t>(i0)];  // corner 0 may be outside
          if (m == 0xFFu) {
            for (int k = 0; k < 8; ++k) dF[b + oG[k]] += acc[k];
          } else {
            for (int k = 0; k < 8; ++k)
              if (m >> k & 1u) dF[b + oG[k]] += acc[k];
          }
        }
      }
    }
    if (kDot) {
      for (int64_t i = 0; i < n; ++i) {
        const T* wi = t.w.data() + 8 * i;
        const T* d = dv + 8 * i;
        T s = T(0);
        for (int k = 0; k < 8; ++k) s += wi[k] * d[k];  // out-of-bounds corners: d = 0
        t.dot[static_cast<size_t>(i)] = s;
      }
    }
  }

  // dden[corner_k] += w_k dot_i sech^2(x_i) over the corners in the slab.
  void density_grad(const BwdTile<T>& t) const {
    T* gd = gr.gden->data;
    for (int64_t i = 0; i < t.n; ++i) {
      const size_t u = static_cast<size_t>(i);
      const T coef = t.dot[u] * t.dgate[u];
      const unsigned m = t.slab_mask[u];
      const int64_t base = t.gdb[u];
      for (int k = 0; k < 8; ++k)
        if (m >> k & 1u) gd[base + cod.o[k]] += t.w[static_cast<size_t>(8 * i + k)] * coef;
    }
  }

  void flush(BwdWork<T>& wk) const {
    BwdTile<T>& t = wk.tile;
    if (t.n == 0) return;
    if (a.den)
      tanh_sech2_list(t.gate.data(), t.dgate.data(), t.n);
    else
      std::fill(t.gate.begin(), t.gate.begin() + t.n, T(1));
    const bool need_f = gr.gfeat.has_value(), need_d = gr.gden.has_value();
    gather_g(t);
    if (vector_c) {  // implies need_f
      if (need_d)
        vector_pass<true, true>(t, wk.gv.data());
      else
        vector_pass<true, false>(t, wk.gv.data());
    } else if (need_f && need_d) {
      channel_pass<true, true>(t);
    } else if (need_f) {
      channel_pass<false, true>(t);
    } else if (need_d) {
      channel_pass<true, false>(t);
    }
    if (need_d) density_grad(t);
    t.n = 0;
  }

  void begin(BwdWork<T>& wk, int64_t b, int64_t lo, int64_t hi) const {
    if (gr.gfeat) zero_planes(*gr.gfeat, b, lo, hi);
    if (gr.gden) zero_planes(*gr.gden, b, lo, hi);
    wk.tile.n = 0;
  }

  // One slab [lo, hi): every contribution to it, in the global item order.
  void grid_slab(int64_t lo, int64_t hi, BwdWork<T>& wk) const {
    BwdTile<T>& t = wk.tile;
    double c[4], e[4];
    Corners s;
    for (int64_t b = 0; b < a.B; ++b) {
      begin(wk, b, lo, hi);
      for (int64_t iz = 0; iz < a.NZ; ++iz)
        for (int64_t iy = 0; iy < a.NY; ++iy) {
          a.row_lin(b, iz, iy, c, e);
          int64_t ib, ie;
          row_range(a, c, e, lo, hi, &ib, &ie);
          if (ie <= ib) continue;
          if (t.n + (ie - ib) > t.cap) flush(wk);
          row_coords(c, e, ib, static_cast<int>(ie - ib), a.geo, wk.rows.rc);
          for (int64_t ix = ib; ix < ie; ++ix) {
            if (!row_corners(wk.rows.rc, static_cast<int>(ix - ib), a.geo, &s)) continue;
            add(t, b, s, item_offset(gr.g, b, iz, iy, ix), lo, hi);
          }
        }
      flush(wk);
    }
  }

  // Points: `items` (b * N + n, ascending) are those with a corner in [lo, hi).
  void point_slab(int64_t lo, int64_t hi, const int64_t* items, int64_t count,
                  BwdWork<T>& wk) const {
    BwdTile<T>& t = wk.tile;
    Corners s;
    int64_t j = 0;
    for (int64_t b = 0; b < a.B; ++b) {
      begin(wk, b, lo, hi);
      for (; j < count && items[j] / a.NX == b; ++j) {
        if (t.n == t.cap) flush(wk);
        const int64_t n = items[j] % a.NX;
        if (!a.point_corners(b, n, &s)) continue;
        add(t, b, s, item_offset(gr.g, b, 0, 0, n), lo, hi);
      }
      flush(wk);
    }
  }
};

template <typename T>
void backward_impl(const Args<T>& a, const Grads<T>& grads, int num_threads) {
  const int64_t D = a.geo.D;
  const int64_t slabs = (D + kSlab - 1) / kSlab;
  const Backward<T> bw(a, grads);
  const int64_t cap = a.pts ? kTileItems : std::max(kTileItems, a.NX);
  // Points: a stable binning of the items by the slabs their corners reach.
  std::vector<int64_t> bin_start, bin_items;
  if (a.pts) {
    const int64_t n = a.B * a.NX;
    const int64_t parts = std::max<int64_t>(1, std::min<int64_t>(num_threads, n));
    std::vector<int32_t> code(static_cast<size_t>(2 * n), -1);
    parallel_for(parts, num_threads, [&](int64_t part) {
      const int64_t i0 = n * part / parts, i1 = n * (part + 1) / parts;
      Corners s;
      for (int64_t i = i0; i < i1; ++i) {
        if (!a.point_corners(i / a.NX, i % a.NX, &s) || s.mask == 0) continue;
        const int32_t s0 = s.mask & 0x0Fu ? static_cast<int32_t>(s.d0 / kSlab) : -1;
        const int32_t s1 = s.mask & 0xF0u ? static_cast<int32_t>((s.d0 + 1) / kSlab) : -1;
        code[static_cast<size_t>(2 * i)] = s0 >= 0 ? s0 : s1;
        code[static_cast<size_t>(2 * i + 1)] = s0 >= 0 && s1 != s0 ? s1 : -1;
      }
    });
    bin_start.assign(static_cast<size_t>(slabs) + 1, 0);
    for (int32_t c : code)
      if (c >= 0) ++bin_start[static_cast<size_t>(c) + 1];
    for (int64_t s = 0; s < slabs; ++s)
      bin_start[static_cast<size_t>(s) + 1] += bin_start[static_cast<size_t>(s)];
    bin_items.resize(static_cast<size_t>(bin_start[static_cast<size_t>(slabs)]));
    std::vector<int64_t> fill(bin_start.begin(), bin_start.end() - 1);
    for (int64_t i = 0; i < n; ++i)
      for (int j = 0; j < 2; ++j) {
        const int32_t c = code[static_cast<size_t>(2 * i + j)];
        if (c >= 0) bin_items[static_cast<size_t>(fill[static_cast<size_t>(c)]++)] = i;
      }
  }
  auto run = [&](int64_t s, BwdWork<T>& wk) {
    const int64_t lo = s * kSlab, hi = std::min(D, lo + kSlab);
    if (a.pts) {
      const int64_t b0 = bin_start[static_cast<size_t>(s)];
      const int64_t b1 = bin_start[static_cast<size_t>(s) + 1];
      bw.point_slab(lo, hi, bin_items.data() + b0, b1 - b0, wk);
    } else {
      bw.grid_slab(lo, hi, wk);
    }
  };
  const int64_t nx = a.pts ? 1 : a.NX;
  // Each slab is one task writing only its own planes: any schedule gives the same bits.
  parallel_for_dynamic(
      slabs, num_threads, [&] { return BwdWork<T>(cap, nx, a.C); },
      [&](int64_t s, BwdWork<T>& wk) {
        maybe_fail(s);
        run(s, wk);
      });
}

// ----------------------------------------------------------------------------- entry points

// Ask for transparent huge pages on a large output that is about to be written for
// the first time: hundreds of MB of fresh 4 KB pages otherwise cost more in page
// faults than the kernel spends computing. Only a hint (Linux; no-op elsewhere).
template <typename T, int N>
void advise_huge_pages(const View<T, N>& v) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  int64_t n = 1;
  for (int d = 0; d < N; ++d) n *= v.size[d];
  const uintptr_t huge = uintptr_t(1) << 21;
  const size_t bytes = static_cast<size_t>(n) * sizeof(T);
  if (bytes < 8 * huge) return;
  const uintptr_t begin = (reinterpret_cast<uintptr_t>(v.data) + huge - 1) & ~(huge - 1);
  const uintptr_t end = (reinterpret_cast<uintptr_t>(v.data) + bytes) & ~(huge - 1);
  if (end > begin) madvise(reinterpret_cast<void*>(begin), end - begin, MADV_HUGEPAGE);
#else
  (void)v;
#endif
}

template <typename T>
void forward_typed(const py::array& features, const std::optional<py::array>& density,
                   const py::array& mats, const std::optional<py::array>& points,
                   const std::array<int64_t, 3>& grid_shape, const std::array<double, 3>& origin,
                   const std::array<double, 3>& step, const std::array<double, 2>& image_size,
                   const std::array<double, 2>& depth_range, const py::array& out,
                   int num_threads) {
  const Args<T> a = make_args<T>(features, density, mats, points, grid_shape, origin, step,
                                 image_size, depth_range);
  auto ov = view<T, 5>(out, "out", true);
  check_shape(ov, {a.B, a.C, a.NZ, a.NY, a.NX}, "out");
  py::gil_scoped_release release;
  if (dense_nc(ov) || dense_cl(ov)) advise_huge_pages(ov);
  forward_impl<T>(a, ov, num_threads);
}

template <typename T>
void backward_typed(const py::array& features, const std::optional<py::array>& density,
                    const py::array& mats, const std::optional<py::array>& points,
                    const std::array<int64_t, 3>& grid_shape, const std::array<double, 3>& origin,
                    const std::array<double, 3>& step, const std::array<double, 2>& image_size,
                    const std::array<double, 2>& depth_range, const py::array& g_out,
                    const std::optional<py::array>& grad_features,
                    const std::optional<py::array>& grad_density, int num_threads) {
  const Args<T> a = make_args<T>(features, density, mats, points, grid_shape, origin, step,
                                 image_size, depth_range);
  Grads<T> gr{view<const T, 5>(g_out, "g_out"), std::nullopt, std::nullopt};
  check_shape(gr.g, {a.B, a.C, a.NZ, a.NY, a.NX}, "g_out");
  if (grad_features) {
    gr.gfeat = view<T, 5>(*grad_features, "grad_features", true);
    check_shape(*gr.gfeat, {a.B, a.C, a.geo.D, a.geo.H, a.geo.W}, "grad_features");
    if (!dense_nc(*gr.gfeat) && !dense_cl(*gr.gfeat))
      throw std::invalid_argument("grad_features: must be dense (contiguous or channels-last-3d)");
  }
  if (grad_density) {
    if (!a.den) throw std::invalid_argument("grad_density: given without density");
    gr.gden = view<T, 5>(*grad_density, "grad_density", true);
    check_shape(*gr.gden, {a.B, 1, a.geo.D, a.geo.H, a.geo.W}, "grad_density");
    if (!dense_nc(*gr.gden)) throw std::invalid_argument("grad_density: must be contiguous");
  }
  py::gil_scoped_release release;
  if (gr.gfeat) advise_huge_pages(*gr.gfeat);
  backward_impl<T>(a, gr, num_threads);
}

bool is_double(const py::array& a) { return a.dtype().is(py::dtype::of<double>()); }

}  // namespace
}  // namespace frustum_sampling

void bind_frustum_sampling(py::module_& m) {
  using namespace frustum_sampling;
  m.def(
      "frustum_sampling_forward",
      [](const py::array& features, const std::optional<py::array>& density,
         const py::array& mats, const std::optional<py::array>& points,
         const std::array<int64_t, 3>& grid_shape, const std::array<double, 3>& origin,
         const std::array<double, 3>& step, const std::array<double, 2>& image_size,
         const std::array<double, 2>& depth_range, const py::array& out, int num_threads) {
        auto f = is_double(features) ? forward_typed<double> : forward_typed<float>;
        f(features, density, mats, points, grid_shape, origin, step, image_size, depth_range,
          out, num_threads);
      },
      py::arg("features"), py::arg("density"), py::arg("mats"), py::arg("points"),
      py::arg("grid_shape"), py::arg("origin"), py::arg("step"), py::arg("image_size"),
      py::arg("depth_range"), py::arg("out"), py::arg("num_threads"),
      "Fused frustum sampling forward (see csrc/frustum_sampling/frustum_sampling.h).");
  m.def(
      "frustum_sampling_backward",
      [](const py::array& features, const std::optional<py::array>& density,
         const py::array& mats, const std::optional<py::array>& points,
         const std::array<int64_t, 3>& grid_shape, const std::array<double, 3>& origin,
         const std::array<double, 3>& step, const std::array<double, 2>& image_size,
         const std::array<double, 2>& depth_range, const py::array& g_out,
         const std::optional<py::array>& grad_features,
         const std::optional<py::array>& grad_density, int num_threads) {
        auto f = is_double(features) ? backward_typed<double> : backward_typed<float>;
        f(features, density, mats, points, grid_shape, origin, step, image_size, depth_range,
          g_out, grad_features, grad_density, num_threads);
      },
      py::arg("features"), py::arg("density"), py::arg("mats"), py::arg("points"),
      py::arg("grid_shape"), py::arg("origin"), py::arg("step"), py::arg("image_size"),
      py::arg("depth_range"), py::arg("g_out"), py::arg("grad_features"),
      py::arg("grad_density"), py::arg("num_threads"),
      "Fused frustum sampling backward: writes grad_features / grad_density (deterministic; "
      "the density gradient re-gathers the features, the forward output is not needed).");
  m.def(
      "frustum_sampling_fail_task",
      [](int64_t task) { g_fail_task.store(task, std::memory_order_relaxed); },
      py::arg("task"),
      "Test hook: task `task` of every later frustum sampling forward / backward call throws "
      "std::bad_alloc (MemoryError in Python), as a failed allocation would; -1 turns it off.");
}

}  // namespace mononerd
