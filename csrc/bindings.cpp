// The one Python module of mode: mode._C. Every binding validates shapes, dtypes, contiguity and
// alignment before touching memory and raises ValueError / TypeError; it never crashes the
// interpreter. Compute runs with the GIL released.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <cmath>
#include <cstdint>
#include <sstream>
#include <string>
#include <vector>

#include "build_info.h"
#include "kernels/cached_block.h"
#include "kernels/denoiser_step.h"
#include "kernels/isa.h"
#include "kernels/packed.h"
#include "kernels/peak.h"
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

// An array from an argument that may be any object (None is handled by the caller): a ragged or
// non-numeric sequence cannot become one, and numpy's error is replaced by one naming `name`
// (array::ensure returns a null handle then; using it would dereference null).
py::array as_array(const py::object& o, const char* name) {
  py::array a = py::array::ensure(o);
  if (!a)
    throw py::type_error(std::string(name) + ": expected a numeric array, got a " +
                         std::string(py::str(py::type::handle_of(o).attr("__name__"))) +
                         " that numpy cannot turn into one (ragged or not numeric?)");
  return a;
}

// A bank of expert weights given as a tuple (w_in, b_in, w_out) of arrays.
py::tuple as_bank(const py::object& o, const char* name) {
  if (!py::isinstance<py::tuple>(o) || py::len(o) != 3)
    throw py::type_error(std::string(name) + ": expected a tuple (w_in, b_in, w_out)");
  return o.cast<py::tuple>();
}

void check_threads(int num_threads) {
  if (num_threads < 0 || num_threads > kMaxThreads)
    throw py::value_error("num_threads must be in [0, " + std::to_string(kMaxThreads) +
                          "] (0 = OpenMP default), got " + std::to_string(num_threads));
}

template <typename T>
std::vector<T> to_vector(const py::array& a, const char* name, const std::vector<py::ssize_t>& shape) {
  check_array<T>(a, name, shape);
  const auto* p = static_cast<const T*>(a.data());
  return std::vector<T>(p, p + a.size());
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

  check_threads(num_threads);

  const py::ssize_t T = x.shape(0);
  py::array_t<float> out({T, D});
  // Private copies: see packed_experts_forward.
  const std::vector<int64_t> id_copy = to_vector<int64_t>(ids, "ids", {k});
  const std::vector<float> w_copy = to_vector<float>(weights, "weights", {k});
  mode::ExpertBank bank;
  bank.w_in = static_cast<const float*>(w_in.data());
  bank.b_in = static_cast<const float*>(b_in.data());
  bank.w_out = static_cast<const float*>(w_out.data());
  bank.n_experts = E;
  bank.dim = D;
  bank.hidden = H;
  const auto* xp = static_cast<const float*>(x.data());
  float* op = out.mutable_data();
  {
    py::gil_scoped_release release;
    mode::swiglu_experts_ref(xp, T, bank, id_copy.data(), w_copy.data(), k, op, num_threads);
  }
  return out;
}

// A Linear layer's weight packed once (fp32 or bf16); forward(x, bias) = x W^T + bias.
class PackedLinear {
 public:
  PackedLinear(const py::array& weight, const std::string& dtype, const std::string& compute)
      : w_(make(weight, dtype, compute)) {}
  py::array_t<float> forward(const py::array& x, const py::object& bias, int num_threads) const {
    check_threads(num_threads);
    check_array<float>(x, "x", {-1, w_.cols()});
    const float* bp = nullptr;
    py::array b;
    if (!bias.is_none()) {
      b = as_array(bias, "bias");
      check_array<float>(b, "bias", {w_.rows()});
      bp = static_cast<const float*>(b.data());
    }
    const py::ssize_t M = x.shape(0);
    py::array_t<float> y({M, static_cast<py::ssize_t>(w_.rows())});
    const auto* xp = static_cast<const float*>(x.data());
    float* yp = y.mutable_data();
    {
      py::gil_scoped_release release;
      mode::packed_linear(xp, M, w_.cols(), w_, bp, yp, w_.rows(), num_threads);
    }
    return y;
  }
  const mode::PackedMatrix& matrix() const { return w_; }

