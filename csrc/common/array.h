// Zero-copy strided views of NumPy arrays (CPU torch tensors cross the
// boundary as `tensor.numpy()`), with dtype/rank/shape checks that raise
// ValueError and layout tests; and the kernels' two macros (a debug-build
// bounds check, a forced inline).
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cstdint>
#include <stdexcept>
#include <string>
#include <type_traits>

#ifdef MONONERD_DEBUG
#define MONONERD_ASSERT(cond, msg)                                            \
  do {                                                                        \
    if (!(cond)) throw std::out_of_range(std::string("mononerd: ") + (msg)); \
  } while (0)
#else
#define MONONERD_ASSERT(cond, msg) ((void)0)
#endif

// For per-item functions of the hot loops that the compiler's heuristics would
// otherwise leave as calls (large bodies called from one place).
#if defined(__GNUC__) || defined(__clang__)
#define MONONERD_ALWAYS_INLINE inline __attribute__((always_inline))
#else
#define MONONERD_ALWAYS_INLINE inline
#endif

namespace mononerd {

namespace py = pybind11;

template <typename T>
const char* dtype_name();
template <>
inline const char* dtype_name<float>() { return "float32"; }
template <>
inline const char* dtype_name<double>() { return "float64"; }
template <>
inline const char* dtype_name<int32_t>() { return "int32"; }
template <>
inline const char* dtype_name<int64_t>() { return "int64"; }

// A rank-N view: element strides (not bytes), sizes, base pointer. In debug
// builds every access is bounds-checked.
template <typename T, int N>
struct View {
  T* data = nullptr;
  int64_t size[N > 0 ? N : 1] = {};
  int64_t stride[N > 0 ? N : 1] = {};

  template <typename... I>
  inline int64_t offset(I... idx) const {
    static_assert(sizeof...(I) == N, "wrong number of indices");
    const int64_t ids[] = {static_cast<int64_t>(idx)...};
    int64_t off = 0;
    for (int d = 0; d < N; ++d) {
      MONONERD_ASSERT(ids[d] >= 0 && ids[d] < size[d], "index out of bounds");
      off += ids[d] * stride[d];
    }
    return off;
  }
  template <typename... I>
  inline T& operator()(I... idx) const {
    return data[offset(idx...)];
  }
  // Pointer to element idx..., for inner loops that walk a unit-stride axis.
  template <typename... I>
  inline T* ptr(I... idx) const {
    return data + offset(idx...);
  }
};

// Build a view of `a`, checking dtype, rank and (for outputs) writability.
template <typename T, int N>
View<T, N> view(const py::array& a, const char* name, bool writable = false) {
  using U = std::remove_const_t<T>;
  if (!a.dtype().is(py::dtype::of<U>())) {
    throw std::invalid_argument(std::string(name) + ": expected dtype " +
                                dtype_name<U>() + ", got " +
                                std::string(py::str(a.dtype())));
  }
  if (a.ndim() != N) {
    throw std::invalid_argument(std::string(name) + ": expected " +
                                std::to_string(N) + " dimensions, got " +
                                std::to_string(a.ndim()));
  }
  if (writable && !a.writeable()) {
    throw std::invalid_argument(std::string(name) + ": array is read-only");
  }
  View<T, N> v;
  v.data = static_cast<T*>(const_cast<void*>(a.data()));
  for (int d = 0; d < N; ++d) {
    v.size[d] = a.shape(d);
    if (a.strides(d) % static_cast<py::ssize_t>(sizeof(T)) != 0) {
      throw std::invalid_argument(std::string(name) + ": misaligned stride");
    }
    v.stride[d] = a.strides(d) / static_cast<py::ssize_t>(sizeof(T));
  }
  return v;
}

// Throw ValueError unless v.size[d] == expected.
template <typename V>
void check_dim(const V& v, int d, int64_t expected, const char* name) {
  if (v.size[d] != expected) {
    throw std::invalid_argument(std::string(name) + ": dimension " +
                                std::to_string(d) + " is " +
                                std::to_string(v.size[d]) + ", expected " +
                                std::to_string(expected));
  }
}

// Throw ValueError unless v has the sizes `shape`.
template <typename V>
inline void check_shape(const V& v, std::initializer_list<int64_t> shape, const char* name) {
  int d = 0;
  for (int64_t s : shape) check_dim(v, d++, s, name);
}

// A dense 5-D array in NCDHW (dense_nc) or NDHWC (dense_cl) order (size-1 axes
// may have any stride).
template <typename V>
inline bool dense_nc(const V& v) {
  const int64_t W = v.size[4], H = v.size[3], D = v.size[2], C = v.size[1];
  return (W == 1 || v.stride[4] == 1) && (H == 1 || v.stride[3] == W) &&
         (D == 1 || v.stride[2] == H * W) && (C == 1 || v.stride[1] == D * H * W) &&
         (v.size[0] == 1 || v.stride[0] == C * D * H * W);
}
template <typename V>
inline bool dense_cl(const V& v) {
  const int64_t W = v.size[4], H = v.size[3], D = v.size[2], C = v.size[1];
  return (C == 1 || v.stride[1] == 1) && (W == 1 || v.stride[4] == C) &&
         (H == 1 || v.stride[3] == W * C) && (D == 1 || v.stride[2] == H * W * C) &&
         (v.size[0] == 1 || v.stride[0] == D * H * W * C);
}

}  // namespace mononerd
