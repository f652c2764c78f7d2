// Matrix transposes for switching between channel-strided (NCDHW) and
// channels-last layouts in small blocks: 8 x 8 AVX register transposes for
// float, a scalar loop for the rest.
#pragma once

#include <algorithm>
#include <cstdint>
#include <type_traits>

#if defined(__AVX__)
#include <immintrin.h>
#endif

namespace mononerd {

#if defined(__AVX__)
// One 8 x 8 block of floats: d[j * dld + i] = s[i * sld + j] for i, j < 8.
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

// The corner block of a transpose: rows i < nr and columns j < nc of an 8 x 8
// block (1 <= nr, nc <= 8), through masked loads and stores (kAdd: +=).
template <bool kAdd>
inline void transpose8x8_part(const float* s, int64_t sld, float* d, int64_t dld, int nr, int nc) {
  alignas(32) static const int kLanes[16] = {-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0};
  const __m256i load_mask = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(kLanes + 8 - nc));
  const __m256i store_mask = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(kLanes + 8 - nr));
  alignas(32) float in[64], out[64];
  for (int i = 0; i < 8; ++i)
    _mm256_store_ps(in + 8 * i, i < nr ? _mm256_maskload_ps(s + i * sld, load_mask)
                                       : _mm256_setzero_ps());
  transpose8x8(in, 8, out, 8);
  for (int j = 0; j < nc; ++j) {
    __m256 v = _mm256_load_ps(out + 8 * j);
    if (kAdd) v = _mm256_add_ps(v, _mm256_maskload_ps(d + j * dld, store_mask));
    _mm256_maskstore_ps(d + j * dld, store_mask, v);
  }
}
#endif

// dst[j * dld + i] = src[i * sld + j] (kAdd: +=) for i < rows, j < cols (unit
// strides along the rows of both); 8 x 8 AVX blocks for float (masked at the edges).
template <bool kAdd, typename T>
void transpose_into(const T* src, int64_t sld, T* dst, int64_t dld, int64_t rows,
                    int64_t cols) {
  auto put = [](T& d, T v) {
    if constexpr (kAdd)
      d += v;
    else
      d = v;
  };
#if defined(__AVX__)
  if constexpr (std::is_same<T, float>::value) {
    alignas(32) float blk[64];
    for (int64_t i0 = 0; i0 < rows; i0 += 8) {
      const int nr = static_cast<int>(std::min<int64_t>(8, rows - i0));
      for (int64_t j0 = 0; j0 < cols; j0 += 8) {
        const int nc = static_cast<int>(std::min<int64_t>(8, cols - j0));
        const float* s = src + i0 * sld + j0;
        float* d = dst + j0 * dld + i0;
        if (nr < 8 || nc < 8) {
          transpose8x8_part<kAdd>(s, sld, d, dld, nr, nc);
        } else if constexpr (kAdd) {
          transpose8x8(s, sld, blk, 8);
          for (int j = 0; j < 8; ++j) {
            float* q = d + j * dld;
            _mm256_storeu_ps(q, _mm256_add_ps(_mm256_loadu_ps(q), _mm256_load_ps(blk + 8 * j)));
          }
        } else {
          transpose8x8(s, sld, d, dld);
        }
      }
    }
    return;
  }
#endif
  for (int64_t j = 0; j < cols; ++j)
    for (int64_t i = 0; i < rows; ++i) put(dst[j * dld + i], src[i * sld + j]);
}

template <typename T>
void transpose(const T* src, int64_t sld, T* dst, int64_t dld, int64_t rows, int64_t cols) {
  transpose_into<false>(src, sld, dst, dld, rows, cols);
}

// The transpose of src added into dst.
template <typename T>
void transpose_add(const T* src, int64_t sld, T* dst, int64_t dld, int64_t rows, int64_t cols) {
  transpose_into<true>(src, sld, dst, dld, rows, cols);
}

}  // namespace mononerd
