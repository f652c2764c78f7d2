// CPU backward of the fused frustum sampling ops (frustum_sampling.h: the math;
// kernel_cpu.h: layouts and work split): a deterministic scatter, one task per
// slab of kSlab planes of the gradients, each adding its terms in the global
// item order.
#include <pybind11/numpy.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "common/array.h"
#include "common/memory.h"
#include "common/parallel.h"
#include "common/prefetch.h"
#include "common/transpose.h"
#include "frustum_sampling/frustum_sampling.h"
#include "frustum_sampling/kernel_cpu.h"

namespace mononerd {
namespace frustum_sampling {
namespace {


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
  std::vector<int64_t> dhw;                    // [cap][3]: corner 0's (d0, h0, w0)
  int64_t b = 0;                               // the batch item of every item of the tile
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
    dhw.resize(3 * s);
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
  std::vector<T> gv;          // [C]
  Box fbox, dfbox;                 // channel-strided F and dF: the tile's boxes (box pass)
  std::vector<T> fbox_buf, dfbox_buf;  // their channels-last copies [cells][C]
  BwdWork(int64_t cap, int64_t nx, int64_t C)
      : tile(cap, C), rows(nx), gv(static_cast<size_t>(C)) {}
};

template <typename T>
struct Backward {
  typedef T V8 __attribute__((vector_size(8 * sizeof(T))));  // one value per corner

  const Args<T>& a;
  const Grads<T>& gr;
  CornerOffsets cof, cog, cod;
  // How a tile's gradients are formed (both passes read G from gbuf [n][C],
  // gathered once per tile): vector loops over C, item by item (vector_pass),
  // reading F and adding dF in place where they have unit channel stride (or C = 1)
  // and through the tile's channels-last boxes of them where they are
  // channel-strided (box_pass); a tile whose box would be large compared to its
  // items (sparse) runs channel by channel instead (channel_pass), with no
  // temporary beyond the tile's lists.

  Backward(const Args<T>& args, const Grads<T>& grads)
      : a(args),
        gr(grads),
        cof(args.feat.stride[2], args.feat.stride[3], args.feat.stride[4]),
        cog(grads.gfeat ? grads.gfeat->stride[2] : 0, grads.gfeat ? grads.gfeat->stride[3] : 0,
            grads.gfeat ? grads.gfeat->stride[4] : 0),
        cod(grads.gden ? grads.gden->stride[2] : 0, grads.gden ? grads.gden->stride[3] : 0,
            grads.gden ? grads.gden->stride[4] : 0) {}

  // Append an item if it has a corner in [lo, hi).
  MONONERD_ALWAYS_INLINE void add(BwdTile<T>& t, int64_t b, const Corners& s, int64_t goff,
                                  int64_t lo, int64_t hi) const {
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
    t.dhw[3 * i] = s.d0, t.dhw[3 * i + 1] = s.h0, t.dhw[3 * i + 2] = s.w0;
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
      count_path(kBwdGatherRows);
      for (int64_t i = 0; i < n; ++i) {
        const T* gp = gr.g.data + t.goff[static_cast<size_t>(i)];
        std::copy(gp, gp + C, gb + i * C);
      }
      return;
    }
    if (gsc == 0) {
      count_path(kBwdGatherFill);
      for (int64_t i = 0; i < n; ++i)
        std::fill(gb + i * C, gb + (i + 1) * C, gr.g.data[t.goff[static_cast<size_t>(i)]]);
      return;
    }
    const int64_t gx = gr.g.stride[4];
    count_path(gx == 1 ? kBwdGatherTranspose : kBwdGatherStrided);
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

  // Where the vector pass reads F or adds dF: unit channel stride (channels-last
  // arrays, or a tile's box of a channel-strided one), corner k of item i at
  // data + base[i] + off.o[k] (corner 0 may be outside: the offsets are integers).
  template <typename P>
  struct Site {
    P* data;
    const int64_t* base;
    CornerOffsets off;
  };

  // Item by item over gbuf, vector loops over C. kGrad: the feature gradient, per
  // corner in the slab dF[corner k] += w_k G gate (into g). kDot: dot_i =
  // sum_k w_k (sum_c G_c F_c[corner k]) over the in-bounds corners, re-gathered
  // from f (a vector reduction over C per corner).
  template <bool kGrad, bool kDot>
  void vector_pass(BwdTile<T>& t, T* gv, const Site<const T>& f, const Site<T>& g) const {
    const int64_t C = a.C;
    for (int64_t i = 0; i < t.n; ++i) {
      const size_t u = static_cast<size_t>(i);
      const T* gp = t.gbuf.data() + i * C;
      const T* wi = t.w.data() + 8 * i;
      if (kGrad) {
        const T gate = t.gate[u];
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) gv[c] = gp[c] * gate;
        const unsigned m = t.slab_mask[u];
        T* dst = g.data + g.base[u];
        for (int k = 0; k < 8; ++k) {
          if (!(m >> k & 1u)) continue;
          const T wk = wi[k];
          T* q = dst + g.off.o[k];
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) q[c] += wk * gv[c];
        }
      }
      if (kDot) {
        const unsigned m = t.mask[u];
        const T* src = f.data + f.base[u];
        T dot = T(0);
        for (int k = 0; k < 8; ++k) {
          if (!(m >> k & 1u)) continue;
          const T* fk = src + f.off.o[k];
          T dk = T(0);
#pragma omp simd reduction(+ : dk)
          for (int64_t c = 0; c < C; ++c) dk += gp[c] * fk[c];
          dot += wi[k] * dk;
        }
        t.dot[u] = dot;
      }
    }
  }