 private:
  static mode::PackedMatrix make(const py::array& weight, const std::string& dtype,
                                 const std::string& compute) {
    check_array<float>(weight, "weight", {-1, -1});
    if (weight.shape(0) == 0 || weight.shape(1) == 0)
      throw py::value_error("weight: both dimensions must be positive, got shape " +
                            shape_str(weight));
    return mode::PackedMatrix(static_cast<const float*>(weight.data()), weight.shape(0),
                              weight.shape(1), mode::parse_weight_type(dtype), {},
                              mode::parse_compute(compute));
  }
  mode::PackedMatrix w_;
};

std::unique_ptr<mode::PackedExperts> make_packed_experts(const py::array& w_in,
                                                         const py::array& b_in,
                                                         const py::array& w_out,
                                                         const std::string& dtype,
                                                         const std::string& compute) {
  check_array<float>(w_in, "w_in", {-1, -1, -1});
  const py::ssize_t E = w_in.shape(0), H2 = w_in.shape(1), D = w_in.shape(2);
  if (H2 % 2 != 0 || E == 0 || H2 == 0 || D == 0)
    throw py::value_error("w_in: expected [n_experts, 2*hidden, dim] with positive sizes, got " +
                          shape_str(w_in));
  check_array<float>(b_in, "b_in", {E, H2});
  check_array<float>(w_out, "w_out", {E, D, H2 / 2});
  const auto type = mode::parse_weight_type(dtype);
  const auto prec = mode::parse_compute(compute);
  mode::layout_of(type, prec);                  // refuse a pair with no layout before packing
  const auto* wi = static_cast<const float*>(w_in.data());
  const auto* bi = static_cast<const float*>(b_in.data());
  const auto* wo = static_cast<const float*>(w_out.data());
  // Packing reads only the buffers the caller holds: other Python threads may run meanwhile
  // (about 3 s at the paper size).
  py::gil_scoped_release release;
  return std::make_unique<mode::PackedExperts>(wi, bi, wo, E, D, H2 / 2, type, prec);
}

py::array_t<float> packed_experts_forward(const mode::PackedExperts& self, const py::array& x,
                                          const py::array& ids, const py::array& weights,
                                          int num_threads) {
  check_threads(num_threads);
  check_array<float>(x, "x", {-1, self.dim()});
  check_array<int64_t>(ids, "ids", {-1});
  const py::ssize_t k = ids.shape(0);
  check_array<float>(weights, "weights", {k});
  if (k == 0 || k > self.n_experts())
    throw py::value_error("ids: need between 1 and n_experts=" +
                          std::to_string(self.n_experts()) + " experts, got " + std::to_string(k));
  const py::ssize_t M = x.shape(0);
  py::array_t<float> out({M, static_cast<py::ssize_t>(self.dim())});
  const auto* xp = static_cast<const float*>(x.data());
  // Private copies: with the GIL released another thread may change the caller's arrays, and the
  // kernel checks the ids once, then indexes the weights with them.
  const std::vector<int64_t> id_copy = to_vector<int64_t>(ids, "ids", {k});
  const std::vector<float> w_copy = to_vector<float>(weights, "weights", {k});
  float* op = out.mutable_data();
  {
    py::gil_scoped_release release;
    self.forward(xp, M, id_copy.data(), w_copy.data(), k, op, num_threads);
  }
  return out;
}


