// CPU forward of the fused frustum sampling ops (frustum_sampling.h: the math;
// kernel_cpu.h: layouts and work split). A task turns a tile of items into flat
// lists (corner bases, weights, density sample, output slot), then runs tight
// loops over the lists in the layout path chosen once per call (ForwardPath).
#include <pybind11/numpy.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#include "common/array.h"
#include "common/memory.h"
#include "common/parallel.h"
#include "common/transpose.h"
#include "frustum_sampling/frustum_sampling.h"
#include "frustum_sampling/kernel_cpu.h"

#if defined(__AVX__)
#include <immintrin.h>
#endif

namespace mononerd {
namespace frustum_sampling {
namespace {

constexpr int64_t kTileX = 16;             // grid tile, voxels along x, y, z
constexpr int64_t kTileY = 16;
constexpr int64_t kTileZ = 8;
constexpr int64_t kPointChunk = 1024;      // points per task

// One tile of items, split by how many of their corners are inside the frustum.
template <typename T>
struct FwdTile {
  int64_t cap = 0, nfull = 0, npart = 0, nzero = 0;
  std::vector<int64_t> fb_full, out_full, fb_part, out_part, out_zero;
  std::vector<int32_t> dhw_full, dhw_part;                   // (d0, h0, w0) per item
  std::vector<T> w_full, w_part, gate_full, gate_part, tmp;  // weights: SoA, [8][cap]
  std::vector<unsigned char> mask_part;
  Box box;  // bounding box of the corners used (kept with track_box)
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
    box.clear();
  }
  // Start a run of items whose outputs follow each other (stride out.stride[4]).
  void begin_run(int64_t out_off) {
    run_out[static_cast<size_t>(nrun)] = out_off;
    run_slot[static_cast<size_t>(nrun)] = nslot;
    run_len[static_cast<size_t>(nrun)] = 0;
    ++nrun;
  }

