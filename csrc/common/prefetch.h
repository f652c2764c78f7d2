// Software prefetch of a run of memory, for access patterns with more
// concurrent streams than the hardware prefetcher tracks (one short run per
// plane or per channel).
#pragma once

#include <cstdint>

namespace mononerd {

// Every cache line of p[0 .. n), including the last one of an unaligned run.
// kWrite: the lines will be written (fetched for ownership).
template <bool kWrite = false, typename T>
inline void prefetch_run(const T* p, int64_t n) {
  if (n <= 0) return;
  constexpr int64_t kLine = 64 / static_cast<int64_t>(sizeof(T));
  for (int64_t i = 0; i < n; i += kLine) __builtin_prefetch(p + i, kWrite ? 1 : 0);
  __builtin_prefetch(p + n - 1, kWrite ? 1 : 0);
}

}  // namespace mononerd