std::shared_ptr<mode::CachedBlock> make_cached_block(
    const py::array& qkv_w, const py::array& proj_w, const py::tuple& experts,
    const py::object& shared, const py::array& q_gain, const py::array& k_gain,
    const py::array& attn_gain, const py::array& qkv_bias, const py::array& mlp_gain,
    const py::object& mlp_shift, const py::array& ids, const py::array& weights, int64_t n_heads,
    float eps, bool prenorm, const std::string& dtype, const std::string& compute) {
  const auto type = mode::parse_weight_type(dtype);
  const auto prec = mode::parse_compute(compute);
  mode::layout_of(type, prec);
  if (!(eps > 0.0f) || !std::isfinite(eps))
    throw py::value_error("eps must be positive and finite, got " + std::to_string(eps));
  check_array<float>(attn_gain, "attn_gain", {-1, -1});
  const py::ssize_t S = attn_gain.shape(0), D = attn_gain.shape(1);
  if (S == 0 || D == 0) throw py::value_error("attn_gain: expected [steps, dim] with positive sizes");
  if (n_heads <= 0 || D % n_heads != 0)
    throw py::value_error("n_heads must be positive and divide dim=" + std::to_string(D));
  check_array<int64_t>(ids, "ids", {S, -1});
  const py::ssize_t k = ids.shape(1);
  mode::BlockConstants c;
  c.steps = S;
  c.dim = D;
  c.n_heads = n_heads;
  c.k = k;
  c.eps = eps;
  c.prenorm = prenorm;
  c.q_gain = to_vector<float>(q_gain, "q_gain", {D / n_heads});
  c.k_gain = to_vector<float>(k_gain, "k_gain", {D / n_heads});
  c.attn_gain = to_vector<float>(attn_gain, "attn_gain", {S, D});
  c.mlp_gain = to_vector<float>(mlp_gain, "mlp_gain", {S, D});
  c.qkv_bias = to_vector<float>(qkv_bias, "qkv_bias", {S, 3 * D});
  if (!mlp_shift.is_none())
    c.mlp_shift = to_vector<float>(as_array(mlp_shift, "mlp_shift"), "mlp_shift", {S, D});
  c.ids = to_vector<int64_t>(ids, "ids", {S, k});
  c.weights = to_vector<float>(weights, "weights", {S, k});
  for (float w : c.weights)
    if (!std::isfinite(w)) throw py::value_error("weights: router weights must be finite");
  check_array<float>(qkv_w, "qkv_w", {3 * D, D});
  check_array<float>(proj_w, "proj_w", {D, D});
  auto bank = [&](const py::object& o, const char* name) {
    const py::tuple t = as_bank(o, name);
    auto pe = make_packed_experts(as_array(t[0], "w_in"), as_array(t[1], "b_in"),
                                  as_array(t[2], "w_out"), dtype, compute);
    if (pe->dim() != D) throw py::value_error(std::string(name) + ": expert dim must be " + std::to_string(D));
    return pe;
  };
  auto routed = bank(experts, "experts");
  std::unique_ptr<mode::PackedExperts> shared_bank;
  if (!shared.is_none()) shared_bank = bank(shared, "shared");
  for (int64_t id : c.ids)
    if (id < 0 || id >= routed->n_experts())
      throw py::value_error("ids: expert id " + std::to_string(id) + " out of range [0, " +
                            std::to_string(routed->n_experts()) + ")");
  if (k > routed->n_experts()) throw py::value_error("ids: more experts per step than experts");
  const auto* qkv = static_cast<const float*>(qkv_w.data());
  const auto* proj = static_cast<const float*>(proj_w.data());
  py::gil_scoped_release release;
  return std::make_shared<mode::CachedBlock>(
      std::move(c), mode::PackedMatrix(qkv, 3 * D, D, type, {}, prec),
      mode::PackedMatrix(proj, D, D, type, {}, prec), std::move(routed), std::move(shared_bank));
}

void cached_block_forward(const mode::CachedBlock& self, py::array& h, int64_t batch,
                          int64_t tokens, int64_t step, int num_threads) {
  check_threads(num_threads);
  check_array<float>(h, "h", {-1, self.dim()});
  if (!h.writeable()) throw py::value_error("h: must be writeable (it is updated in place)");
  // (the product is formed only once tokens <= rows / batch rules out its overflow)
  if (batch < 0 || tokens <= 0 || (batch > 0 && tokens > h.shape(0) / batch) ||
      batch * tokens != h.shape(0))
    throw py::value_error("h: expected batch * tokens rows (batch=" + std::to_string(batch) +
                          ", tokens=" + std::to_string(tokens) + "), got " +
                          std::to_string(h.shape(0)));
  if (step < 0 || step >= self.steps())
    throw py::value_error("step " + std::to_string(step) + " outside [0, " +
                          std::to_string(self.steps()) + ")");
  float* hp = static_cast<float*>(h.mutable_data());
  py::gil_scoped_release release;
  self.forward(hp, batch, tokens, step, num_threads);
}

std::vector<float> finite_vector(const py::array& a, const char* name,
                                const std::vector<py::ssize_t>& shape) {
  auto v = to_vector<float>(a, name, shape);
  for (float f : v)
    if (!std::isfinite(f)) throw py::value_error(std::string(name) + ": must be finite");
  return v;
}

