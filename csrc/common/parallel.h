// parallel_for over OpenMP with an explicit thread count (the Python side
// passes torch.get_num_threads()). Static schedule: the same index always runs
// the same arithmetic, so results never depend on the thread count.
// parallel_for_dynamic: the same contract for tasks of uneven cost, handed out
// one at a time, with per-thread state (scratch buffers) built once per thread.
//
// An exception thrown by a task (or by the per-thread state's construction) is
// caught inside the region, the remaining tasks are skipped, and the first one
// is rethrown on the calling thread (pybind11 turns it into a Python exception;
// one escaping an OpenMP region would terminate the process).
//
// Kernels run with subnormals flushed to zero (FTZ/DAZ on x86): values below
// FLT_MIN (DBL_MIN) carry no information for rendering weights and cost ~100
// cycles per operation. The caller's floating-point mode is restored on exit.
#pragma once

#include <omp.h>

#include <atomic>
#include <cstdint>
#include <exception>

#if defined(__SSE2__)
#include <immintrin.h>
#endif

namespace mononerd {

class FlushDenormals {
 public:
  FlushDenormals() {
#if defined(__SSE2__)
    saved_ = _mm_getcsr();
    _mm_setcsr(saved_ | 0x8040u);  // FTZ (bit 15) | DAZ (bit 6)
#endif
  }
  ~FlushDenormals() {
#if defined(__SSE2__)
    _mm_setcsr(saved_);
#endif
  }
  FlushDenormals(const FlushDenormals&) = delete;
  FlushDenormals& operator=(const FlushDenormals&) = delete;

 private:
  unsigned int saved_ = 0;
};

template <typename F>
void parallel_for(int64_t n, int num_threads, const F& body) {
  if (num_threads < 1) num_threads = 1;
  if (n <= 1 || num_threads == 1) {
    FlushDenormals ftz;
    for (int64_t i = 0; i < n; ++i) body(i);
    return;
  }
  std::exception_ptr error = nullptr;
#pragma omp parallel num_threads(num_threads)
  {
    FlushDenormals ftz;
#pragma omp for schedule(static)
    for (int64_t i = 0; i < n; ++i) {
      try {
        body(i);
      } catch (...) {
#pragma omp critical(mononerd_parallel_error)
        if (!error) error = std::current_exception();
      }
    }
  }
  if (error) std::rethrow_exception(error);
}

// Tasks 0 .. n-1, taken one at a time by whichever thread is free (a shared
// counter: the dynamic schedule), as body(i, state) with state = make_state()
// built once by each thread that takes part (at most min(n, num_threads)
// threads). One thread runs everything on the calling thread, with the same
// code path: FTZ/DAZ set and restored, exceptions caught and rethrown.
// Which thread runs a task varies from run to run: a task's result must not
// depend on the state's contents from earlier tasks (buffers only).
template <typename MakeState, typename F>
void parallel_for_dynamic(int64_t n, int num_threads, const MakeState& make_state,
                          const F& body) {
  if (n <= 0) return;
  if (num_threads < 1) num_threads = 1;
  if (static_cast<int64_t>(num_threads) > n) num_threads = static_cast<int>(n);
  std::exception_ptr error = nullptr;
  std::atomic<int64_t> next{0};
  std::atomic<bool> failed{false};
#pragma omp parallel num_threads(num_threads)
  {
    FlushDenormals ftz;
    try {
      auto&& state = make_state();  // a value, or a reference into a caller's pool
      for (;;) {
        if (failed.load(std::memory_order_relaxed)) break;
        const int64_t i = next.fetch_add(1, std::memory_order_relaxed);
        if (i >= n) break;
        body(i, state);
      }
    } catch (...) {
      failed.store(true, std::memory_order_relaxed);
#pragma omp critical(mononerd_parallel_error)
      if (!error) error = std::current_exception();
    }
  }
  if (error) std::rethrow_exception(error);
}

}  // namespace mononerd
