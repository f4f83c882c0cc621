// The one Python module of mode: mode._C. Every binding validates shapes, dtypes, contiguity and
// alignment before touching memory and raises ValueError / TypeError; it never crashes the
// interpreter. Compute runs with the GIL released.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <cstdint>
#include <sstream>
#include <string>
#include <vector>

#include "build_info.h"
#include "kernels/swiglu_ref.h"

namespace py = pybind11;

namespace {

constexpr int kMaxThreads = 1024;

std::string shape_str(const py::array& a) {
  std::ostringstream s;
  s << "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) s << (i ? ", " : "") << a.shape(i);
  s << (a.ndim() == 1 ? ",)" : ")");
  return s.str();
}

// Checks dtype, rank, C-contiguity and alignment; `shape` entries < 0 are free.
template <typename T>
void check_array(const py::array& a, const char* name, const std::vector<py::ssize_t>& shape) {
  if (!a.dtype().is(py::dtype::of<T>()))
    throw py::type_error(std::string(name) + ": expected dtype " +
                         std::string(py::str(py::dtype::of<T>())) + ", got " +
                         std::string(py::str(a.dtype())));
  if (a.ndim() != static_cast<py::ssize_t>(shape.size()))
    throw py::value_error(std::string(name) + ": expected " + std::to_string(shape.size()) +
                          " dimensions, got shape " + shape_str(a));
  for (size_t i = 0; i < shape.size(); ++i)
    if (shape[i] >= 0 && a.shape(i) != shape[i])
      throw py::value_error(std::string(name) + ": dimension " + std::to_string(i) +
                            " must be " + std::to_string(shape[i]) + ", got shape " +
                            shape_str(a));
  if (!(a.flags() & py::array::c_style))
    throw py::value_error(std::string(name) + ": must be C-contiguous (call .contiguous())");
  if (reinterpret_cast<std::uintptr_t>(a.data()) % alignof(T) != 0)
    throw py::value_error(std::string(name) + ": data pointer is not aligned to " +
                          std::to_string(alignof(T)) + " bytes");
}

py::array_t<float> swiglu_experts_ref(const py::array& x, const py::array& w_in,
                                      const py::array& b_in, const py::array& w_out,
                                      const py::array& ids, const py::array& weights,
                                      int num_threads) {
  check_array<float>(w_in, "w_in", {-1, -1, -1});
  const py::ssize_t E = w_in.shape(0), H2 = w_in.shape(1), D = w_in.shape(2);
  if (H2 % 2 != 0)
    throw py::value_error("w_in: dimension 1 (2*hidden) must be even, got shape " +
                          shape_str(w_in));
  const py::ssize_t H = H2 / 2;
  if (E == 0 || H == 0 || D == 0)
    throw py::value_error("w_in: n_experts, hidden and dim must be positive, got shape " +
                          shape_str(w_in));
  check_array<float>(b_in, "b_in", {E, H2});
  check_array<float>(w_out, "w_out", {E, D, H});
  check_array<float>(x, "x", {-1, D});
  check_array<int64_t>(ids, "ids", {-1});
  const py::ssize_t k = ids.shape(0);
  check_array<float>(weights, "weights", {k});
  if (k == 0 || k > E)
    throw py::value_error("ids: need between 1 and n_experts=" + std::to_string(E) +
                          " experts, got " + std::to_string(k));

  if (num_threads < 0 || num_threads > kMaxThreads)
    throw py::value_error("num_threads must be in [0, " + std::to_string(kMaxThreads) +
                          "] (0 = OpenMP default), got " + std::to_string(num_threads));

  const py::ssize_t T = x.shape(0);
  py::array_t<float> out({T, D});
  mode::ExpertBank bank;
  bank.w_in = static_cast<const float*>(w_in.data());
  bank.b_in = static_cast<const float*>(b_in.data());
  bank.w_out = static_cast<const float*>(w_out.data());
  bank.n_experts = E;
  bank.dim = D;
  bank.hidden = H;
  const auto* xp = static_cast<const float*>(x.data());
  const auto* idp = static_cast<const int64_t*>(ids.data());
  const auto* wp = static_cast<const float*>(weights.data());
  float* op = out.mutable_data();
  {
    py::gil_scoped_release release;
    mode::swiglu_experts_ref(xp, T, bank, idp, wp, k, op, num_threads);
  }
  return out;
}

}  // namespace

PYBIND11_MODULE(_C, m) {
  m.doc() = "mode's native kernels (CPU, no libtorch). Use them through mode.kernels.";
  m.def("build_info", &mode::build_info,
        "Compiler, compiled ISA flags, detected CPU features and OpenMP threads.");
  m.def("swiglu_experts_ref", &swiglu_experts_ref, py::arg("x"), py::arg("w_in"),
        py::arg("b_in"), py::arg("w_out"), py::arg("ids"), py::arg("weights"),
        py::arg("num_threads") = 0,
        "fp32 reference fused SwiGLU of the chosen experts: x [T, D], w_in [E, 2H, D], "
        "b_in [E, 2H], w_out [E, D, H], ids int64 [k], weights float32 [k] -> [T, D].");
}
