// The separable path of the grid ops for channel-strided (NCDHW) arrays
// (frustum_sampling.h: the math; kernel_cpu.h: the other paths).
//
// Separable geometry. When the camera depth zc and the homogeneous depth h2
// depend on ix alone, the image-row numerator h1 on (iz, ix) alone and the
// image-column numerator h0 on (iy, ix) alone (Q[b] has zeros where the other
// axes would enter; the pseudo-LiDAR convention x_cam = -y, y_cam = -z,
// z_cam = x with any KITTI-style P does), the frustum index along each axis
// depends on one grid axis besides ix:
//   d = d(ix),  h = h(iz, ix),  w = w(iy, ix),
// an item is valid iff its three axes are, and its trilinear weights factor as
// wd_a(ix) wh_b(iz, ix) ww_c(iy, ix). Per channel and grid column ix (all iz,
// iy) the sample is then a blend of rows of F followed by a 1-D interpolation:
//   R[iz][w]  = sum_{a,b} (wd_a wh_b(iz)) F[d0 + a, h0(iz) + b, w]   (rows of F: vector over w)
//   s[iy][iz] = ww_0(iy) R[iz][w0(iy)] + ww_1(iy) R[iz][w0(iy) + 1]  (R transposed: vector over iz)
// and the backward runs the same steps transposed, in reverse:
//   Y[w][iz] += ww_c(iy) g[iy][iz] at w = w0(iy) + c   (vector over iz: no two lanes collide)
//   dF[d0 + a, h0(iz) + b, w] += (wd_a wh_b(iz)) Y[w][iz]   (Y transposed: rows of dF)
// Corners outside the frustum read and receive zero (cells -2, -1, W, W + 1,
// W + 2 of the padded rows; rows and planes outside are skipped). No step
// transposes channels, and the per-item work of the other paths (8 weights, 8
// bases) becomes per-axis tables. The gate multiplies s (forward) and g
// (backward), and the density gradient is the same scatter for one channel with
// g = (sum_c G_c s_c) sech^2 (s re-gathered from F, as in the other paths).
//
// Work split. A task is a block of kBlockX consecutive grid columns of one batch
// item, with every channel: its G and output rows are whole 64-byte lines along
// ix (G transposed to [column][iy][iz] per block; the output staged per iy and
// streamed out). Forward: each output element is written once. Backward: blocks
// whose planes overlap write the same gradient elements, so the blocks run in
// phases (block j in phase j mod K, K the smallest count that keeps the blocks of
// a phase on disjoint planes; one parallel loop per phase). A block accumulates
// one channel's gradient over its planes in a per-thread buffer and then writes
// it out: streamed into the planes it is the first to reach (in the phase order),
// added into planes a block of an earlier phase wrote. Every gradient element is
// summed in the order (phase, block, column, iy, iz), whatever the thread count.
#include <omp.h>
#include <pybind11/numpy.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "common/array.h"
#include "common/memory.h"
#include "common/parallel.h"
#include "common/prefetch.h"
#include "common/transpose.h"
#include "frustum_sampling/kernel_cpu.h"

