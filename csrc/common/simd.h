// Fixed-width SIMD vectors on the GCC/Clang vector extensions: 32 bytes of
// lanes (8 float or 4 double), which is one AVX2 register on x86-64 and two
// NEON registers on aarch64, or 64 bytes (16 float or 8 double) in the
// AVX-512 build (mononerd._C_avx512, see setup.py). The compiler lowers the
// arithmetic, comparisons (lane masks of all ones / zeros) and
// `mask ? a : b` selects to the target.
//
// Kernels use these where the per-lane state of a loop must stay in registers
// (auto-vectorised loops keep it in memory arrays instead).
#pragma once

#include <cstdint>
#include <cstring>
#include <type_traits>

#if defined(__AVX__)
#include <immintrin.h>
#endif

// Bytes per vector: one AVX-512 register where the build targets it, else 32
// (a build may also set it, e.g. -DMONONERD_SIMD_BYTES=32 with AVX-512).
#if !defined(MONONERD_SIMD_BYTES)
#if defined(__AVX512F__)
#define MONONERD_SIMD_BYTES 64
#else
#define MONONERD_SIMD_BYTES 32
#endif
#endif

namespace mononerd {
namespace simd {

template <typename T>
struct Traits;

template <>
struct Traits<float> {
  typedef float V __attribute__((vector_size(MONONERD_SIMD_BYTES)));
  typedef int32_t I __attribute__((vector_size(MONONERD_SIMD_BYTES)));
};

template <>
struct Traits<double> {
  typedef double V __attribute__((vector_size(MONONERD_SIMD_BYTES)));
  typedef int64_t I __attribute__((vector_size(MONONERD_SIMD_BYTES)));
};

template <typename T>
using Vec = typename Traits<T>::V;  // lanes of T
template <typename T>
using Mask = typename Traits<T>::I;  // lane masks / integer lanes of the same width
template <typename T>
constexpr int kLanes = static_cast<int>(MONONERD_SIMD_BYTES / sizeof(T));

template <typename T>
inline Vec<T> splat(T x) {
  return Vec<T>{} + x;
}

template <typename T>
using Int = std::conditional_t<sizeof(T) == 4, int32_t, int64_t>;  // the lane integer

template <typename T>
inline Mask<T> splat_int(int64_t x) {
  return Mask<T>{} + static_cast<Int<T>>(x);
}

// Loads / stores of n <= kLanes lanes from unaligned memory; lanes past n read as 0.
template <typename T>
inline Vec<T> load(const T* p) {
  Vec<T> v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

template <typename T>
inline Vec<T> load(const T* p, int n) {
  Vec<T> v{};
  for (int i = 0; i < n; ++i) v[i] = p[i];
  return v;
}

template <bool kFull, typename T>
inline Vec<T> load_n(const T* p, int n) {
  if constexpr (kFull) {
    return load(p);
  } else {
    return load(p, n);
  }
}

template <bool kFull, typename T>
inline void store_n(T* p, const Vec<T>& v, int n) {
  if constexpr (kFull) {
    std::memcpy(p, &v, sizeof(v));
  } else {
    for (int i = 0; i < n; ++i) p[i] = v[i];
  }
}

// a > b ? a : b lane by lane (so max(lo, NaN) is NaN): one instruction on x86.
template <typename V>
inline V max(const V& a, const V& b) {
  return a > b ? a : b;
}

// Lanes of if_neg where the sign bit of s is set (s < 0, -0, negative NaN),
// else of if_pos: the sign bit is the blend mask on x86, no comparison needed.
template <typename V>
inline V select_sign(const V& s, const V& if_neg, const V& if_pos) {
  Mask<std::remove_cv_t<std::remove_reference_t<decltype(s[0])>>> bits;
  std::memcpy(&bits, &s, sizeof(bits));
  return bits < 0 ? if_neg : if_pos;
}

#if defined(__AVX512F__) && MONONERD_SIMD_BYTES == 64
// (The masked forms with every lane selected: GCC 12's _mm512_max_ps passes an
// undefined vector that -O1 reports as maybe-uninitialized.)
template <>
inline Vec<float> max(const Vec<float>& a, const Vec<float>& b) {
  return _mm512_mask_max_ps(a, static_cast<__mmask16>(0xFFFF), a, b);
}
template <>
inline Vec<double> max(const Vec<double>& a, const Vec<double>& b) {
  return _mm512_mask_max_pd(a, static_cast<__mmask8>(0xFF), a, b);
}
#endif

#if defined(__AVX__) && MONONERD_SIMD_BYTES == 32
template <>
inline Vec<float> max(const Vec<float>& a, const Vec<float>& b) {
  return _mm256_max_ps(a, b);
}
template <>
inline Vec<double> max(const Vec<double>& a, const Vec<double>& b) {
  return _mm256_max_pd(a, b);
}
template <>
inline Vec<float> select_sign(const Vec<float>& s, const Vec<float>& if_neg,
                              const Vec<float>& if_pos) {
  return _mm256_blendv_ps(if_pos, if_neg, s);
}
template <>
inline Vec<double> select_sign(const Vec<double>& s, const Vec<double>& if_neg,
                               const Vec<double>& if_pos) {
  return _mm256_blendv_pd(if_pos, if_neg, s);
}
#endif

// True if any lane of the mask is set.
template <typename M>
inline bool any(const M& m) {
#if defined(__AVX512F__) && MONONERD_SIMD_BYTES == 64
  __m512i x;
  std::memcpy(&x, &m, sizeof(x));
  return _mm512_test_epi32_mask(x, x) != 0;
#elif defined(__AVX__) && MONONERD_SIMD_BYTES == 32
  __m256i x;
  std::memcpy(&x, &m, sizeof(x));
  return !_mm256_testz_si256(x, x);
#else
  bool r = false;
  for (int i = 0; i < static_cast<int>(sizeof(M) / sizeof(m[0])); ++i) r |= m[i] != 0;
  return r;
#endif
}

}  // namespace simd
}  // namespace mononerd
