// Writing large outputs: non-temporal stores for data written once, and a
// transparent-huge-page hint for fresh allocations.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <type_traits>

#if defined(__AVX__)
#include <immintrin.h>
#endif
#if defined(__linux__)
#include <sys/mman.h>
#endif

#include "common/array.h"

namespace mononerd {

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

// Order this thread's non-temporal stores before what follows (the end of a task).
inline void stream_fence() {
#if defined(__AVX__)
  _mm_sfence();
#endif
}

}  // namespace mononerd