namespace mononerd {
namespace frustum_sampling {

namespace {

constexpr int64_t kBlockX = 32;  // grid columns per task: two 64-byte lines of float
constexpr int64_t kAhead = 4;    // rows of G prefetched ahead
// Padded rows hold the cells -2 .. W + 2: frustum_index clamps an index to
// [-2, W + 1], and an item reads its cell and the next one.
constexpr int64_t kPad = 2;  // cells before cell 0
inline int64_t padded(int64_t W) { return W + 2 * kPad + 1; }
// The iz axis is the vector axis of the column loops: held in lanes(NZ) >= NZ slots
// (a multiple of 8: whole 8 x 8 blocks in the transposes). The extra lanes carry
// values that never reach a result (rows of R past NZ are zeroed before use; the
// outputs and the rows of the gradients use iz < NZ only).
inline int64_t lanes(int64_t NZ) { return (NZ + 7) / 8 * 8; }

// Where Q[b] must be zero for every batch item (row-major 4 x 4: rows h0, h1, h2, zc;
// columns x, y, z, 1).
bool separable_q(const std::vector<double>& q, int64_t B) {
  for (int64_t b = 0; b < B; ++b) {
    const double* m = q.data() + 16 * b;
    if (m[2] != 0.0 || m[5] != 0.0 || m[9] != 0.0 || m[10] != 0.0 || m[13] != 0.0 ||
        m[14] != 0.0)
      return false;
  }
  return true;
}

// One axis of the projection at a grid coordinate: floor index (clamped as in
// frustum_index), fraction, and whether the coordinate is finite (and, for depth,
// in front of the camera).
struct Axis {
  int64_t i0;
  double t;
  bool ok;
};

inline Axis axis_of(double g, bool ok, int64_t size) {
  const double f = unnormalise(g, ok, size);
  const double f0 = std::floor(f);
  return Axis{static_cast<int64_t>(f0), f - f0, ok};
}

// The plane axis of column ix of batch item b.
template <typename T>
inline Axis depth_axis(const Args<T>& a, int64_t b, int64_t ix) {
  double c[4], e[4];
  a.row_lin(b, 0, 0, c, e);
  const double zc = c[3] + static_cast<double>(ix) * e[3];
  const double gz = norm_z(zc, a.geo);
  return axis_of(gz, (zc > 0.0) & (gz - gz == 0.0), a.geo.D);
}

// The per-axis tables of one block of columns ix0 .. ix0 + nbx - 1 of batch item b.
template <typename T>
struct BlockGeometry {
  int64_t nbx = 0;
  std::vector<Axis> d;             // [nbx]
  std::vector<Axis> h;             // [nbx][NZ]
  std::vector<int32_t> w0;         // [nbx][NY]: padded-row index w0 + kPad (invalid: 0)
  std::vector<T> ww;               // [nbx][NY][2]: (1 - tw, tw) (invalid: 0, 0)
  std::vector<int64_t> wlo, whi;   // [nbx]: the cells in [0, W) some item reaches

  BlockGeometry(int64_t NZ, int64_t NY)
      : d(kBlockX), h(static_cast<size_t>(kBlockX * NZ)), w0(static_cast<size_t>(kBlockX * NY)),
        ww(static_cast<size_t>(2 * kBlockX * NY)), wlo(kBlockX), whi(kBlockX) {}

