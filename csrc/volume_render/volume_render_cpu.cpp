// CPU kernels of the fused volume rendering op; the math is in volume_render.h.
//
// Work split: one task per image row (b, h). The forward marches groups of
// simd::kLanes pixels with their state in registers, in blocks of planes
// swept across the row (forward_impl); the backward works on tiles of kTile pixels along W, with the per-pixel state in
// L1 and inner loops over unit-stride memory (auto-vectorised with `omp simd`).
#include "volume_render/volume_render.h"

#include <pybind11/numpy.h>

#include <algorithm>
#include <limits>
#include <optional>
#include <string>
#include <type_traits>
#include <vector>

#include "common/array.h"
#include "common/parallel.h"
#include "common/prefetch.h"
#include "common/vmath.h"

namespace mononerd {
namespace volume_render {
namespace {

constexpr int64_t kTile = 320;    // backward: pixels per tile (one KITTI feature row)
constexpr int64_t kPrefetch = 6;  // backward: planes ahead

// sigma(s) and d sigma / ds for the SDF mode (Laplace CDF, Eq. 3/4), for a
// scalar or a simd vector V of samples.
template <typename V>
struct Laplace {
  V sigma, dsigma_ds;
};

template <typename V, typename S>
inline Laplace<V> laplace_density(V s, S inv_beta) {
  const V a = s > S(0) ? -s : s;  // -|s|
  const V e = vmath::exp_nonpos(a * inv_beta);
  const V ce = (S(0.5) * inv_beta) * e;  // the same rounding as laplace_sigma
  const V sigma = s > S(0) ? ce : inv_beta - ce;
  return {sigma, -inv_beta * ce};
}

// d sigma / d beta at the sdf s, in double for either kernel type: s and beta are
// exact in double and inv_beta = 1 / beta is rounded there, so that every factor of
// the beta term (exp(-|s| / beta) included) is accurate far below float rounding,
// whatever the compiler contracts. In float, rounding the exp's argument alone gives
// exp a relative error of up to |s| / beta units of float roundoff, exp underflows to 0
// for |s| / beta > 87.3 (vmath returns no subnormals), and 1 / beta rounded to float
// shifts every term the same way. dL/dbeta, a sum of terms of both signs, magnifies
// the first and the last; the second drops whole terms, which can be all of a small
// dL/dbeta (it came out 0).
// sigma = g(s/beta)/beta  =>  d sigma / d beta = -(sigma + s dsigma/ds) / beta, which
// for s > 0 is -(ce / beta) (1 - s / beta): factored, its only cancellation near
// s = beta is in 1 - s / beta, whose error there is that of s * inv_beta in double
// (the subtraction is exact); for s <= 0 it is
// -(1/beta - ce (1 + s / beta)) / beta, a sum of terms >= 0 (ce <= 1 / (2 beta)).
inline double laplace_dsigma_dbeta(double s, double inv_beta) {
  const double a = s > 0.0 ? -s : s;  // -|s|
  const double ce = (0.5 * inv_beta) * vmath::exp_nonpos(a * inv_beta);
  const double inner =
      s > 0.0 ? ce * (1.0 - s * inv_beta) : inv_beta - ce * (1.0 + s * inv_beta);
  return -inner * inv_beta;
}

// sigma(s) alone for a simd vector of samples, as laplace_density computes it:
// the sign bit of s picks the branch (both agree at s = 0).
template <typename V, typename S>
inline V laplace_sigma(V s, S inv_beta) {
  using I = typename vmath::Lane<V>::I;
  const I sign = simd::splat_int<S>(std::numeric_limits<simd::Int<S>>::min());
  const V neg_abs = vmath::bit_cast<V>(vmath::bit_cast<I>(s) | sign);  // -|s|
  const V ce = (S(0.5) * inv_beta) * vmath::exp_nonpos(neg_abs * inv_beta);
  return simd::select_sign(s, inv_beta - ce, ce);
}

// exp and expm1 of -tau or -P. In SDF mode sigma >= 0 by construction, so the
// argument is <= 0 and the cheaper non-positive variant applies; a density
// given by the caller may be negative (invalid but propagated like the
// reference does), so it takes the general one.
template <bool kNonPos, typename V>
inline vmath::ExpPair<V> attenuation(V x) {
  if constexpr (kNonPos) {
    return vmath::exp_pair_nonpos(x);
  } else {
    return vmath::exp_pair(x);
  }
}

template <typename T>
struct Inputs {
  std::optional<View<const T, 5>> values;
  View<const T, 4> field;
  int mode;
  T beta;
  View<const T, 2> t;
  View<const T, 3> ray_norm;
  View<const T, 1> bg_value;
  View<const T, 1> bg_depth;
  int64_t B, K, D, H, W;
};

template <typename T>
Inputs<T> make_inputs(const std::optional<py::array>& values, const py::array& field, int mode,
                      double beta, const py::array& t, const py::array& ray_norm,
                      const py::array& bg_value, const py::array& bg_depth) {
  Inputs<T> in;
  in.field = view<const T, 4>(field, "field");
  in.B = in.field.size[0];
  in.D = in.field.size[1];
  in.H = in.field.size[2];
  in.W = in.field.size[3];
  in.K = 0;
  if (values) {
    in.values = view<const T, 5>(*values, "values");
    in.K = in.values->size[1];
    check_dim(*in.values, 0, in.B, "values");
    check_dim(*in.values, 2, in.D, "values");
    check_dim(*in.values, 3, in.H, "values");
    check_dim(*in.values, 4, in.W, "values");
  }
  if (mode != kSdf && mode != kDensity) throw std::invalid_argument("mode: expected 0 or 1");
  in.mode = mode;
  in.beta = static_cast<T>(beta);
  if (mode == kSdf && !(in.beta >= static_cast<T>(BetaMin<T>::value)))
    throw std::invalid_argument(std::string("beta: must be >= ") +
                                (std::is_same_v<T, float> ? "1e-18 for float32"
                                                          : "1e-150 for float64") +
                                " (SDF mode)");
  in.t = view<const T, 2>(t, "t");
  check_dim(in.t, 0, in.B, "t");
  check_dim(in.t, 1, in.D + 1, "t");
  in.ray_norm = view<const T, 3>(ray_norm, "ray_norm");
  check_dim(in.ray_norm, 0, in.B, "ray_norm");
  check_dim(in.ray_norm, 1, in.H, "ray_norm");
  check_dim(in.ray_norm, 2, in.W, "ray_norm");
  in.bg_value = view<const T, 1>(bg_value, "bg_value");
  check_dim(in.bg_value, 0, in.K, "bg_value");
  in.bg_depth = view<const T, 1>(bg_depth, "bg_depth");
  check_dim(in.bg_depth, 0, in.B, "bg_depth");
  const bool unit_w = in.field.stride[3] == 1 && in.ray_norm.stride[2] == 1 &&
                      (!in.values || in.values->stride[4] == 1 || in.W == 1);
  if (!unit_w && in.W > 1) throw std::invalid_argument("inputs: the W axis must have unit stride");
  return in;
}

template <typename T, typename V>
void check_out(const V& v, const std::vector<int64_t>& shape, const char* name) {
  for (size_t d = 0; d < shape.size(); ++d) check_dim(v, static_cast<int>(d), shape[d], name);
  if (shape.back() > 1 && v.stride[shape.size() - 1] != 1)
    throw std::invalid_argument(std::string(name) + ": the W axis must have unit stride");
}

// Forward outputs of one launch.
template <typename T>
struct Outputs {
  View<T, 4>* values;   // [B, K, H, W], null when K == 0
  View<T, 3> depth, opacity;
  View<T, 4>* weights;  // [B, D, H, W], null unless requested
  View<int32_t, 3> kstop;
  View<double, 3> pstop;
};

// Per-plane constants of batch item b: -(t_{k+1} - t_k) and (t_k + t_{k+1}) / 2.
template <typename T>
struct Planes {
  std::vector<T> neg_dt, mid;
  Planes(const Inputs<T>& in, int64_t b)
      : neg_dt(static_cast<size_t>(in.D)), mid(static_cast<size_t>(in.D)) {
    for (int64_t d = 0; d < in.D; ++d) {
      const T t0 = in.t(b, d), t1 = in.t(b, d + 1);
      neg_dt[static_cast<size_t>(d)] = -(t1 - t0);
      mid[static_cast<size_t>(d)] = T(0.5) * (t0 + t1);
    }
  }
};

// The forward marches groups of simd::kLanes adjacent pixels with their ray
// state in simd registers, and takes the planes in blocks of kBlock:
//
// - A row is swept block by block: every group of the row advances through
//   the block's planes before any goes on to the next block, and the state
//   of each group waits in L1 in between (GroupState; ~13 KB a row). The
//   memory of a block is then kBlock x (K + 1) runs along the row, which the
//   hardware prefetchers follow; marching one group through all D planes at
//   a time instead touches D x (K + 1) runs, each a few bytes per step. The
//   sweep measured 1.1x faster with warm caches and 1.3-1.7x when the inputs
//   come from DRAM (AVX2 and AVX-512 builds, 2 threads, KITTI size).
// - Within a block (march_block), pass 1 computes -tau = -sigma (t_{k+1} -
//   t_k) ray_norm of all its planes, which does not depend on the ray state;
//   pass 2 marches through them: exp(-tau) and expm1(-tau) from one range
//   reduction, w = T (-expm1(-tau)), T <- T exp(-tau), and the compensated
//   sum P + Pc of tau while the ray is live (P <= CUTOFF so far); P and Pc
//   then freeze at P_kstop, and kstop counts the live planes. Splitting the
//   two exps of a sample into separate passes shortens the dependency chain
//   each loop iteration carries, so that more iterations overlap in the
//   out-of-order window (one fused loop per plane ran 1.3x slower).
// - A group whose rays are all opaque (T == 0 in every lane: the
//   log-transmittance passed the cutoff, so kstop is set) skips the rest of
//   the planes: their weights are exactly 0.
constexpr int kBlock = 8;

// The ray state of one group between blocks (the value sums live apart).
template <typename T>
struct GroupState {
  simd::Vec<T> P, Pc;     // compensated log-transmittance, frozen at kstop
  simd::Vec<T> op, dep;   // sums of w and of w * mid
  simd::Vec<T> Tr;        // transmittance
  simd::Mask<T> live;     // all ones while P <= CUTOFF
  simd::Mask<T> kst;      // live planes so far: kstop at the end
  simd::Mask<T> neg;      // a negative density was seen (density mode; invalid input)