std::unique_ptr<mode::DenoiserStep> make_denoiser_step(
    const std::vector<std::shared_ptr<mode::CachedBlock>>& blocks, const py::array& action_w,
    const py::array& head_w, const py::array& head_b, const py::object& noise_token,
    const py::array& action_pos, const py::array& norm_gain, const py::array& c_skip,
    const py::array& c_out, const py::array& c_in, int64_t n_cond, float eps) {
  if (blocks.empty()) throw py::value_error("blocks: need at least one CachedBlock");
  for (const auto& b : blocks)
    if (!b) throw py::value_error("blocks: every entry must be a CachedBlock, got None");
  const py::ssize_t D = blocks[0]->dim(), S = blocks[0]->steps();
  for (const auto& b : blocks)
    if (b->dim() != D || b->steps() != S)
      throw py::value_error("blocks: every block must have dim " + std::to_string(D) + " and " +
                            std::to_string(S) + " steps");
  check_array<float>(action_w, "action_w", {D, -1});
  const py::ssize_t A = action_w.shape(1);
  check_array<float>(action_pos, "action_pos", {-1, D});
  if (A == 0 || action_pos.shape(0) == 0)
    throw py::value_error("action_w and action_pos: action_dim and horizon must be positive");
  check_array<float>(head_w, "head_w", {A, D});
  if (n_cond < 0) throw py::value_error("n_cond must be >= 0, got " + std::to_string(n_cond));
  if (!(eps > 0.0f) || !std::isfinite(eps)) throw py::value_error("eps must be positive and finite");
  mode::DenoiserConstants c;
  c.steps = S;
  c.dim = D;
  c.action_dim = A;
  c.horizon = action_pos.shape(0);
  c.n_cond = n_cond;
  c.eps = eps;
  c.c_skip = finite_vector(c_skip, "c_skip", {S});
  c.c_out = finite_vector(c_out, "c_out", {S});
  c.c_in = finite_vector(c_in, "c_in", {S});
  if (!noise_token.is_none())
    c.noise_token = finite_vector(as_array(noise_token, "noise_token"), "noise_token", {S, D});
  c.action_pos = finite_vector(action_pos, "action_pos", {c.horizon, D});
  c.norm_gain = finite_vector(norm_gain, "norm_gain", {D});
  c.head_bias = finite_vector(head_b, "head_b", {A});
  std::vector<std::shared_ptr<const mode::CachedBlock>> owned(blocks.begin(), blocks.end());
  return std::make_unique<mode::DenoiserStep>(
      std::move(c), mode::PackedMatrix(static_cast<const float*>(action_w.data()), D, A,
                                       mode::WeightType::kF32),
      mode::PackedMatrix(static_cast<const float*>(head_w.data()), A, D, mode::WeightType::kF32),
      std::move(owned));
}

py::array_t<float> denoiser_step_forward(const mode::DenoiserStep& self, const py::array& x,
                                           const py::array& cond, int64_t step,
                                           int num_threads) {
  check_threads(num_threads);
  const auto& c = self.constants();
  check_array<float>(x, "x", {-1, c.horizon, c.action_dim});
  const py::ssize_t B = x.shape(0);
  check_array<float>(cond, "cond", {B, c.n_cond, c.dim});
  if (step < 0 || step >= c.steps)
    throw py::value_error("step " + std::to_string(step) + " outside [0, " +
                          std::to_string(c.steps) + ")");
  py::array_t<float> out({B, static_cast<py::ssize_t>(c.horizon),
                          static_cast<py::ssize_t>(c.action_dim)});
  const auto* xp = static_cast<const float*>(x.data());
  const auto* cp = static_cast<const float*>(cond.data());
  float* op = out.mutable_data();
  {
    py::gil_scoped_release release;
    self.forward(xp, cp, B, step, op, num_threads);
  }
  return out;
}

// The layout of a dot-product compute precision ("bfloat16": pairs, "int8": quads).
mode::Layout dot_layout(const std::string& compute) {
  const auto c = mode::parse_compute(compute);
  if (c == mode::Compute::kF32)
    throw std::invalid_argument("compute='float32' has no dot kernel (it runs at the kernel "
                                "level, set_kernel_isa); choose 'bfloat16' or 'int8'");
  return c == mode::Compute::kBF16 ? mode::Layout::kPairs : mode::Layout::kQuads;
}

}  // namespace

