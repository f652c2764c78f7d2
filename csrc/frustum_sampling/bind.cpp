// Python bindings of the frustum sampling ops (the contract: frustum_sampling.h).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include "frustum_sampling/frustum_sampling.h"
#include "frustum_sampling/kernel_cpu.h"

namespace mononerd {

void bind_frustum_sampling(py::module_& m) {
  namespace fs = frustum_sampling;
  // module_local: the baseline and the AVX-512 module both bind this C++ type; a
  // global registration would make the second import fail.
  py::class_<fs::Sampling>(m, "FrustumSampling", py::module_local(),
                           "The geometry of one frustum sampling call (frustum_sampling.h).")
      .def(py::init([](const std::array<int64_t, 3>& grid_shape,
                       const std::array<double, 3>& origin, const std::array<double, 3>& step,
                       const std::array<double, 2>& image_size,
                       const std::array<double, 2>& depth_range) {
             return fs::Sampling{grid_shape, origin, step, image_size, depth_range};
           }),
           py::kw_only(), py::arg("grid_shape"), py::arg("origin"), py::arg("step"),
           py::arg("image_size"), py::arg("depth_range"));
  m.def("frustum_sampling_forward", &fs::forward, py::kw_only(), py::arg("features"),
        py::arg("density"), py::arg("mats"), py::arg("points"), py::arg("sampling"),
        py::arg("out"), py::arg("num_threads"),
        "Fused frustum sampling forward (csrc/frustum_sampling/frustum_sampling.h).");
  m.def("frustum_sampling_backward", &fs::backward, py::kw_only(), py::arg("features"),
        py::arg("density"), py::arg("mats"), py::arg("points"), py::arg("sampling"),
        py::arg("g_out"), py::arg("grad_features"), py::arg("grad_density"),
        py::arg("num_threads"),
        "Fused frustum sampling backward: overwrites grad_features / grad_density "
        "(deterministic; the forward output is not needed).");
  m.def(
      "frustum_sampling_fail_task",
      [](int64_t task) { fs::g_fail_task.store(task, std::memory_order_relaxed); },
      py::arg("task"),
      "Test hook: task `task` of every later frustum sampling forward / backward call throws "
      "std::bad_alloc (MemoryError in Python), as a failed allocation would; -1 turns it off.");
  m.def(
      "frustum_sampling_path_counts",
      [](bool reset) {
        py::dict d;
        for (int p = 0; p < fs::kNumPaths; ++p)
          d[fs::kPathNames[p]] = reset ? fs::g_path_count[p].exchange(0)
                                       : fs::g_path_count[p].load();
        return d;
      },
      py::kw_only(), py::arg("reset") = false,
      "How often each code path of the frustum sampling kernels ran since the last reset "
      "(per call or per tile; kernel_cpu.h, enum Path); reset=True also zeroes the counts.");
}

}  // namespace mononerd