  static GroupState start() {
    GroupState s;
    s.P = s.Pc = s.op = s.dep = simd::Vec<T>{};
    s.Tr = simd::splat<T>(1);
    s.live = simd::splat_int<T>(-1);
    s.kst = simd::Mask<T>{};
    s.neg = simd::Mask<T>{};
    return s;
  }
};

// Planes d0 .. d0 + nb - 1 of the group of n <= kLanes pixels of row (b, h)
// at column w0. nb is an int, or a compile-time constant for full blocks
// (whose loops then unroll). kK: the number of value channels when known at
// compile time (their sums then stay in registers), -1 otherwise; acc_g: the
// group's K value sums.
template <typename T, bool kSdfMode, int kK, bool kFull, typename NB>
inline void march_block(const Inputs<T>& in, const Outputs<T>& out, const Planes<T>& planes,
                        int64_t b, int64_t h, int64_t w0, int n, int64_t d0, NB nb,
                        GroupState<T>& state, simd::Vec<T>* acc_g) {
  using V = simd::Vec<T>;
  using M = simd::Mask<T>;
  const int64_t K = kK >= 0 ? kK : in.K;
  const T inv_beta = kSdfMode ? T(1) / in.beta : T(0);
  const T cutoff = static_cast<T>(Cutoff<T>::value);
  constexpr int64_t kAhead = 128 / sizeof(T);  // two cache lines

  const int64_t fd = in.field.stride[1];
  const int64_t vc = in.values ? in.values->stride[1] : 0;
  const int64_t vd = in.values ? in.values->stride[2] : 0;
  const int64_t wd = out.weights ? out.weights->stride[1] : 0;
  const T* f = in.field.ptr(b, d0, h, w0);
  const T* v0 = in.values ? in.values->ptr(b, 0, d0, h, w0) : nullptr;
  T* wp = out.weights ? out.weights->ptr(b, d0, h, w0) : nullptr;
  const V rn = simd::load_n<kFull>(in.ray_norm.ptr(b, h, w0), n);

  GroupState<T> s = state;  // in registers for the block
  V local_acc[kK > 0 ? kK : 1];
  V* acc = kK > 0 ? local_acc : acc_g;
  if constexpr (kK > 0) {
    for (int c = 0; c < kK; ++c) acc[c] = acc_g[c];
  }
  V ntau[kBlock];
  for (int j = 0; j < nb; ++j) {  // pass 1: -tau
    const T* fj = f + j * fd;
    // Two cache lines ahead on each run, into L2 (2x at the KITTI size).
    __builtin_prefetch(fj + kAhead, 0, 2);
    const V sdf_or_density = simd::load_n<kFull>(fj, n);
    V sigma;
    if constexpr (kSdfMode) {
      sigma = laplace_sigma(sdf_or_density, inv_beta);
    } else {
      sigma = sdf_or_density;
      s.neg |= sigma < T(0);  // lanes past n hold 0
    }
    ntau[j] = sigma * (planes.neg_dt[static_cast<size_t>(d0 + j)] * rn);
  }
  for (int j = 0; j < nb; ++j) {  // pass 2: the march
    const T* vj = v0 + j * vd;
    for (int64_t c = 0; c < K; ++c) __builtin_prefetch(vj + c * vc + kAhead, 0, 2);
    const auto ex = attenuation<kSdfMode>(ntau[j]);  // exp(-tau), expm1(-tau)
    const V nw = s.Tr * ex.expm1;                    // -w
    if (wp) simd::store_n<kFull>(wp + j * wd, -nw, n);
    s.op -= nw;
    s.dep -= nw * planes.mid[static_cast<size_t>(d0 + j)];
    for (int64_t c = 0; c < K; ++c) acc[c] -= nw * simd::load_n<kFull>(vj + c * vc, n);
    // TwoSum: Pn + err == P + tau exactly; the errors are summed apart.
    const V Pn = s.P - ntau[j];
    const V bb = Pn - s.P;
    const V err = (s.P - (Pn - bb)) - (ntau[j] + bb);
    // A NaN tau (a NaN sdf or density) stops the ray here as the cutoff does: P
    // freezes at the finite P_k, which the backward replays from (see below).
    s.live &= Pn <= cutoff;
    s.kst -= s.live;
    s.P -= vmath::bit_cast<V>(vmath::bit_cast<M>(ntau[j]) & s.live);  // Pn while live
    s.Pc += vmath::bit_cast<V>(vmath::bit_cast<M>(err) & s.live);
    s.Tr *= ex.exp;  // flushes to 0 below the smallest normal (FTZ)
  }
  state = s;
  if constexpr (kK > 0) {
    for (int c = 0; c < kK; ++c) acc_g[c] = acc[c];
  }
}

// The per-pixel outputs of a group once all its planes are done.
template <typename T, int kK, bool kFull>
void finish_group(const Inputs<T>& in, const Outputs<T>& out, int64_t b, int64_t h, int64_t w0,
                  int n, const GroupState<T>& s, const simd::Vec<T>* acc_g) {
  using V = simd::Vec<T>;
  const int64_t K = kK >= 0 ? kK : in.K;
  const V rest = T(1) - s.op;
  simd::store_n<kFull>(out.depth.ptr(b, h, w0), s.dep + rest * in.bg_depth(b), n);
  simd::store_n<kFull>(out.opacity.ptr(b, h, w0), s.op, n);
  for (int64_t c = 0; c < K; ++c)
    simd::store_n<kFull>(out.values->ptr(b, c, h, w0), acc_g[c] + rest * in.bg_value(c), n);
  int32_t* ks = out.kstop.ptr(b, h, w0);
  double* ps = out.pstop.ptr(b, h, w0);
  for (int i = 0; i < n; ++i) {
    ks[i] = static_cast<int32_t>(s.kst[i]);
    ps[i] = static_cast<double>(s.P[i]) + static_cast<double>(s.Pc[i]);
  }
}

// One block of planes for group g of a row: the full/partial group and block
// variants, or zero weights once the group is opaque.
template <typename T, bool kSdfMode, int kK>
void block_of_group(const Inputs<T>& in, const Outputs<T>& out, const Planes<T>& planes,
                    int64_t b, int64_t h, int64_t g, int64_t d0, GroupState<T>& state,
                    simd::Vec<T>* acc_g) {
  constexpr int N = simd::kLanes<T>;
  const int64_t w0 = g * N;
  const int n = static_cast<int>(std::min<int64_t>(N, in.W - w0));
  const int nb = static_cast<int>(std::min<int64_t>(kBlock, in.D - d0));
  if (!simd::any(state.Tr != T(0))) {
    for (int j = 0; out.weights && j < nb; ++j) {
      T* wp = out.weights->ptr(b, d0 + j, h, w0);
      std::fill(wp, wp + n, T(0));
    }
    if constexpr (!kSdfMode) {  // the check of the density still sees every sample
      for (int j = 0; j < nb; ++j)
        state.neg |= simd::load_n<false>(in.field.ptr(b, d0 + j, h, w0), n) < T(0);
    }
    return;
  }
  if (n < N) {
    march_block<T, kSdfMode, kK, false>(in, out, planes, b, h, w0, n, d0, nb, state, acc_g);
  } else if (nb < kBlock) {
    march_block<T, kSdfMode, kK, true>(in, out, planes, b, h, w0, n, d0, nb, state, acc_g);
  } else {
    march_block<T, kSdfMode, kK, true>(in, out, planes, b, h, w0, n, d0,
                                       std::integral_constant<int, kBlock>{}, state, acc_g);
  }
}

// Returns whether a density (density mode) was negative: the caller raises.
template <typename T, bool kSdfMode, int kK>
bool forward_impl(const Inputs<T>& in, const Outputs<T>& out, int num_threads) {
  using V = simd::Vec<T>;
  constexpr int N = simd::kLanes<T>;
  const int64_t G = (in.W + N - 1) / N;        // groups per row
  const int64_t Ka = std::max<int64_t>(in.K, 1);  // value sums per group (storage)
  std::vector<char> negative_rows(static_cast<size_t>(in.B * in.H), 0);
  parallel_for(in.B * in.H, num_threads, [&](int64_t row) {
    const int64_t b = row / in.H, h = row % in.H;
    const Planes<T> planes(in, b);
    std::vector<GroupState<T>> state(static_cast<size_t>(G), GroupState<T>::start());
    std::vector<V> acc(static_cast<size_t>(G * Ka), V{});
    for (int64_t d0 = 0; d0 < in.D; d0 += kBlock) {
      for (int64_t g = 0; g < G; ++g)
        block_of_group<T, kSdfMode, kK>(in, out, planes, b, h, g, d0,
                                        state[static_cast<size_t>(g)], acc.data() + g * Ka);
    }
    for (int64_t g = 0; g < G; ++g) {
      const int64_t w0 = g * N;
      const int n = static_cast<int>(std::min<int64_t>(N, in.W - w0));
      const GroupState<T>& s = state[static_cast<size_t>(g)];
      const V* acc_g = acc.data() + g * Ka;
      if (simd::any(s.neg)) negative_rows[static_cast<size_t>(row)] = 1;
      if (n < N) {
        finish_group<T, kK, false>(in, out, b, h, w0, n, s, acc_g);
      } else {
        finish_group<T, kK, true>(in, out, b, h, w0, n, s, acc_g);
      }
    }
  });
  return std::find(negative_rows.begin(), negative_rows.end(), 1) != negative_rows.end();
}

template <typename T, bool kSdfMode>
bool forward_dispatch(const Inputs<T>& in, const Outputs<T>& out, int num_threads) {
  if (in.K == 3) return forward_impl<T, kSdfMode, 3>(in, out, num_threads);
  if (in.K == 0) return forward_impl<T, kSdfMode, 0>(in, out, num_threads);
  return forward_impl<T, kSdfMode, -1>(in, out, num_threads);
}

template <typename T, bool kSdfMode>
double backward_impl(const Inputs<T>& in, View<const int32_t, 3> kstop,
                     View<const double, 3> pstop, std::optional<View<const T, 4>> g_values,
                     View<const T, 3> g_depth, View<const T, 3> g_opacity,
                     std::optional<View<const T, 4>> g_weights, std::optional<View<T, 5>> grad_values,
                     View<T, 4> grad_field, int num_threads) {
  const int64_t B = in.B, K = in.K, D = in.D, H = in.H, W = in.W;
  const T inv_beta = kSdfMode ? T(1) / in.beta : T(0);
  const double inv_beta_d = kSdfMode ? 1.0 / static_cast<double>(in.beta) : 0.0;
  std::vector<double> beta_rows(static_cast<size_t>(B * H), 0.0);
  parallel_for(B * H, num_threads, [&](int64_t row) {
    const int64_t b = row / H, h = row % H;
    const int64_t Kg = g_values ? K : 0;
    std::vector<T> gv(static_cast<size_t>(std::max<int64_t>(Kg, 1) * kTile));
    // P_{k+1} as an unevaluated float pair hi + lo (exact replay of the
    // forward's compensated sum, without double arithmetic in the loop).
    alignas(64) T run[kTile], run_lo[kTile];
    alignas(64) double gbeta[kTile];  // dL/dbeta sums terms of both signs: keep double
    // e_k, R_{k+1} and the constant part of e in double: dL/dtau_k = T_{k+1} (e_k -
    // R_{k+1}) is a difference of close numbers, which magnifies every rounding of
    // them, so in float the sdf and (more so: a sum over all samples of both signs)
    // the beta gradients would depend on the compiler's FMA contraction. Each float
    // x float product is exact in double.
    alignas(64) double R[kTile], e[kTile], gOt[kTile];
    alignas(64) T Tn[kTile], gD[kTile], rn[kTile], wk[kTile];
    alignas(64) int32_t kst[kTile];
    // T_k for the samples behind a ray's stop index: 0 when the ray stopped at the
    // cutoff (they get exactly zero gradient), NaN when it stopped at a NaN tau
    // (the reference's weights are NaN from there on, and so are its gradients).
    alignas(64) T behind[kTile];
    double row_beta = 0.0;
    for (int64_t w0 = 0; w0 < W; w0 += kTile) {
      const int64_t n = std::min(kTile, W - w0);
      const T bgd = in.bg_depth(b);
      const T* gdp = g_depth.ptr(b, h, w0);
      const T* gop = g_opacity.ptr(b, h, w0);
      const T* rnp = in.ray_norm.ptr(b, h, w0);
      const int32_t* ksp = kstop.ptr(b, h, w0);
      const double* psp = pstop.ptr(b, h, w0);
      for (int64_t w = 0; w < n; ++w) {
        gD[w] = gdp[w];
        gOt[w] = static_cast<double>(gop[w]) - static_cast<double>(gdp[w]) * bgd;
        rn[w] = rnp[w];
        kst[w] = ksp[w];
        run[w] = static_cast<T>(psp[w]);
        run_lo[w] = static_cast<T>(psp[w] - static_cast<double>(run[w]));
        R[w] = 0.0;
        behind[w] = T(0);
        if (kst[w] < static_cast<int32_t>(D)) {
          // Did the forward stop this ray at a NaN tau rather than at the cutoff?
          const int64_t k = kst[w];
          T sigma = *in.field.ptr(b, k, h, w0 + w);
          if constexpr (kSdfMode) sigma = laplace_density(sigma, inv_beta).sigma;
          const T tau = sigma * ((in.t(b, k + 1) - in.t(b, k)) * rn[w]);
          if (tau != tau) behind[w] = std::numeric_limits<T>::quiet_NaN();
        }
        // T_D: nonzero only when the ray never stopped.
        Tn[w] = kst[w] == static_cast<int32_t>(D) ? static_cast<T>(vmath::exp(-psp[w]))
                                                  : behind[w];
        gbeta[w] = 0.0;
      }
      // Samples beyond every ray's stop index get exactly zero gradient (their
      // transmittance is below the cutoff): start the replay at the last one. A
      // ray stopped by a NaN needs NaN gradients there: the replay covers all planes.
      int32_t kmax = 0;
      for (int64_t w = 0; w < n; ++w)
        kmax = std::max(kmax, behind[w] != T(0) ? static_cast<int32_t>(D) : kst[w]);
      const int64_t d_last = std::min<int64_t>(kmax, D - 1);
      for (int64_t d = D - 1; d > d_last; --d) {
        T* gf = grad_field.ptr(b, d, h, w0);
        std::fill(gf, gf + n, T(0));
        if (grad_values) {
          for (int64_t c = 0; c < K; ++c) {
            T* gvo = grad_values->ptr(b, c, d, h, w0);
            std::fill(gvo, gvo + n, T(0));
          }
        }
      }
      for (int64_t c = 0; c < Kg; ++c) {
        const T* g = g_values->ptr(b, c, h, w0);
        const T bg = in.bg_value(c);
        T* dst = gv.data() + c * kTile;
        for (int64_t w = 0; w < n; ++w) {
          dst[w] = g[w];
          gOt[w] -= static_cast<double>(g[w]) * bg;
        }
      }
      for (int64_t d = d_last; d >= 0; --d) {
        if (d >= kPrefetch) {
          const int64_t dp = d - kPrefetch;
          prefetch_run(in.field.ptr(b, dp, h, w0), n);
          for (int64_t c = 0; c < Kg; ++c) prefetch_run(in.values->ptr(b, c, dp, h, w0), n);
          prefetch_run<true>(grad_field.ptr(b, dp, h, w0), n);
          if (grad_values) {
            for (int64_t c = 0; c < K; ++c)
              prefetch_run<true>(grad_values->ptr(b, c, dp, h, w0), n);
          }
        }
        // The same dt and mid as Planes gives the forward (reading them from a
        // Planes here measured ~10% slower).
        const T t0 = in.t(b, d), t1 = in.t(b, d + 1);
        const T dt = t1 - t0, mid = T(0.5) * (t0 + t1);
        // e_k = dL/dw_k: everything the weight of this sample feeds.
        const T* gw = g_weights ? g_weights->ptr(b, d, h, w0) : nullptr;
        for (int64_t w = 0; w < n; ++w) e[w] = gOt[w] + static_cast<double>(gD[w]) * mid;
        if (gw) {
          for (int64_t w = 0; w < n; ++w) e[w] += static_cast<double>(gw[w]);
        }
        for (int64_t c = 0; c < Kg; ++c) {
          const T* v = in.values->ptr(b, c, d, h, w0);
          const T* g = gv.data() + c * kTile;
#pragma omp simd
          for (int64_t w = 0; w < n; ++w) e[w] += static_cast<double>(g[w]) * v[w];
        }
        const T* f = in.field.ptr(b, d, h, w0);
        T* gf = grad_field.ptr(b, d, h, w0);
        const int32_t di = static_cast<int32_t>(d);
#pragma omp simd
        for (int64_t w = 0; w < n; ++w) {
          Laplace<T> L{f[w], T(1)};
          if constexpr (kSdfMode) L = laplace_density(f[w], inv_beta);
          const T scale = dt * rn[w];
          const T tau = L.sigma * scale;
          const auto ex = attenuation<kSdfMode>(-tau);
          const T E = ex.exp, alpha = -ex.expm1;
          const bool active = di <= kst[w];
          // P_k = P_{k+1} - tau_k (k < kstop) as hi + lo via TwoSum; at kstop the
          // forward's value itself.
          const T s_hi = run[w] - tau;
          const T bb = s_hi - run[w];
          const T err = (run[w] - (s_hi - bb)) + (-tau - bb);
          const bool at_stop = di == kst[w];
          const T p_hi = at_stop ? run[w] : s_hi;
          const T p_lo = at_stop ? run_lo[w] : run_lo[w] + err;
          // exp(-hi - lo) = exp(-hi) (1 - lo) to first order (|lo| <= ulp(hi)).
          const T Tex =
              active ? attenuation<kSdfMode>(-p_hi).exp * (T(1) - p_lo) : behind[w];
          run[w] = active ? p_hi : run[w];
          run_lo[w] = active ? p_lo : run_lo[w];
          const double gtau = static_cast<double>(Tn[w]) * (e[w] - R[w]);
          R[w] = static_cast<double>(alpha) * e[w] + static_cast<double>(E) * R[w];
          Tn[w] = Tex;
          wk[w] = Tex * alpha;
          const double gsigma = gtau * static_cast<double>(scale);
          gf[w] = static_cast<T>(gsigma * static_cast<double>(L.dsigma_ds));
          if constexpr (kSdfMode)
            gbeta[w] += gsigma * laplace_dsigma_dbeta(static_cast<double>(f[w]), inv_beta_d);
        }
        if (grad_values) {
          for (int64_t c = 0; c < K; ++c) {
            T* gvo = grad_values->ptr(b, c, d, h, w0);
            if (Kg == 0) {
              std::fill(gvo, gvo + n, T(0));
              continue;
            }
            const T* g = gv.data() + c * kTile;
#pragma omp simd
            for (int64_t w = 0; w < n; ++w) gvo[w] = g[w] * wk[w];
          }
        }
      }
      for (int64_t w = 0; w < n; ++w) row_beta += gbeta[w];
    }
    beta_rows[static_cast<size_t>(row)] = row_beta;
  });
  double total = 0.0;  // fixed summation order: deterministic for any thread count
  for (double v : beta_rows) total += v;
  return kSdfMode ? total : 0.0;
}

template <typename T>
bool forward_typed(const std::optional<py::array>& values, const py::array& field, int mode,
                   double beta, const py::array& t, const py::array& ray_norm,
                   const py::array& bg_value, const py::array& bg_depth,
                   const std::optional<py::array>& out_values, const py::array& out_depth,
                   const py::array& out_opacity, const std::optional<py::array>& out_weights,
                   const py::array& out_kstop, const py::array& out_pstop, int num_threads) {
  const Inputs<T> in = make_inputs<T>(values, field, mode, beta, t, ray_norm, bg_value, bg_depth);
  std::optional<View<T, 4>> ov, ow;
  if (in.K > 0) {
    if (!out_values) throw std::invalid_argument("out_values: required when values is given");
    ov = view<T, 4>(*out_values, "out_values", true);
    check_out<T>(*ov, {in.B, in.K, in.H, in.W}, "out_values");
  }
  if (out_weights) {
    ow = view<T, 4>(*out_weights, "out_weights", true);
    check_out<T>(*ow, {in.B, in.D, in.H, in.W}, "out_weights");
  }
  auto od = view<T, 3>(out_depth, "out_depth", true);
  auto oo = view<T, 3>(out_opacity, "out_opacity", true);
  auto ok = view<int32_t, 3>(out_kstop, "out_kstop", true);
  auto op = view<double, 3>(out_pstop, "out_pstop", true);
  check_out<T>(od, {in.B, in.H, in.W}, "out_depth");
  check_out<T>(oo, {in.B, in.H, in.W}, "out_opacity");
  check_out<T>(ok, {in.B, in.H, in.W}, "out_kstop");
  check_out<T>(op, {in.B, in.H, in.W}, "out_pstop");
  const Outputs<T> out{ov ? &*ov : nullptr, od, oo, ow ? &*ow : nullptr, ok, op};
  py::gil_scoped_release release;
  auto impl = in.mode == kSdf ? forward_dispatch<T, true> : forward_dispatch<T, false>;
  return impl(in, out, num_threads);
}

template <typename T>
double backward_typed(const std::optional<py::array>& values, const py::array& field, int mode,
                      double beta, const py::array& t, const py::array& ray_norm,
                      const py::array& bg_value, const py::array& bg_depth,
                      const py::array& kstop, const py::array& pstop,
                      const std::optional<py::array>& g_values, const py::array& g_depth,
                      const py::array& g_opacity, const std::optional<py::array>& g_weights,
                      const std::optional<py::array>& grad_values, const py::array& grad_field,
                      int num_threads) {
  const Inputs<T> in = make_inputs<T>(values, field, mode, beta, t, ray_norm, bg_value, bg_depth);
  auto ks = view<const int32_t, 3>(kstop, "kstop");
  auto ps = view<const double, 3>(pstop, "pstop");
  check_out<T>(ks, {in.B, in.H, in.W}, "kstop");
  check_out<T>(ps, {in.B, in.H, in.W}, "pstop");
  std::optional<View<const T, 4>> gv, gw;
  std::optional<View<T, 5>> gvals;
  if (g_values && in.K > 0) {
    gv = view<const T, 4>(*g_values, "g_values");
    check_out<T>(*gv, {in.B, in.K, in.H, in.W}, "g_values");
  }
  if (g_weights) {
    gw = view<const T, 4>(*g_weights, "g_weights");
    check_out<T>(*gw, {in.B, in.D, in.H, in.W}, "g_weights");
  }
  if (grad_values) {
    if (in.K == 0) throw std::invalid_argument("grad_values: given without values");
    gvals = view<T, 5>(*grad_values, "grad_values", true);
    check_out<T>(*gvals, {in.B, in.K, in.D, in.H, in.W}, "grad_values");
  }
  auto gd = view<const T, 3>(g_depth, "g_depth");
  auto go = view<const T, 3>(g_opacity, "g_opacity");
  auto gf = view<T, 4>(grad_field, "grad_field", true);
  check_out<T>(gd, {in.B, in.H, in.W}, "g_depth");
  check_out<T>(go, {in.B, in.H, in.W}, "g_opacity");
  check_out<T>(gf, {in.B, in.D, in.H, in.W}, "grad_field");
  py::gil_scoped_release release;
  auto impl = in.mode == kSdf ? backward_impl<T, true> : backward_impl<T, false>;
  return impl(in, ks, ps, gv, gd, go, gw, gvals, gf, num_threads);
}

}  // namespace

bool forward(const std::optional<py::array>& values, const py::array& field, int mode,
             double beta, const py::array& t, const py::array& ray_norm,
             const py::array& bg_value, const py::array& bg_depth,
             const std::optional<py::array>& out_values, const py::array& out_depth,
             const py::array& out_opacity, const std::optional<py::array>& out_weights,
             const py::array& out_kstop, const py::array& out_pstop, int num_threads) {
  const bool f64 = field.dtype().is(py::dtype::of<double>());
  return (f64 ? forward_typed<double> : forward_typed<float>)(
      values, field, mode, beta, t, ray_norm, bg_value, bg_depth, out_values, out_depth,
      out_opacity, out_weights, out_kstop, out_pstop, num_threads);
}

double backward(const std::optional<py::array>& values, const py::array& field, int mode,
                double beta, const py::array& t, const py::array& ray_norm,
                const py::array& bg_value, const py::array& bg_depth, const py::array& kstop,
                const py::array& pstop, const std::optional<py::array>& g_values,
                const py::array& g_depth, const py::array& g_opacity,
                const std::optional<py::array>& g_weights,
                const std::optional<py::array>& grad_values, const py::array& grad_field,
                int num_threads) {
  const bool f64 = field.dtype().is(py::dtype::of<double>());
  return (f64 ? backward_typed<double> : backward_typed<float>)(
      values, field, mode, beta, t, ray_norm, bg_value, bg_depth, kstop, pstop, g_values,
      g_depth, g_opacity, g_weights, grad_values, grad_field, num_threads);
}

}  // namespace volume_render
}  // namespace mononerd