PYBIND11_MODULE(_C, m) {
  m.doc() = "mode's native kernels (CPU, no libtorch). Use them through mode.inference.native.";
  // A bad MODE_KERNEL_ISA fails the import with the valid names, before any kernel runs.
  mode::init_kernel_isa();
  m.def("build_info", &mode::build_info,
        "Compiler, compiled ISA flags, detected CPU features and OpenMP threads.");
  m.def("swiglu_experts_ref", &swiglu_experts_ref, py::arg("x"), py::arg("w_in"),
        py::arg("b_in"), py::arg("w_out"), py::arg("ids"), py::arg("weights"),
        py::arg("num_threads") = 0,
        "fp32 reference fused SwiGLU of the chosen experts: x [T, D], w_in [E, 2H, D], "
        "b_in [E, 2H], w_out [E, D, H], ids int64 [k], weights float32 [k] -> [T, D].");
  m.def("kernel_isa", &mode::kernel_isa, "The micro-kernel the packed kernels dispatch to.");
  m.def("set_kernel_isa", &mode::set_kernel_isa, py::arg("isa"),
        "Force 'generic', 'avx2', 'avx512' or 'amx' packed kernels ('auto': the highest usable, or "
        "MODE_KERNEL_ISA); a level this CPU cannot run raises ValueError.");
  m.def("available_isas", &mode::available_isas,
        "The kernel levels this CPU and OS can run, lowest first.");
  m.def("compiled_isas", &mode::compiled_isas, "The kernel levels compiled into this build.");
  m.def("dot_kernel", [](const std::string& compute) {
        const auto c = mode::parse_compute(compute);
        return c == mode::Compute::kF32 ? mode::dot_kernel_name(mode::Layout::kRows)
                                        : mode::dot_kernel_name(dot_layout(compute));
      }, py::arg("compute"),
        "The kernel a compute precision runs on at the active level ('generic' when this CPU "
        "has no instruction for it).");
  m.def("available_dot_kernels", [](const std::string& compute) {
        return mode::available_dot_kernels(dot_layout(compute));
      }, py::arg("compute"),
        "The kernels 'bfloat16' or 'int8' compute can run on here, slowest first.");
  m.def("set_dot_kernel", [](const std::string& compute, const std::string& name) {
        mode::set_dot_kernel(dot_layout(compute), name);
      }, py::arg("compute"), py::arg("name"),
        "Force the kernel of 'bfloat16' or 'int8' compute ('auto': the active level's choice); "
        "an unknown name or one this CPU cannot run raises ValueError.");

  m.def("peak_rate", [](const std::string& mix, int64_t iterations, int num_threads) {
        mode::PeakRate r;
        {
          py::gil_scoped_release release;
          r = mode::peak_rate(mix, iterations, num_threads);
        }
        py::dict out;
        out["macs_per_s"] = r.macs_per_s;
        out["seconds"] = r.seconds;
        out["threads"] = r.threads;
        out["macs_per_iteration"] = r.macs_per_iteration;
        out["checksum"] = r.checksum;
        return out;
      }, py::arg("mix"), py::arg("iterations"), py::arg("num_threads") = 0,
        "Multiply-adds per second of a dot kernel's instruction mix on registers only (the "
        "compute floor of bench/bench_floors.py), summed over num_threads (0: OpenMP's default).");
  m.def("peak_checksum", &mode::peak_checksum, py::arg("mix"), py::arg("iterations"),
        py::arg("threads"), "The checksum peak_rate must return for these arguments.");
  m.def("peak_mixes", &mode::peak_mixes, "The peak_rate mixes this CPU runs.");

  py::class_<PackedLinear>(m, "PackedLinear")
      .def(py::init<const py::array&, const std::string&, const std::string&>(),
           py::arg("weight"), py::arg("dtype") = "float32", py::arg("compute") = "float32",
           "Pack a Linear weight [N, K] (fp32) once, stored as 'float32', 'bfloat16' or 'int8' "
           "(per-row scales); compute 'float32' (widened weights), 'bfloat16' (bf16 "
           "activations, needs bfloat16 weights) or 'int8' (W8A8, needs int8 weights).")
      .def("forward", &PackedLinear::forward, py::arg("x"), py::arg("bias") = py::none(),
           py::arg("num_threads") = 0, "x [M, K] float32 (+ bias [N]) -> [M, N] float32.")
      .def_property_readonly("shape", [](const PackedLinear& p) {
        return py::make_tuple(p.matrix().rows(), p.matrix().cols());
      })
      .def_property_readonly("dtype", [](const PackedLinear& p) {
        return mode::weight_type_name(p.matrix().type());
      })
      .def_property_readonly("layout", [](const PackedLinear& p) {
        const auto l = p.matrix().layout();
        return std::string(l == mode::Layout::kRows ? "rows" : l == mode::Layout::kPairs ? "pairs"
                                                                                        : "quads");
      })
      .def_property_readonly("kernel", [](const PackedLinear& p) {
        return std::string(p.matrix().kernels().name);
      }, "The panel kernel this weight runs with, fixed when it was packed.")
      .def_property_readonly("nbytes", [](const PackedLinear& p) { return p.matrix().nbytes(); });

  py::class_<mode::PackedExperts>(m, "PackedExperts")
      .def(py::init(&make_packed_experts), py::arg("w_in"), py::arg("b_in"), py::arg("w_out"),
           py::arg("dtype") = "float32", py::arg("compute") = "float32",
           "Pack an expert bank (w_in [E, 2H, D], b_in [E, 2H], w_out [E, D, H]) once.")
      .def("forward", &packed_experts_forward, py::arg("x"), py::arg("ids"), py::arg("weights"),
           py::arg("num_threads") = 0,
           "Fused SwiGLU of the chosen experts: x [M, D], ids int64 [k], weights float32 [k].")
      .def_property_readonly("n_experts", &mode::PackedExperts::n_experts)
      .def_property_readonly("dim", &mode::PackedExperts::dim)
      .def_property_readonly("hidden", &mode::PackedExperts::hidden)
      .def_property_readonly("dtype", [](const mode::PackedExperts& p) {
        return mode::weight_type_name(p.type());
      })
      .def_property_readonly("kernel", [](const mode::PackedExperts& p) {
        return std::string(p.kernels().name);
      }, "The panel kernel these experts run with, fixed when they were packed.")
      .def_property_readonly("nbytes", &mode::PackedExperts::nbytes);

  py::class_<mode::CachedBlock, std::shared_ptr<mode::CachedBlock>>(m, "CachedBlock")
      .def(py::init(&make_cached_block), py::arg("qkv_w"), py::arg("proj_w"), py::arg("experts"),
           py::arg("shared"), py::arg("q_gain"), py::arg("k_gain"), py::arg("attn_gain"),
           py::arg("qkv_bias"), py::arg("mlp_gain"), py::arg("mlp_shift"), py::arg("ids"),
           py::arg("weights"), py::arg("n_heads"), py::arg("eps"), py::arg("prenorm"),
           py::arg("dtype") = "float32", py::arg("compute") = "float32",
           "A transformer block compiled for a schedule: packed weights + per-step folds.")
      .def("forward", &cached_block_forward, py::arg("h"), py::arg("batch"), py::arg("tokens"),
           py::arg("step"), py::arg("num_threads") = 0,
           "Update the residual stream h [batch * tokens, dim] in place for one denoising step.")
      .def_property_readonly("steps", &mode::CachedBlock::steps)
      .def_property_readonly("kernel", [](const mode::CachedBlock& b) {
        return std::string(b.kernel_name());
      }, "The experts' panel kernel, fixed when the block was packed.")
      .def_property_readonly("nbytes", &mode::CachedBlock::nbytes);

  py::class_<mode::DenoiserStep>(m, "DenoiserStep")
      .def(py::init(&make_denoiser_step), py::arg("blocks"), py::arg("action_w"),
           py::arg("head_w"), py::arg("head_b"), py::arg("noise_token"), py::arg("action_pos"),
           py::arg("norm_gain"), py::arg("c_skip"), py::arg("c_out"), py::arg("c_in"),
           py::arg("n_cond"), py::arg("eps"),
           "One denoising step of the cached model in one call: token embedding, the blocks "
           "(shared with their CachedBlock objects), final RMSNorm, head and EDM skip.")
      .def("forward", &denoiser_step_forward, py::arg("x"), py::arg("cond"), py::arg("step"),
           py::arg("num_threads") = 0,
           "x [B, horizon, action_dim], cond [B, n_cond, dim] -> D(x; sigma_step) [B, horizon, "
           "action_dim].")
      .def_property_readonly("steps", [](const mode::DenoiserStep& d) { return d.constants().steps; })
      .def_property_readonly("tokens", &mode::DenoiserStep::tokens)
      .def_property_readonly("nbytes", &mode::DenoiserStep::nbytes);
}
