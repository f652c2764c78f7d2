// Branch-free exp / expm1 for scalars, which GCC and Clang auto-vectorise
// inside `#pragma omp simd` loops (libm calls would stay scalar), and for the
// explicit vectors of simd.h: every function is a template over the argument
// type V (float, double, simd::Vec<float>, simd::Vec<double>), with the same
// arithmetic lane by lane. Accuracy: a few ulp over the whole range; exp
// returns exactly 0 below the smallest normal number (no subnormal results),
// +inf above the largest, and propagates NaN.
#pragma once

#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>

#include "common/simd.h"

namespace mononerd {
namespace vmath {

template <typename T>
struct ExpConsts;

template <>
struct ExpConsts<float> {
  using Int = int32_t;
  static constexpr float lo = -87.3365479f;  // ln(FLT_MIN): below, exp -> 0
  static constexpr float hi = 88.7228317f;   // ln(FLT_MAX): above, exp -> inf
  static constexpr float log2e = 1.44269504f;
  static constexpr float ln2_hi = 0.693145752f;  // exact in 16 bits
  static constexpr float ln2_lo = 1.42860677e-06f;
  static constexpr float round_magic = 12582912.0f;  // 1.5 * 2^23
  static constexpr int mant_bits = 23;
  static constexpr Int bias = 127;
};

template <>
struct ExpConsts<double> {
  using Int = int64_t;
  static constexpr double lo = -708.3964185322641;
  static constexpr double hi = 709.782712893384;
  static constexpr double log2e = 1.4426950408889634;
  static constexpr double ln2_hi = 0.6931471803691238;  // 0x3FE62E42FEE00000
  static constexpr double ln2_lo = 1.9082149292705877e-10;
  static constexpr double round_magic = 6755399441055744.0;  // 1.5 * 2^52
  static constexpr int mant_bits = 52;
  static constexpr Int bias = 1023;
};

// Scalar type S and same-width integer type I of a scalar or a simd vector.
template <typename V, typename = void>
struct Lane {
  using S = V;
  using I = typename ExpConsts<V>::Int;
};

template <typename V>
struct Lane<V, std::enable_if_t<!std::is_arithmetic_v<V>>> {
  using S = std::remove_cv_t<std::remove_reference_t<decltype(V{}[0])>>;
  using I = simd::Mask<S>;
};

// Reinterpret the bits of a value as another type of the same size.
template <typename To, typename From>
inline To bit_cast(const From& x) {
  static_assert(sizeof(To) == sizeof(From), "bit_cast: sizes differ");
  To y;
  std::memcpy(&y, &x, sizeof(To));
  return y;
}

// 1 / k! for k = 0 .. N in the lane type S (k! is exact in S for the N used).
template <typename S, int N>
struct InvFactorials {
  S c[N + 1] = {};
  constexpr InvFactorials() {
    double f = 1.0;
    for (int k = 0; k <= N; ++k) {
      if (k > 1) f *= k;
      c[k] = S(1) / S(f);
    }
  }
};

// exp(r) - 1 for |r| <= ln2/2, by Taylor series in Horner form (the terms
// left out are below half an ulp: degree 7 for float, 13 for double).
template <typename V>
inline V expm1_reduced(V r) {
  using S = typename Lane<V>::S;
  constexpr int kDegree = std::is_same_v<S, float> ? 7 : 13;
  static constexpr InvFactorials<S, kDegree> kInv{};
  V p = r * kInv.c[kDegree] + kInv.c[kDegree - 1];
#pragma GCC unroll 16
  for (int k = kDegree - 2; k >= 1; --k) p = p * r + kInv.c[k];
  return p * r;
}

// exp(x) and expm1(x) from one range reduction: x = n ln2 + r, |r| <= ln2/2,
// q = expm1(r) by series, s = 2^n; exp = s q + s and expm1 = s q + (s - 1)
// (exact q for n = 0, so expm1 has no cancellation near 0). The integer n is
// read off the bits of the rounding sum (no float->int64 conversion, which
// AVX2 lacks); 2^n is applied as 2^(n-1) * 2 when n > 0 so that n = 128
// (float) / 1024 (double) does not overflow the exponent field.
template <typename V>
struct ExpPair {
  V exp, expm1;
};

// The shared range reduction: the series q = expm1(r) and the bits of n.
template <typename V>
struct Reduced {
  V q;
  typename Lane<V>::I n;
};

template <typename V>
inline Reduced<V> reduce(V xc) {
  using S = typename Lane<V>::S;
  using I = typename Lane<V>::I;
  using C = ExpConsts<S>;
  const V kd = xc * C::log2e + C::round_magic;
  const V n = kd - C::round_magic;
  const I ni = bit_cast<I>(kd) - bit_cast<typename C::Int>(C::round_magic);
  const V r = (xc - n * C::ln2_hi) - n * C::ln2_lo;
  return {expm1_reduced(r), ni};
}

template <typename V>
inline ExpPair<V> exp_pair(V x) {
  using S = typename Lane<V>::S;
  using I = typename Lane<V>::I;
  using C = ExpConsts<S>;
  V xc = x < C::lo ? C::lo : x;
  xc = xc > C::hi ? C::hi : xc;
  const Reduced<V> red = reduce(xc);
  const I pos = (red.n > 0) & 1;
  V s = bit_cast<V>((red.n - pos + C::bias) << C::mant_bits);
  s = red.n > 0 ? s * S(2) : s;
  V e = s * red.q + s;
  V em1 = s * red.q + (s - S(1));
  const S inf = std::numeric_limits<S>::infinity();
  e = x < C::lo ? S(0) : e;
  em1 = x < C::lo ? S(-1) : em1;
  e = x > C::hi ? inf : e;
  em1 = x > C::hi ? inf : em1;
  e = x != x ? x : e;
  em1 = x != x ? x : em1;
  return {e, em1};
}

// exp_pair for x <= 0 (or NaN), the case of every attenuation factor: no
// overflow handling, and n <= 0 needs no exponent split. A NaN x gives a NaN
// series, hence NaN results, without a select; below the cutoff expm1 is
// already -1 exactly (s q + (s - 1) with s = 2^-126 rounds to -1).
template <typename V>
inline ExpPair<V> exp_pair_nonpos(V x) {
  using S = typename Lane<V>::S;
  using C = ExpConsts<S>;
  const V xc = simd::max(V{} + C::lo, x);
  const Reduced<V> red = reduce(xc);
  const V s = bit_cast<V>((red.n + C::bias) << C::mant_bits);
  V e = s * red.q + s;
  const V em1 = s * red.q + (s - S(1));
  e = x < C::lo ? S(0) : e;
  return {e, em1};
}

template <typename V>
inline V exp(V x) {
  return exp_pair(x).exp;
}

template <typename V>
inline V exp_nonpos(V x) {
  return exp_pair_nonpos(x).exp;
}

template <typename V>
inline V expm1(V x) {
  return exp_pair(x).expm1;
}

}  // namespace vmath
}  // namespace mononerd
