// Python bindings of the volume rendering op (the contract: volume_render.h).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include "volume_render/volume_render.h"

namespace mononerd {

namespace py = pybind11;

void bind_volume_render(py::module_& m) {
  namespace vr = volume_render;
  m.def("volume_render_forward", &vr::forward, py::kw_only(), py::arg("values"),
        py::arg("field"), py::arg("mode"), py::arg("beta"), py::arg("t"), py::arg("ray_norm"),
        py::arg("bg_value"), py::arg("bg_depth"), py::arg("out_values"), py::arg("out_depth"),
        py::arg("out_opacity"), py::arg("out_weights"), py::arg("out_kstop"),
        py::arg("out_pstop"), py::arg("num_threads"),
        "Fused volume rendering forward (csrc/volume_render/volume_render.h); returns\n"
        "whether a density was negative (density mode; an invalid input the caller rejects).");
  m.def("volume_render_backward", &vr::backward, py::kw_only(), py::arg("values"),
        py::arg("field"), py::arg("mode"), py::arg("beta"), py::arg("t"), py::arg("ray_norm"),
        py::arg("bg_value"), py::arg("bg_depth"), py::arg("kstop"), py::arg("pstop"),
        py::arg("g_values"), py::arg("g_depth"), py::arg("g_opacity"), py::arg("g_weights"),
        py::arg("grad_values"), py::arg("grad_field"), py::arg("num_threads"),
        "Fused volume rendering backward; returns dL/dbeta (0 in density mode).");
}

}  // namespace mononerd