  // Item with corners s (valid or not) whose output sits at out_off.
  MONONERD_ALWAYS_INLINE void add(const Args<T>& a, int64_t b, bool valid, const Corners& s,
                                  int64_t out_off) {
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
    if (track_box) box.extend(s.d0, s.h0, s.w0, s.mask);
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
bool forward_tile_box(const Args<T>& a, FwdTile<T>& t, int64_t b, std::vector<T>& buf,
                      T* sbuf, bool gated) {
  const int64_t C = a.C;
  const int64_t used = t.nfull + t.npart;
  if (used == 0) {
    forward_tile_cl<T, true>(C, a.feat.data, t, CornerOffsets(0, 0, 0), sbuf, gated);
    return true;
  }
  if (!t.box.worth_copying(used)) return false;
  buf.resize(static_cast<size_t>(t.box.cells() * C));
  load_box(a.feat, b, t.box, buf.data());
  t.box.rebase(t.dhw_full.data(), t.nfull, C, t.fb_full.data());
  t.box.rebase(t.dhw_part.data(), t.npart, C, t.fb_part.data());
  forward_tile_cl<T, true>(C, buf.data(), t, t.box.offsets(C), sbuf, gated);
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

// How the tiles of one call are computed and written: chosen once per call from
// the layouts of the features and the output.
enum class ForwardPath {
  kChannelsLastRows,       // channels-last features, NDHWC output: staged, rows streamed out
  kChannelsLastDirect,     // channels-last features, unit channel stride output: in place
  kChannelsLastToStrided,  // channels-last features, channel-strided output: staged, transposed
  kChannelStrided,         // channel-strided features, C > 1: per tile, the box copy (or
                           // plane by plane where the tile is sparse)
  kOneChannel,             // C = 1: plane by plane
};

template <typename T>
ForwardPath forward_path(const Args<T>& a, const View<T, 5>& out) {
  if (a.C == 1) return ForwardPath::kOneChannel;
  if (a.feat.stride[1] != 1) return ForwardPath::kChannelStrided;
  if (out.stride[1] != 1) return ForwardPath::kChannelsLastToStrided;
  return out.stride[4] == a.C ? ForwardPath::kChannelsLastRows : ForwardPath::kChannelsLastDirect;
}

// Fill tile t with the items of forward task `task`; returns their batch item.
template <typename T>
int64_t collect_tile(const Args<T>& a, const FwdTiling& f, int64_t task, const View<T, 5>& out,
                     FwdTile<T>& t, RowBuffer& rb) {
  Corners s;
  if (a.pts) {
    const int64_t b = task / f.nbx;
    const int64_t n0 = (task % f.nbx) * f.tx, n1 = std::min(a.NX, n0 + f.tx);
    t.begin_run(item_offset(out, b, 0, 0, n0));
    for (int64_t n = n0; n < n1; ++n) {
      const bool ok = a.point_corners(b, n, &s);
      t.add(a, b, ok, s, item_offset(out, b, 0, 0, n));
    }
    return b;
  }
  int64_t r = task;
  const int64_t bx = r % f.nbx;
  r /= f.nbx;
  const int64_t by = r % f.nby;
  r /= f.nby;
  const int64_t bz = r % f.nbz;
  const int64_t b = r / f.nbz;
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
  return b;
}

template <typename T>
void forward_impl(const Args<T>& a, const View<T, 5>& out, int num_threads) {
  if (separable_forward_applies(a, out)) {
    count_path(kFwdSeparable);
    forward_separable(a, out, num_threads);
    return;
  }
  const View<const T, 5>& F = a.feat;
  const CornerOffsets co(F.stride[2], F.stride[3], F.stride[4]);
  const int64_t C = a.C, osc = out.stride[1], osx = out.stride[4];
  const bool gated = a.den.has_value();
  const FwdTiling f = fwd_tiling(a);
  const ForwardPath path = forward_path(a, out);
  struct State {  // per-thread buffers
    FwdTile<T> t;
    RowBuffer rb;
    std::vector<T> box, obuf;
  };
  auto tile = [&](int64_t task, State& st) {
    FwdTile<T>& t = st.t;
    T* obuf = st.obuf.data();
    t.clear();
    t.track_box = path == ForwardPath::kChannelStrided;
    const int64_t b = collect_tile(a, f, task, out, t, st.rb);
    t.finish(gated);
    if (t.nfull + t.npart == 0) count_path(kFwdEmptyTile);
    switch (path) {
      case ForwardPath::kChannelsLastRows:
        count_path(kFwdChannelsLastRows);
        forward_tile_cl<T, true>(C, F.data, t, co, obuf, gated);
        write_runs_cl(C, t, obuf, out.data);
        break;
      case ForwardPath::kChannelsLastDirect:
        count_path(kFwdChannelsLastDirect);
        forward_tile_cl<T, false>(C, F.data, t, co, out.data, gated);
        break;
      case ForwardPath::kChannelsLastToStrided:
        count_path(kFwdChannelsLastToStrided);
        forward_tile_cl<T, true>(C, F.data, t, co, obuf, gated);
        write_runs_t(C, t, obuf, out.data, osc, osx);
        break;
      case ForwardPath::kChannelStrided:
        if (forward_tile_box(a, t, b, st.box, obuf, gated)) {
          count_path(kFwdBox);
          write_runs_t(C, t, obuf, out.data, osc, osx);
          break;
        }
        count_path(kFwdSparseTile);  // plane by plane
        forward_tile_planes(a, t, co, obuf, gated);
        write_runs(C, t, obuf, out.data, osc, osx);
        break;
      case ForwardPath::kOneChannel:
        count_path(kFwdOneChannel);
        forward_tile_planes(a, t, co, obuf, gated);
        write_runs(C, t, obuf, out.data, osc, osx);
        break;
    }
    stream_fence();  // order the non-temporal stores before the task ends
  };
  // Dynamic schedule: tiles differ a lot in how many points are visible. Each
  // output element is still written by exactly one task with fixed arithmetic.
  parallel_for_dynamic(
      f.tasks, num_threads,
      [&] {
        return State{FwdTile<T>(f.cap), RowBuffer(f.tx), {},
                     std::vector<T>(static_cast<size_t>(f.cap * C))};
      },
      [&](int64_t k, State& st) {
        maybe_fail(k);
        tile(k, st);
      });
}

template <typename T>
void forward_typed(const py::array& features, const std::optional<py::array>& density,
                   const py::array& mats, const std::optional<py::array>& points,
                   const Sampling& sampling, const py::array& out, int num_threads) {
  const Args<T> a = make_args<T>(features, density, mats, points, sampling);
  auto ov = view<T, 5>(out, "out", true);
  check_shape(ov, {a.B, a.C, a.NZ, a.NY, a.NX}, "out");
  py::gil_scoped_release release;
  if (dense_nc(ov) || dense_cl(ov)) advise_huge_pages(ov);
  forward_impl<T>(a, ov, num_threads);
}

}  // namespace

void forward(const py::array& features, const std::optional<py::array>& density,
             const py::array& mats, const std::optional<py::array>& points,
             const Sampling& sampling, const py::array& out, int num_threads) {
  const bool f64 = features.dtype().is(py::dtype::of<double>());
  (f64 ? forward_typed<double> : forward_typed<float>)(features, density, mats, points,
                                                       sampling, out, num_threads);
}

}  // namespace frustum_sampling
}  // namespace mononerd