  // Channel-strided F (for the dot) or dF: the vector pass on the tile's boxes of
  // them, copied in (F) / accumulated and added out (dF) channels-last. False
  // (nothing done) when a box is large compared to the tile (sparse items).
  bool box_pass(BwdWork<T>& wk, bool need_f, bool need_d) const {
    BwdTile<T>& t = wk.tile;
    const int64_t C = a.C, n = t.n;
    const bool f_box = need_d && C > 1 && a.feat.stride[1] != 1;
    const bool g_box = need_f && C > 1 && gr.gfeat->stride[1] != 1;
    wk.fbox.clear();
    wk.dfbox.clear();
    for (int64_t i = 0; i < n; ++i) {
      const int64_t* q = t.dhw.data() + 3 * i;
      if (f_box) wk.fbox.extend(q[0], q[1], q[2], t.mask[static_cast<size_t>(i)]);
      if (g_box) wk.dfbox.extend(q[0], q[1], q[2], t.slab_mask[static_cast<size_t>(i)]);
    }
    if (!wk.fbox.worth_copying(n) || !wk.dfbox.worth_copying(n)) return false;
    Site<const T> f{a.feat.data, t.fb.data(), cof};
    Site<T> g{need_f ? gr.gfeat->data : nullptr, t.gfb.data(), cog};
    if (f_box) {
      wk.fbox_buf.resize(static_cast<size_t>(wk.fbox.cells() * C));
      load_box(a.feat, t.b, wk.fbox, wk.fbox_buf.data());
      wk.fbox.rebase(t.dhw.data(), n, C, t.fb.data());
      f = Site<const T>{wk.fbox_buf.data(), t.fb.data(), wk.fbox.offsets(C)};
    }
    if (g_box) {
      wk.dfbox_buf.assign(static_cast<size_t>(wk.dfbox.cells() * C), T(0));
      wk.dfbox.rebase(t.dhw.data(), n, C, t.gfb.data());
      g = Site<T>{wk.dfbox_buf.data(), t.gfb.data(), wk.dfbox.offsets(C)};
    }
    if (need_f && need_d)
      vector_pass<true, true>(t, wk.gv.data(), f, g);
    else if (need_f)
      vector_pass<true, false>(t, wk.gv.data(), f, g);
    else
      vector_pass<false, true>(t, wk.gv.data(), f, g);
    if (g_box) add_box(wk.dfbox_buf.data(), wk.dfbox, *gr.gfeat, t.b);
    count_path(need_f ? (need_d ? kBwdVectorGradDot : kBwdVectorGrad) : kBwdVectorDot);
    if (f_box || g_box) count_path(kBwdBox);
    return true;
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
    if ((need_f || need_d) && box_pass(wk, need_f, need_d)) {
      // done: vector loops over C (channel-strided arrays through the tile's boxes)
    } else if (need_f && need_d) {
      count_path(kBwdChannelGradDot);
      channel_pass<true, true>(t);
    } else if (need_f) {
      count_path(kBwdChannelGrad);
      channel_pass<false, true>(t);
    } else if (need_d) {
      count_path(kBwdChannelDot);
      channel_pass<true, false>(t);
    }
    if (need_d) density_grad(t);
    t.n = 0;
  }

  void begin(BwdWork<T>& wk, int64_t b, int64_t lo, int64_t hi) const {
    if (gr.gfeat) zero_planes(*gr.gfeat, b, lo, hi);
    if (gr.gden) zero_planes(*gr.gden, b, lo, hi);
    wk.tile.n = 0;
    wk.tile.b = b;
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
  if (separable_backward_applies(a, grads)) {
    count_path(kBwdSeparable);
    backward_separable(a, grads, num_threads);
    return;
  }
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

template <typename T>
void backward_typed(const py::array& features, const std::optional<py::array>& density,
                    const py::array& mats, const std::optional<py::array>& points,
                    const Sampling& sampling, const py::array& g_out,
                    const std::optional<py::array>& grad_features,
                    const std::optional<py::array>& grad_density, int num_threads) {
  const Args<T> a = make_args<T>(features, density, mats, points, sampling);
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

}  // namespace

void backward(const py::array& features, const std::optional<py::array>& density,
              const py::array& mats, const std::optional<py::array>& points,
              const Sampling& sampling, const py::array& g_out,
              const std::optional<py::array>& grad_features,
              const std::optional<py::array>& grad_density, int num_threads) {
  const bool f64 = features.dtype().is(py::dtype::of<double>());
  (f64 ? backward_typed<double> : backward_typed<float>)(
      features, density, mats, points, sampling, g_out, grad_features, grad_density,
      num_threads);
}

}  // namespace frustum_sampling
}  // namespace mononerd