  void build(const Args<T>& a, int64_t b, int64_t ix0) {
    const Geometry& g = a.geo;
    nbx = std::min(kBlockX, a.NX - ix0);
    double c[4], e[4];
    a.row_lin(b, 0, 0, c, e);  // h2 and zc: ix only
    double rh[kBlockX];
    for (int64_t j = 0; j < nbx; ++j) {
      rh[j] = 1.0 / (c[2] + static_cast<double>(ix0 + j) * e[2]);
      d[static_cast<size_t>(j)] = depth_axis(a, b, ix0 + j);
    }
    for (int64_t iz = 0; iz < a.NZ; ++iz) {
      a.row_lin(b, iz, 0, c, e);  // h1: (iz, ix)
      for (int64_t j = 0; j < nbx; ++j) {
        const double t = static_cast<double>(ix0 + j);
        const double gy = norm_y(c[1] + t * e[1], rh[j], g);
        h[static_cast<size_t>(j * a.NZ + iz)] = axis_of(gy, gy - gy == 0.0, g.H);
      }
    }
    for (int64_t j = 0; j < nbx; ++j) wlo[static_cast<size_t>(j)] = g.W, whi[static_cast<size_t>(j)] = -1;
    for (int64_t iy = 0; iy < a.NY; ++iy) {
      a.row_lin(b, 0, iy, c, e);  // h0: (iy, ix)
      for (int64_t j = 0; j < nbx; ++j) {
        const double t = static_cast<double>(ix0 + j);
        const double gx = norm_x(c[0] + t * e[0], rh[j], g);
        const Axis ax = axis_of(gx, gx - gx == 0.0, g.W);
        const size_t u = static_cast<size_t>(j * a.NY + iy);
        if (!ax.ok) {
          w0[u] = 0;  // reads pad cells -2, -1 with weight 0
          ww[2 * u] = ww[2 * u + 1] = T(0);
          continue;
        }
        w0[u] = static_cast<int32_t>(ax.i0 + kPad);
        ww[2 * u] = static_cast<T>(1.0 - ax.t);
        ww[2 * u + 1] = static_cast<T>(ax.t);
        const int64_t lo = std::max<int64_t>(ax.i0, 0), hi = std::min<int64_t>(ax.i0 + 1, g.W - 1);
        if (lo <= hi) {
          wlo[static_cast<size_t>(j)] = std::min(wlo[static_cast<size_t>(j)], lo);
          whi[static_cast<size_t>(j)] = std::max(whi[static_cast<size_t>(j)], hi);
        }
      }
    }
  }
  // Whether column j has a visible item at all.
  bool live(int64_t j) const {
    return d[static_cast<size_t>(j)].ok && wlo[static_cast<size_t>(j)] <= whi[static_cast<size_t>(j)];
  }
};

// The (up to) 4 rows of one channel of a volume that the sample of row iz of a
// column blends: offsets (from plane plane0 of the channel, strides sd, sh) and weights
// wd_a wh_b; a row outside the volume, or every row of an invalid iz, is absent.
template <typename T>
struct RowBlend {
  int64_t off[4];
  T k[4];
  bool present[4];
  bool any;
};

template <typename T>
inline RowBlend<T> row_blend(int64_t sd, int64_t sh, const Geometry& g, const Axis& d,
                             const Axis& h, int64_t plane0 = 0) {
  RowBlend<T> r{{0, 0, 0, 0}, {T(0), T(0), T(0), T(0)}, {false, false, false, false}, false};
  if (!h.ok) return r;
  const double wd[2] = {1.0 - d.t, d.t}, wh[2] = {1.0 - h.t, h.t};
  for (int a = 0; a < 2; ++a) {
    const int64_t dd = d.i0 + a;
    if (dd < 0 || dd >= g.D) continue;
    for (int bb = 0; bb < 2; ++bb) {
      const int64_t hh = h.i0 + bb;
      if (hh < 0 || hh >= g.H) continue;
      r.off[2 * a + bb] = (dd - plane0) * sd + hh * sh;
      r.k[2 * a + bb] = static_cast<T>(wd[a] * wh[bb]);
      r.present[2 * a + bb] = r.any = true;
    }
  }
  return r;
}

// Per-thread buffers.
template <typename T>
struct Work {
  BlockGeometry<T> geo;
  // L = lanes(NZ), Wp = padded(W)
  std::vector<T> R;      // [L][Wp]: blended rows (sample) / Y transposed (scatter)
  std::vector<T> RT;     // [Wp][L]: R transposed (sample) / Y (scatter)
  std::vector<T> S;      // [NY][L]: one column's samples
  std::vector<T> zeros;  // [W]
  std::vector<T> blk;    // [kBlockX][NY][L]: the block's output (forward) / G (backward)
  std::vector<T> gate, dot;  // [kBlockX][NY][L]: tanh of the density sample; sum_c G_c s_c
  std::vector<T> stage;  // [L][kBlockX]: one iy of the block's output, transposed
  std::vector<T> planes;  // backward: one channel's planes of the block (dF, then dden)
  std::vector<T> s2;      // backward: [NY][L] sech^2 of one column's density samples
  Work(const Args<T>& a, bool backward)
      : geo(a.NZ, a.NY),
        R(static_cast<size_t>(lanes(a.NZ) * padded(a.geo.W))),
        RT(static_cast<size_t>(padded(a.geo.W) * lanes(a.NZ))),
        S(static_cast<size_t>(a.NY * lanes(a.NZ))),
        zeros(static_cast<size_t>(a.geo.W)),
        blk(static_cast<size_t>(kBlockX * a.NY * lanes(a.NZ))),
        gate(static_cast<size_t>(kBlockX * a.NY * lanes(a.NZ))),
        dot(backward ? static_cast<size_t>(kBlockX * a.NY * lanes(a.NZ)) : 0),
        stage(static_cast<size_t>(lanes(a.NZ) * kBlockX)),
        s2(backward ? static_cast<size_t>(a.NY * lanes(a.NZ)) : 0) {}
};

// Zero the pad cells (outside the volume) of a padded [Wp][L] array.
template <typename T>
inline void zero_pads(T* p, int64_t Wp, int64_t L) {
  std::fill(p, p + kPad * L, T(0));
  std::fill(p + (Wp - kPad - 1) * L, p + Wp * L, T(0));
}

// s[iy][iz] of channel c of X (F or the density) at column j of the block (the
// math above), into wk.S; zeros where the column has no visible item.
template <typename T>
void sample_column(const Args<T>& a, const View<const T, 5>& X, int64_t b, int64_t c,
                   int64_t j, Work<T>& wk) {
  const BlockGeometry<T>& bg = wk.geo;
  const int64_t NZ = a.NZ, NY = a.NY, Wp = padded(a.geo.W), L = lanes(NZ);
  T* S = wk.S.data();
  if (!bg.live(j)) {
    std::fill(S, S + NY * L, T(0));
    return;
  }
  const int64_t wlo = bg.wlo[static_cast<size_t>(j)], whi = bg.whi[static_cast<size_t>(j)];
  const int64_t nw = whi - wlo + 1;
  const Axis& d = bg.d[static_cast<size_t>(j)];
  const T* base = X.ptr(b, c, 0, 0, 0);
  // R[iz]: the cells wlo .. whi (no item reads the other cells inside the volume)
  for (int64_t iz = 0; iz < NZ; ++iz) {
    const RowBlend<T> r = row_blend<T>(X.stride[2], X.stride[3], a.geo, d,
                                       bg.h[static_cast<size_t>(j * NZ + iz)]);
    T* dst = wk.R.data() + iz * Wp + kPad + wlo;
    const T* z = wk.zeros.data();  // absent rows read zeros (weight 0)
    const T *r0 = r.present[0] ? base + r.off[0] + wlo : z,
            *r1 = r.present[1] ? base + r.off[1] + wlo : z,
            *r2 = r.present[2] ? base + r.off[2] + wlo : z,
            *r3 = r.present[3] ? base + r.off[3] + wlo : z;
    const T k0 = r.k[0], k1 = r.k[1], k2 = r.k[2], k3 = r.k[3];
#pragma omp simd
    for (int64_t w = 0; w < nw; ++w) dst[w] = k0 * r0[w] + k1 * r1[w] + k2 * r2[w] + k3 * r3[w];
  }
  // RT[w][iz] for the cells wlo .. whi; the pad cells are zero; no item reads the others
  T* RT = wk.RT.data();
  for (int64_t iz = NZ; iz < L; ++iz)
    std::fill(wk.R.data() + iz * Wp + kPad + wlo, wk.R.data() + iz * Wp + kPad + whi + 1, T(0));
  transpose(wk.R.data() + kPad + wlo, Wp, RT + (kPad + wlo) * L, L, L, nw);
  zero_pads(RT, Wp, L);
  const int32_t* w0 = bg.w0.data() + j * NY;
  const T* ww = bg.ww.data() + 2 * j * NY;
  for (int64_t iy = 0; iy < NY; ++iy) {
    const T* p = RT + static_cast<int64_t>(w0[iy]) * L;
    const T u0 = ww[2 * iy], u1 = ww[2 * iy + 1];
    T* s = S + iy * L;
#pragma omp simd
    for (int64_t iz = 0; iz < L; ++iz) s[iz] = u0 * p[iz] + u1 * p[iz + L];
  }
}

// The transpose of sample_column: planes += the column's contributions of
// g[iy][iz] (one channel of G times the gate, or the density coefficient), into
// one channel's planes plane0 .. held at `planes` ([.][H][W], dense).
template <typename T>
void scatter_column(const Args<T>& a, T* planes, int64_t plane0, int64_t j, const T* g,
                    Work<T>& wk) {
  const BlockGeometry<T>& bg = wk.geo;
  if (!bg.live(j)) return;
  const int64_t NZ = a.NZ, NY = a.NY, Wp = padded(a.geo.W), L = lanes(NZ);
  const int64_t wlo = bg.wlo[static_cast<size_t>(j)], whi = bg.whi[static_cast<size_t>(j)];
  const int64_t nw = whi - wlo + 1;
  T* Y = wk.RT.data();
  // items add into their two cells: in wlo .. whi, or pad cells outside the volume
  std::fill(Y + (kPad + wlo) * L, Y + (kPad + whi + 1) * L, T(0));
  zero_pads(Y, Wp, L);
  const int32_t* w0 = bg.w0.data() + j * NY;
  const T* ww = bg.ww.data() + 2 * j * NY;
  for (int64_t iy = 0; iy < NY; ++iy) {
    T* p = Y + static_cast<int64_t>(w0[iy]) * L;
    const T u0 = ww[2 * iy], u1 = ww[2 * iy + 1];
    const T* gi = g + iy * L;
#pragma omp simd
    for (int64_t iz = 0; iz < L; ++iz) {
      p[iz] += u0 * gi[iz];
      p[iz + L] += u1 * gi[iz];
    }
  }
  // YT[iz][w] for the cells wlo .. whi inside the volume, then the rows of dX
  T* YT = wk.R.data();
  transpose(Y + (kPad + wlo) * L, L, YT, nw, nw, L);
  const Axis& d = bg.d[static_cast<size_t>(j)];
  T* base = planes;
  const int64_t sh = a.geo.W, sd = a.geo.H * a.geo.W;
  for (int64_t iz = 0; iz < NZ; ++iz) {
    const RowBlend<T> r = row_blend<T>(sd, sh, a.geo, d, bg.h[static_cast<size_t>(j * NZ + iz)],
                                       plane0);
    if (!r.any) continue;
    const T* y = YT + iz * nw;
    for (int k = 0; k < 4; ++k) {
      if (!r.present[k]) continue;
      T* dst = base + r.off[k] + wlo;
      const T kk = r.k[k];
#pragma omp simd
      for (int64_t w = 0; w < nw; ++w) dst[w] += kk * y[w];
    }
  }
}

// The gate of every item of the block: blk-shaped [j][iy][iz] tanh of the density
// sample (1 without density).
template <typename T>
void block_gate(const Args<T>& a, int64_t b, Work<T>& wk) {
  const int64_t n = a.NY * lanes(a.NZ), nbx = wk.geo.nbx;
  if (!a.den) {
    std::fill(wk.gate.begin(), wk.gate.begin() + nbx * n, T(1));
    return;
  }
  for (int64_t j = 0; j < nbx; ++j) {
    sample_column(a, *a.den, b, 0, j, wk);
    std::copy(wk.S.begin(), wk.S.begin() + n, wk.gate.begin() + j * n);
  }
  tanh_list(wk.gate.data(), nbx * n);
}

int64_t num_blocks(int64_t NX) { return (NX + kBlockX - 1) / kBlockX; }

// Per-thread Work, built on first use by each OpenMP thread (across the phases).
template <typename T>
struct WorkPool {
  const Args<T>& a;
  bool backward;
  std::vector<std::unique_ptr<Work<T>>> slots;
  WorkPool(const Args<T>& args, bool bwd, int num_threads)
      : a(args), backward(bwd), slots(static_cast<size_t>(std::max(num_threads, 1))) {}
  Work<T>& get() {
    auto& s = slots[static_cast<size_t>(omp_get_thread_num()) % slots.size()];
    if (!s) s = std::make_unique<Work<T>>(a, backward);
    return *s;
  }
};

}  // namespace

// Grid items, a separable Q, and channel-strided features and density with rows of
// unit stride (channels-last features have their own path).
template <typename T>
bool separable_inputs(const Args<T>& a) {
  if (a.pts || a.feat.stride[4] != 1 || (a.C > 1 && a.feat.stride[1] == 1)) return false;
  if (a.den && a.den->stride[4] != 1) return false;
  return separable_q(a.q, a.B);
}

template <typename T>
bool separable_forward_applies(const Args<T>& a, const View<T, 5>& out) {
  return out.stride[4] == 1 && separable_inputs(a);
}

template <typename T>
bool separable_backward_applies(const Args<T>& a, const Grads<T>& gr) {
  // dF is dense (checked by the caller): NCDHW here, planes written whole
  if (gr.gfeat && ((a.C > 1 && gr.gfeat->stride[1] == 1) || gr.gfeat->stride[4] != 1))
    return false;
  return separable_inputs(a);
}

template <typename T>
void forward_separable(const Args<T>& a, const View<T, 5>& out, int num_threads) {
  const int64_t nb = num_blocks(a.NX), L = lanes(a.NZ), n = a.NY * L;
  WorkPool<T> pool(a, false, num_threads);
  parallel_for_dynamic(
      a.B * nb, num_threads, [&]() -> Work<T>& { return pool.get(); },
      [&](int64_t task, Work<T>& wk) {
        maybe_fail(task);
        const int64_t b = task / nb, ix0 = (task % nb) * kBlockX;
        wk.geo.build(a, b, ix0);
        const int64_t nbx = wk.geo.nbx;
        block_gate(a, b, wk);
        for (int64_t c = 0; c < a.C; ++c) {
          for (int64_t j = 0; j < nbx; ++j) {
            sample_column(a, a.feat, b, c, j, wk);
            const T* g = wk.gate.data() + j * n;
            T* o = wk.blk.data() + j * n;
#pragma omp simd
            for (int64_t i = 0; i < n; ++i) o[i] = wk.S[static_cast<size_t>(i)] * g[i];
          }
          // out[b, c, iz, iy, ix0 + j] = blk[j][iy][iz]: per iy, [nbx][L] -> [L][nbx]
          // (staged, then one line per (iz, iy), written without reading it first)
          T* st = wk.stage.data();
          for (int64_t iy = 0; iy < a.NY; ++iy) {
            transpose(wk.blk.data() + iy * L, n, st, kBlockX, nbx, L);
            for (int64_t iz = 0; iz < a.NZ; ++iz)
              stream_copy(st + iz * kBlockX, out.ptr(b, c, iz, iy, ix0), nbx);
          }
          stream_fence();
        }
      });
}

template <typename T>
void backward_separable(const Args<T>& a, const Grads<T>& gr, int num_threads) {
  const int64_t nb = num_blocks(a.NX), L = lanes(a.NZ), n = a.NY * L, D = a.geo.D;
  const bool need_f = gr.gfeat.has_value(), need_d = gr.gden.has_value();
  // The planes each block writes ([lo, hi], empty: lo > hi), the phase count K, and
  // the block that zeroes each plane (the first to write it; -1: no block writes it).
  std::vector<int64_t> plo(static_cast<size_t>(a.B * nb), D), phi(static_cast<size_t>(a.B * nb), -1);
  {
    for (int64_t b = 0; b < a.B; ++b) {
      for (int64_t ix = 0; ix < a.NX; ++ix) {
        const Axis d = depth_axis(a, b, ix);
        if (!d.ok) continue;
        const int64_t lo = std::max<int64_t>(d.i0, 0), hi = std::min<int64_t>(d.i0 + 1, D - 1);
        if (lo > hi) continue;
        const size_t k = static_cast<size_t>(b * nb + ix / kBlockX);
        plo[k] = std::min(plo[k], lo);
        phi[k] = std::max(phi[k], hi);
      }
    }
  }
  auto overlap = [&](int64_t b, int64_t i, int64_t j) {
    const size_t u = static_cast<size_t>(b * nb + i), v = static_cast<size_t>(b * nb + j);
    return plo[u] <= phi[u] && plo[v] <= phi[v] && plo[u] <= phi[v] && plo[v] <= phi[u];
  };
  int64_t K = 1;
  for (bool ok = false; !ok && K < nb; ) {
    ok = true;
    for (int64_t b = 0; b < a.B && ok; ++b)
      for (int64_t i = 0; i < nb && ok; ++i)
        for (int64_t j = i + K; j < nb && ok; j += K) ok = !overlap(b, i, j);
    if (!ok) ++K;
  }
  // owner[b][p]: the block (in the phase order) that zeroes plane p; planes no block
  // writes are zeroed by block 0 of their batch item.
  std::vector<int64_t> owner(static_cast<size_t>(a.B * D), -1);
  for (int64_t b = 0; b < a.B; ++b) {
    for (int64_t ph = 0; ph < K; ++ph)
      for (int64_t j = ph; j < nb; j += K) {
        const size_t u = static_cast<size_t>(b * nb + j);
        for (int64_t p = plo[u]; p <= phi[u]; ++p)
          if (owner[static_cast<size_t>(b * D + p)] < 0) owner[static_cast<size_t>(b * D + p)] = j;
      }
    for (int64_t p = 0; p < D; ++p)
      if (owner[static_cast<size_t>(b * D + p)] < 0) owner[static_cast<size_t>(b * D + p)] = 0;
  }
  // A block accumulates one channel's gradient over its planes in a buffer (in
  // cache), then writes it out: streamed into the planes it owns, added into those
  // a block of an earlier phase wrote. Planes that no block writes are zeroed by
  // their owner (block 0) directly.
  auto flush = [&](const View<T, 5>& v, int64_t b, int64_t c, int64_t jb, T* buf) {
    const size_t u = static_cast<size_t>(b * nb + jb);
    const int64_t hw = v.size[3] * v.size[4];
    for (int64_t p = plo[u]; p <= phi[u]; ++p) {
      T* src = buf + (p - plo[u]) * hw;
      T* dst = v.ptr(b, c, p, 0, 0);
      if (owner[static_cast<size_t>(b * D + p)] == jb) {
        stream_copy(src, dst, hw);
      } else {
#pragma omp simd
        for (int64_t i = 0; i < hw; ++i) dst[i] += src[i];
      }
      std::fill(src, src + hw, T(0));
    }
    stream_fence();
  };
  auto zero_unwritten = [&](const View<T, 5>& v, int64_t b, int64_t jb) {
    const size_t u = static_cast<size_t>(b * nb + jb);
    const size_t plane = static_cast<size_t>(v.size[3] * v.size[4]);
    for (int64_t p = 0; p < D; ++p)
      if (owner[static_cast<size_t>(b * D + p)] == jb && (p < plo[u] || p > phi[u]))
        for (int64_t c = 0; c < v.size[1]; ++c)
          std::memset(v.ptr(b, c, p, 0, 0), 0, sizeof(T) * plane);
  };
  WorkPool<T> pool(a, true, num_threads);
  const View<const T, 5>& G = gr.g;
  auto block = [&](int64_t b, int64_t jb, Work<T>& wk) {
    const int64_t ix0 = jb * kBlockX;
    const size_t u = static_cast<size_t>(b * nb + jb);
    const int64_t p0 = plo[u], np = std::max<int64_t>(0, phi[u] - p0 + 1);
    const size_t nbuf = static_cast<size_t>(np * a.geo.H * a.geo.W);
    if (need_f) zero_unwritten(*gr.gfeat, b, jb);
    if (need_d) zero_unwritten(*gr.gden, b, jb);
    if (np == 0) return;  // no visible item
    if (wk.planes.size() < nbuf) wk.planes.assign(nbuf, T(0));  // flush() leaves it zero
    T* planes = wk.planes.data();
    wk.geo.build(a, b, ix0);
    const int64_t nbx = wk.geo.nbx;
    block_gate(a, b, wk);
    if (need_d) std::fill(wk.dot.begin(), wk.dot.begin() + nbx * n, T(0));
    T* gb = wk.blk.data();
    const bool g_lines = G.stride[4] == 1;
    const bool g_fill = !g_lines && G.stride[2] == 0 && G.stride[3] == 0 && G.stride[4] == 0;
    count_path(g_lines ? kBwdSeparableGLines : g_fill ? kBwdSeparableGFill : kBwdSeparableGStrided);
    for (int64_t c = 0; c < a.C; ++c) {
      // gb[j][iy][iz] = G[b, c, iz, iy, ix0 + j]
      if (g_lines) {  // lines along ix: NZ rows far apart per iy, prefetched ahead
        const T* g0 = G.ptr(b, c, 0, 0, ix0);
        for (int64_t iy = 0; iy < a.NY; ++iy) {
          if (iy + kAhead < a.NY)
            for (int64_t iz = 0; iz < a.NZ; ++iz)
              prefetch_run(g0 + iz * G.stride[2] + (iy + kAhead) * G.stride[3], nbx);
          transpose(g0 + iy * G.stride[3], G.stride[2], gb + iy * L, n, a.NZ, nbx);
        }
      } else if (g_fill) {
        std::fill(gb, gb + nbx * n, G(b, c, 0, 0, 0));
      } else {
        for (int64_t j = 0; j < nbx; ++j)
          for (int64_t iy = 0; iy < a.NY; ++iy)
            for (int64_t iz = 0; iz < a.NZ; ++iz) gb[(j * a.NY + iy) * L + iz] = G(b, c, iz, iy, ix0 + j);
      }
      for (int64_t j = 0; j < nbx; ++j) {
        if (!wk.geo.live(j)) continue;
        T* gj = gb + j * n;
        if (need_d) {  // dot += G s (s re-gathered from F)
          sample_column(a, a.feat, b, c, j, wk);
          T* dj = wk.dot.data() + j * n;
#pragma omp simd
          for (int64_t i = 0; i < n; ++i) dj[i] += gj[i] * wk.S[static_cast<size_t>(i)];
        }
        if (need_f) {
          const T* g = wk.gate.data() + j * n;
#pragma omp simd
          for (int64_t i = 0; i < n; ++i) gj[i] *= g[i];
          scatter_column(a, planes, p0, j, gj, wk);
        }
      }
      if (need_f) flush(*gr.gfeat, b, c, jb, planes);
    }
    if (need_d) {  // dden: the scatter of dot * sech^2 (the density sample taken again)
      for (int64_t j = 0; j < nbx; ++j) {
        if (!wk.geo.live(j)) continue;
        sample_column(a, *a.den, b, 0, j, wk);
        tanh_sech2_list(wk.S.data(), wk.s2.data(), n);
        T* dj = wk.dot.data() + j * n;
        const T* s2 = wk.s2.data();
#pragma omp simd
        for (int64_t i = 0; i < n; ++i) dj[i] *= s2[i];
        scatter_column(a, planes, p0, j, dj, wk);
      }
      flush(*gr.gden, b, 0, jb, planes);
    }
  };
  for (int64_t ph = 0; ph < K; ++ph) {
    const int64_t per_b = (nb - ph + K - 1) / K;  // blocks ph, ph + K, ... of each batch item
    parallel_for_dynamic(
        a.B * per_b, num_threads, [&]() -> Work<T>& { return pool.get(); },
        [&](int64_t task, Work<T>& wk) {
          maybe_fail(task);
          block(task / per_b, ph + (task % per_b) * K, wk);
        });
  }
}

#define MONONERD_SEPARABLE(T)                                                            \
  template bool separable_forward_applies<T>(const Args<T>&, const View<T, 5>&);        \
  template bool separable_backward_applies<T>(const Args<T>&, const Grads<T>&);         \
  template void forward_separable<T>(const Args<T>&, const View<T, 5>&, int);           \
  template void backward_separable<T>(const Args<T>&, const Grads<T>&, int);
MONONERD_SEPARABLE(float)
MONONERD_SEPARABLE(double)
#undef MONONERD_SEPARABLE

}  // namespace frustum_sampling
}  // namespace mononerd
