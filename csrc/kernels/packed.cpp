// Packing (PackedMatrix, PackedExperts) and the threaded drivers over the micro-kernels.
#include "kernels/packed.h"

#include <omp.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>

#include "kernels/bf16.h"
#include "kernels/check.h"
#include "kernels/int8.h"
#include "kernels/isa.h"
#include "kernels/scratch.h"
#include "kernels/microkernels.h"

namespace mode {
namespace {

size_t element_size(WeightType t) {
  return t == WeightType::kF32 ? 4 : t == WeightType::kBF16 ? 2 : 1;
}

// The one decision of which kernel a pairs / quads panel runs on: the dispatch, the activation
// form prepare_rows stores (u8 for the VNNI kernels) and dot_kernel_name all ask it. At the active
// level, the fastest usable kernel of that level or below; set_dot_kernel overrides it (tests, A/B
// benchmarks).
enum class DotKernel { kGeneric, kAvx2, kAvxVnni, kAvx512, kAmx };
constexpr DotKernel kAllDot[] = {DotKernel::kGeneric, DotKernel::kAvx2, DotKernel::kAvxVnni,
                                 DotKernel::kAvx512, DotKernel::kAmx};

// -1: automatic; otherwise the forced DotKernel, one setting per layout (pairs, quads).
std::atomic<int> g_forced_dot[2] = {-1, -1};

int layout_slot(Layout layout) {
  require(layout != Layout::kRows, "dot kernels serve the pairs and quads layouts only");
  return layout == Layout::kPairs ? 0 : 1;
}

const char* dot_name(DotKernel k, Layout layout) {
  switch (k) {
    case DotKernel::kAmx: return "amx";
    case DotKernel::kAvx512: return layout == Layout::kPairs ? "avx512_bf16" : "avx512_vnni";
    case DotKernel::kAvxVnni: return "avx_vnni";
    case DotKernel::kAvx2: return "avx2";
    case DotKernel::kGeneric: break;
  }
  return "generic";
}

// Whether kernel k exists for the layout at all: AVX-VNNI has an int8 product only.
bool dot_exists(DotKernel k, Layout layout) {
  return k != DotKernel::kAvxVnni || layout == Layout::kQuads;
}

// Whether this CPU runs kernel k on the layout, and the level it belongs to.
bool dot_usable(DotKernel k, Layout layout) {
  if (!dot_exists(k, layout)) return false;
  const CpuFeatures& f = cpu_features();
  switch (k) {
    case DotKernel::kGeneric: return true;
    case DotKernel::kAvx2: return isa_usable(kAvx2);
    case DotKernel::kAvxVnni: return isa_usable(kAvx2) && f.avx_vnni;
    case DotKernel::kAvx512:
      return isa_usable(kAvx512) && (layout == Layout::kPairs ? f.avx512_bf16 : f.avx512_vnni);
    case DotKernel::kAmx: return isa_usable(kAmx);
  }
  return false;
}

Isa dot_level(DotKernel k) {
  switch (k) {
    case DotKernel::kAmx: return kAmx;
    case DotKernel::kAvx512: return kAvx512;
    case DotKernel::kAvxVnni:
    case DotKernel::kAvx2: return kAvx2;
    case DotKernel::kGeneric: break;
  }
  return kGeneric;
}

DotKernel dot_kernel(Layout layout) {
  const int forced = g_forced_dot[layout_slot(layout)].load(std::memory_order_relaxed);
  if (forced >= 0) return static_cast<DotKernel>(forced);
  const Isa isa = active_isa();
  for (int i = 4; i > 0; --i)
    if (dot_level(kAllDot[i]) <= isa && dot_usable(kAllDot[i], layout)) return kAllDot[i];
  return DotKernel::kGeneric;
}

bool unsigned_activations(DotKernel k) {
  return k == DotKernel::kAvx512 || k == DotKernel::kAvxVnni;
}

void swiglu_epilogue(const float* acc, int64_t m, const float* bias, float weight, float* dst,
                     int64_t ld) {
#ifdef MODE_X86
  // AVX-512 CPUs have AVX2: the 8-wide epilogue serves both (its [8 value | 8 gate] halves).
  if (active_isa() >= kAvx2) return swiglu_epilogue_avx2(acc, m, bias, weight, dst, ld);
#endif
  swiglu_epilogue_generic(acc, m, bias, weight, dst, ld);
}

// Rows per job: large batches are cut into row blocks so a thread's slice of the activations
// stays in cache while it sweeps the weight panels (one block at batch 1). Blocks are of equal
// size (126 rows: two of 63, not 120 + 6, which gave one thread 20x the other's work).
constexpr int64_t kBlockM = 120;

int64_t block_rows(int64_t m) {
  const int64_t blocks = (m + kBlockM - 1) / kBlockM;
  return (m + blocks - 1) / blocks;
}

// The calling thread's prepared activations, at least n of them, kept between calls so that a warm
// call reuses their vectors' capacity (slot 0: packed_linear; 1: the experts' input; 2 + j: the
// hidden activations of chosen expert j).
std::vector<PreparedRows>& prepared_slots(size_t n) {
  thread_local std::vector<PreparedRows> slots;
  if (slots.size() < n) slots.resize(n);
  return slots;
}

int resolve_threads(int num_threads, int64_t work) {
  const int nt = num_threads > 0 ? num_threads : omp_get_max_threads();
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(nt, work)));
}

}  // namespace

WeightType parse_weight_type(const std::string& name) {
  if (name == "float32") return WeightType::kF32;
  if (name == "bfloat16") return WeightType::kBF16;
  if (name == "int8") return WeightType::kI8;
  throw std::invalid_argument("weight format must be 'float32', 'bfloat16' or 'int8', got '" +
                              name + "'");
}

std::string weight_type_name(WeightType t) {
  return t == WeightType::kF32 ? "float32" : t == WeightType::kBF16 ? "bfloat16" : "int8";
}

Compute parse_compute(const std::string& name) {
  if (name == "float32") return Compute::kF32;
  if (name == "bfloat16") return Compute::kBF16;
  if (name == "int8") return Compute::kI8;
  throw std::invalid_argument("compute precision must be 'float32', 'bfloat16' or 'int8', got '" +
                              name + "'");
}

std::string compute_name(Compute c) {
  return c == Compute::kF32 ? "float32" : c == Compute::kBF16 ? "bfloat16" : "int8";
}

Layout layout_of(WeightType type, Compute compute) {
  if (compute == Compute::kF32) return Layout::kRows;
  if (compute == Compute::kBF16 && type == WeightType::kBF16) return Layout::kPairs;
  if (compute == Compute::kI8 && type == WeightType::kI8) return Layout::kQuads;
  throw std::invalid_argument("compute='" + compute_name(compute) + "' needs weights='" +
                              compute_name(compute) + "', got weights='" +
                              weight_type_name(type) + "'");
}

int64_t padded_cols(Layout layout, int64_t k) {
  const int64_t q = layout == Layout::kPairs ? 32 : layout == Layout::kQuads ? 64 : 1;
  return (k + q - 1) / q * q;
}

void prepare_rows(const float* x, int64_t m, int64_t ldx, int64_t k, Layout layout,
                  PreparedRows& out, int num_threads) {
  require(layout != Layout::kRows, "prepare_rows: the rows layout reads fp32 activations");
  const int64_t kp = padded_cols(layout, k);
  out.layout = layout;
  out.m = m;
  out.kp = kp;
  const DotKernel kernel = dot_kernel(layout);
  out.kernel = static_cast<int>(kernel);
  // Rows in parallel once there is enough work (batch 8's down-projection: 112 x 8192 values);
  // nothing inside the loops throws: a non-finite row is flagged and refused afterwards.
  const int nt = m * k >= (1 << 16) ? resolve_threads(num_threads, m) : 1;
  // The row kernels of the active level (the same bits as the scalar rule, kernels/
  // microkernels.h); the scalar loops cost ~0.5 ms per layer at batch 1 on the paper preset.
  float (*quantize)(const float*, int64_t, bool, int8_t*, bool*) = quantize_row_generic;
  void (*to_bf16_row)(const float*, int64_t, uint16_t*) = bf16_row_generic;
#ifdef MODE_X86
  const Isa isa = active_isa();
  if (isa >= kAvx512) {
    quantize = quantize_row_avx512;
    to_bf16_row = bf16_row_avx512;
  } else if (isa == kAvx2) {
    quantize = quantize_row_avx2;
    to_bf16_row = bf16_row_avx2;
  }
#endif
  if (layout == Layout::kPairs) {
    out.bf16.assign(static_cast<size_t>(m * kp), 0);
#pragma omp parallel for num_threads(nt) schedule(static)
    for (int64_t r = 0; r < m; ++r) to_bf16_row(x + r * ldx, k, out.bf16.data() + r * kp);
    return;
  }
  // The VNNI kernels multiply u8 by s8: store q + 128 (q XOR 0x80) when one of them is to run.
  out.unsigned_q = unsigned_activations(kernel);
  out.q.assign(static_cast<size_t>(m * kp), out.unsigned_q ? int8_t(-128) : int8_t(0));
  out.scale.assign(static_cast<size_t>(m), 0.0f);
  std::vector<char>& finite = out.finite;
  finite.assign(static_cast<size_t>(m), 1);
#pragma omp parallel for num_threads(nt) schedule(static)
  for (int64_t r = 0; r < m; ++r) {
    bool ok = true;
    const float amax = quantize(x + r * ldx, k, out.unsigned_q, out.q.data() + r * kp, &ok);
    finite[r] = ok;
    out.scale[r] = int8_scale(amax);
  }
  for (int64_t r = 0; r < m; ++r)
    require(finite[r], [&] {
      return "int8 compute: activations must be finite (row " + std::to_string(r) + ")";
    });
}

PackedMatrix::PackedMatrix(const float* src, int64_t n, int64_t k, WeightType type,
                           const std::vector<int64_t>& rows, Compute compute)
    : rows_(rows.empty() ? n : static_cast<int64_t>(rows.size())), cols_(k), type_(type),
      layout_(layout_of(type, compute)) {
  require(n > 0 && k > 0 && rows_ > 0, "PackedMatrix: sizes must be positive");
  kp_ = padded_cols(layout_, k);
  require(layout_ != Layout::kQuads || kp_ <= kMaxInt8Cols, [&] {
    return "int8 compute: " + std::to_string(k) + " input columns exceed " +
           std::to_string(kMaxInt8Cols) + ", the most for which the int32 sums are exact";
  });
  panels_ = (rows_ + kPanel - 1) / kPanel;
  const size_t elem = element_size(type);
  bytes_ = static_cast<size_t>(panels_) * kp_ * kPanel * elem;
  const size_t alloc = (bytes_ + 63) / 64 * 64;
  data_.reset(static_cast<uint8_t*>(std::aligned_alloc(64, alloc)));
  require(data_ != nullptr, "PackedMatrix: out of memory");
  if (type == WeightType::kI8) {
    scales_.assign(static_cast<size_t>(panels_) * kPanel, 0.0f);
    bytes_ += scales_.size() * sizeof(float);
  }
  if (layout_ == Layout::kQuads) {
    col_sums_.assign(static_cast<size_t>(panels_) * kPanel, 0);
    bytes_ += col_sums_.size() * sizeof(int32_t);
  }
  std::memset(data_.get(), 0, alloc);                 // the K padding of pairs and quads
  // rows: [K][16]; pairs: [K/2][16][2]; quads: [K/4][16][4] (per panel of kp columns).
  const int64_t g = layout_ == Layout::kPairs ? 2 : layout_ == Layout::kQuads ? 4 : 1;
  for (int64_t p = 0; p < panels_; ++p) {
    for (int64_t j = 0; j < kPanel; ++j) {
      const int64_t r = p * kPanel + j;
      int64_t s = r < rows_ ? (rows.empty() ? r : rows[r]) : -1;
      require(s < n, "PackedMatrix: source row out of range");
      float inv = 0.0f;
      if (type == WeightType::kI8 && s >= 0) {
        float amax = 0.0f;
        for (int64_t c = 0; c < k; ++c) {
          // std::max drops a NaN, so every value is checked, not the maximum.
          require(std::isfinite(src[s * k + c]), [&] {
            return "PackedMatrix: int8 weights must be finite (row " + std::to_string(s) +
                   ", column " + std::to_string(c) + ")";
          });
          amax = std::max(amax, std::fabs(src[s * k + c]));
        }
        scales_[r] = int8_scale(amax);
        inv = int8_inverse_scale(amax);
      }
      for (int64_t c = 0; c < k; ++c) {
        const float v = s >= 0 ? src[s * k + c] : 0.0f;
        const size_t at = static_cast<size_t>(p) * kp_ * kPanel +
                          static_cast<size_t>(c / g) * g * kPanel + j * g + c % g;
        if (type == WeightType::kF32) {
          reinterpret_cast<float*>(data_.get())[at] = v;
        } else if (type == WeightType::kBF16) {
          reinterpret_cast<uint16_t*>(data_.get())[at] = to_bf16(v);
        } else {
          const int8_t qi = quantize_int8(v, inv);
          reinterpret_cast<int8_t*>(data_.get())[at] = qi;
          if (layout_ == Layout::kQuads) col_sums_[r] += qi;
        }
      }
    }
  }
}

const void* PackedMatrix::panel(int64_t p) const {
  return data_.get() + static_cast<size_t>(p) * kp_ * kPanel * element_size(type_);
}

void panel_kernel(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w,
                  int64_t panel, float* acc, bool accumulate) {
  const int64_t kp = w.cols_padded();
  // The kernel prepare_rows chose (one decision per call, and the activations' form follows it).
  [[maybe_unused]] const DotKernel kernel = static_cast<DotKernel>(x.kernel);
  if (w.layout() == Layout::kPairs) {
    const uint16_t* xr = x.bf16.data() + r0 * kp;
    const uint16_t* p = static_cast<const uint16_t*>(w.panel(panel));
#ifdef MODE_X86
    if (kernel == DotKernel::kAmx) return pairs_amx(xr, m, kp, p, kp, acc, accumulate);
    if (kernel == DotKernel::kAvx512) return pairs_avx512bf16(xr, m, kp, p, kp, acc, accumulate);
    if (kernel == DotKernel::kAvx2) return pairs_avx2(xr, m, kp, p, kp, acc, accumulate);
#endif
    return pairs_generic(xr, m, kp, p, kp, acc, accumulate);
  }
  const int8_t* xq = x.q.data() + r0 * kp;
  const int8_t* p = static_cast<const int8_t*>(w.panel(panel));
  const float* xs = x.scale.data() + r0;
#ifdef MODE_X86
  const uint8_t* xu = reinterpret_cast<const uint8_t*>(xq);   // u8 = q + 128 for the VNNI kernels
  if (kernel == DotKernel::kAvxVnni)
    return quads_avxvnni(xu, m, kp, xs, p, kp, w.col_sums(panel), w.scales(panel), acc,
                         accumulate);
  if (kernel == DotKernel::kAvx512)
    return quads_avx512vnni(xu, m, kp, xs, p, kp, w.col_sums(panel), w.scales(panel), acc,
                            accumulate);
  if (kernel == DotKernel::kAmx)
    return quads_amx(xq, m, kp, xs, p, kp, w.scales(panel), acc, accumulate);
  if (kernel == DotKernel::kAvx2)
    return quads_avx2(xq, m, kp, xs, p, kp, w.scales(panel), acc, accumulate);
#endif
  quads_generic(xq, m, kp, xs, p, kp, w.scales(panel), acc, accumulate);
}

std::string dot_kernel_name(Layout layout) {
  if (layout == Layout::kRows) return isa_name(active_isa());
  return dot_name(dot_kernel(layout), layout);
}

std::vector<std::string> available_dot_kernels(Layout layout) {
  std::vector<std::string> out;
  for (DotKernel k : kAllDot)
    if (dot_usable(k, layout)) out.push_back(dot_name(k, layout));
  return out;
}

void set_dot_kernel(Layout layout, const std::string& name) {
  const int slot = layout_slot(layout);
  if (name == "auto") {
    g_forced_dot[slot].store(-1);
    return;
  }
  for (DotKernel k : kAllDot)
    if (dot_exists(k, layout) && name == dot_name(k, layout)) {
      require(dot_usable(k, layout), "this CPU cannot run the " + name + " dot kernel");
      g_forced_dot[slot].store(static_cast<int>(k));
      return;
    }
  std::string known = "'auto'";
  for (DotKernel k : kAllDot)
    if (dot_exists(k, layout)) known += std::string(", '") + dot_name(k, layout) + "'";
  require(false, "unknown dot kernel '" + name + "'; choose from " + known);
}

void release_tiles() {
#ifdef MODE_X86
  // The AMX kernels may run below the amx level (set_dot_kernel), so the CPU decides, not the
  // level; amx_release is a no-op on a thread that holds no tile configuration.
  static const bool amx = isa_usable(kAmx);
  if (amx) amx_release();
#endif
}

void panel_kernel(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w, int64_t panel,
                  float* acc, bool accumulate) {
  const int64_t K = w.cols();
  const void* p = w.panel(panel);
  const float* sc = w.scales(panel);
#ifdef MODE_X86
  require(w.layout() == Layout::kRows, "panel_kernel: a pairs / quads panel needs PreparedRows");
  const Isa isa = active_isa();
  if (isa >= kAvx512) {               // AMX CPUs run the rows layout on the AVX-512 kernel
    if (w.type() == WeightType::kF32)
      return panel_avx512(x, m, ldx, static_cast<const float*>(p), K, acc, accumulate, sc);
    if (w.type() == WeightType::kBF16)
      return panel_avx512(x, m, ldx, static_cast<const uint16_t*>(p), K, acc, accumulate, sc);
    return panel_avx512(x, m, ldx, static_cast<const int8_t*>(p), K, acc, accumulate, sc);
  }
  if (isa == kAvx2) {
    if (w.type() == WeightType::kF32)
      return panel_avx2(x, m, ldx, static_cast<const float*>(p), K, acc, accumulate, sc);
    if (w.type() == WeightType::kBF16)
      return panel_avx2(x, m, ldx, static_cast<const uint16_t*>(p), K, acc, accumulate, sc);
    return panel_avx2(x, m, ldx, static_cast<const int8_t*>(p), K, acc, accumulate, sc);
  }
#endif
  if (w.type() == WeightType::kF32)
    return panel_generic(x, m, ldx, static_cast<const float*>(p), K, acc, accumulate, sc);
  if (w.type() == WeightType::kBF16)
    return panel_generic(x, m, ldx, static_cast<const uint16_t*>(p), K, acc, accumulate, sc);
  panel_generic(x, m, ldx, static_cast<const int8_t*>(p), K, acc, accumulate, sc);
}

namespace {

// Panels per job: the AMX kernels take two panels per tile pass (each A tile then serves two B
// tiles); every other kernel runs one panel per job, as it always has.
int64_t group_size(bool dot, const PreparedRows& x) {
  return dot && static_cast<DotKernel>(x.kernel) == DotKernel::kAmx ? 2 : 1;
}

// Panels p .. p + np - 1 (np <= group_size) into acc + i * stride: rows [r0, r0 + m) of the
// prepared activations (dot layouts) or of x (rows layout, x already offset to row r0).
void panel_group(bool dot, const PreparedRows& px, const float* x, int64_t ldx, int64_t r0,
                 int64_t m, const PackedMatrix& w, int64_t p, int64_t np, float* acc,
                 int64_t stride, bool accumulate) {
#ifdef MODE_X86
  if (np == 2) {                      // group_size said AMX
    const int64_t kp = w.cols_padded();
    if (w.layout() == Layout::kPairs)
      return pairs_amx2(px.bf16.data() + r0 * kp, m, kp,
                        static_cast<const uint16_t*>(w.panel(p)),
                        static_cast<const uint16_t*>(w.panel(p + 1)), kp, acc, acc + stride,
                        accumulate);
    return quads_amx2(px.q.data() + r0 * kp, m, kp, px.scale.data() + r0,
                      static_cast<const int8_t*>(w.panel(p)),
                      static_cast<const int8_t*>(w.panel(p + 1)), kp, w.scales(p),
                      w.scales(p + 1), acc, acc + stride, accumulate);
  }
#endif
  for (int64_t i = 0; i < np; ++i) {
    if (dot)
      panel_kernel(px, r0, m, w, p + i, acc + i * stride, accumulate);
    else
      panel_kernel(x, m, ldx, w, p + i, acc + i * stride, accumulate);
  }
}

}  // namespace

void packed_linear(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w,
                   const float* bias, float* y, int64_t ldy, int num_threads) {
  require(m >= 0, "packed_linear: negative row count");
  if (m == 0) return;
  const int64_t N = w.rows(), panels = w.panels();
  const int64_t mb = block_rows(m), blocks = (m + mb - 1) / mb;
  const bool dot = w.layout() != Layout::kRows;
  PreparedRows& prepared = prepared_slots(1)[0];
  if (dot) prepare_rows(x, m, ldx, w.cols(), w.layout(), prepared, num_threads);
  const int64_t G = group_size(dot, prepared), groups = (panels + G - 1) / G;
  const int nt = resolve_threads(num_threads, blocks * groups);
  // Per-thread accumulators ([G][mb][16] each) and prepared activations made here: nothing may
  // throw inside the parallel region.
  const size_t per_thread = static_cast<size_t>(G * mb * kPanel);
  float* accs = scratch(Slot::kLinearAcc, nt * per_thread);
#pragma omp parallel num_threads(nt)
  {
    float* acc = accs + omp_get_thread_num() * per_thread;
    // Jobs run row-block-major, so each thread keeps its rows of x in cache across panels.
#pragma omp for schedule(static)
    for (int64_t job = 0; job < blocks * groups; ++job) {
      const int64_t p0 = (job % groups) * G, m0 = (job / groups) * mb;
      const int64_t mc = std::min(mb, m - m0), np = std::min(G, panels - p0);
      panel_group(dot, prepared, x + m0 * ldx, ldx, m0, mc, w, p0, np, acc, mb * kPanel, false);
      for (int64_t i = 0; i < np; ++i) {
        const float* a = acc + i * mb * kPanel;
        const int64_t n0 = (p0 + i) * kPanel, nv = std::min<int64_t>(kPanel, N - n0);
        for (int64_t r = 0; r < mc; ++r)
          for (int64_t j = 0; j < nv; ++j)
            y[(m0 + r) * ldy + n0 + j] = a[r * kPanel + j] + (bias ? bias[n0 + j] : 0.0f);
      }
    }
    release_tiles();
  }
}

PackedExperts::PackedExperts(const float* w_in, const float* b_in, const float* w_out,
                             int64_t n_experts, int64_t dim, int64_t hidden, WeightType type,
                             Compute compute)
    : dim_(dim), hidden_(hidden), hidden_padded_((hidden + 7) / 8 * 8), type_(type),
      compute_(compute) {
  require(n_experts > 0 && dim > 0 && hidden > 0, "PackedExperts: sizes must be positive");
  const int64_t H = hidden, Hp = hidden_padded_;
  // Up-projection rows, panel by panel: [value 8p..8p+7 | gate 8p..8p+7]; -1 pads past H.
  std::vector<int64_t> rows(2 * Hp);
  for (int64_t r = 0; r < 2 * Hp; ++r) {
    const int64_t p = r / kPanel, c = r % kPanel, h = 8 * p + c % 8;
    rows[r] = h >= H ? -1 : (c < 8 ? h : H + h);
  }
  std::vector<float> down_padded(static_cast<size_t>(dim) * Hp);
  for (int64_t e = 0; e < n_experts; ++e) {
    up_.emplace_back(w_in + e * 2 * H * dim, 2 * H, dim, type, rows, compute);
    std::vector<float> bias(2 * Hp);
    for (int64_t r = 0; r < 2 * Hp; ++r) bias[r] = rows[r] >= 0 ? b_in[e * 2 * H + rows[r]] : 0.0f;
    up_bias_.push_back(std::move(bias));
    std::fill(down_padded.begin(), down_padded.end(), 0.0f);
    for (int64_t d = 0; d < dim; ++d)
      std::memcpy(&down_padded[d * Hp], w_out + (e * dim + d) * H, H * sizeof(float));
    down_.emplace_back(down_padded.data(), dim, Hp, type, std::vector<int64_t>{}, compute);
  }
}

size_t PackedExperts::nbytes() const {
  size_t total = 0;
  for (size_t e = 0; e < up_.size(); ++e)
    total += up_[e].nbytes() + down_[e].nbytes() + up_bias_[e].size() * sizeof(float);
  return total;
}

void PackedExperts::forward(const float* x, int64_t m, const int64_t* ids, const float* weights,
                            int64_t k, float* out, int num_threads) const {
  const int64_t E = n_experts();
  require(m >= 0, "PackedExperts: negative token count");
  require(k >= 1 && k <= E, [&] {
    return "PackedExperts: k must be in [1, n_experts=" + std::to_string(E) + "], got " +
           std::to_string(k);
  });
  for (int64_t j = 0; j < k; ++j) {
    require(ids[j] >= 0 && ids[j] < E, [&] {
      return "expert id " + std::to_string(ids[j]) + " out of range [0, " + std::to_string(E) +
             ")";
    });
    require(std::isfinite(weights[j]),
            [&] { return "router weight " + std::to_string(j) + " is not finite"; });
  }
  if (m == 0) return;
  const int64_t Hp = hidden_padded_, KH = k * Hp, up_panels = Hp / 8;
  const int64_t down_panels = down_[0].panels();
  const int64_t mb = block_rows(m), blocks = (m + mb - 1) / mb;
  const Layout layout = up_[0].layout();
  const bool dot = layout != Layout::kRows;
  std::vector<PreparedRows>& slots = prepared_slots(static_cast<size_t>(2 + k));
  PreparedRows& px = slots[1];
  PreparedRows* ph = slots.data() + 2;
  if (dot) prepare_rows(x, m, dim_, dim_, layout, px, num_threads);
  const int64_t G = group_size(dot, px);
  const int64_t up_groups = (up_panels + G - 1) / G, down_groups = (down_panels + G - 1) / G;
  const int64_t up_jobs = blocks * k * up_groups, down_jobs = blocks * down_groups;
  float* hidden = scratch(Slot::kExpertHidden, static_cast<size_t>(m) * KH);
  const int nt = resolve_threads(num_threads, std::max(up_jobs, down_jobs));
  const size_t per_thread = static_cast<size_t>(G * mb * kPanel);   // [G][mb][16] accumulators
  float* accs = scratch(Slot::kExpertAcc, nt * per_thread);

  auto up = [&](float* acc, int64_t job) {
    const int64_t m0 = (job / (k * up_groups)) * mb, mc = std::min(mb, m - m0);
    const int64_t j = (job / up_groups) % k, p0 = (job % up_groups) * G, e = ids[j];
    const int64_t np = std::min(G, up_panels - p0);
    panel_group(dot, px, x + m0 * dim_, dim_, m0, mc, up_[e], p0, np, acc, mb * kPanel, false);
    for (int64_t i = 0; i < np; ++i)
      swiglu_epilogue(acc + i * mb * kPanel, mc, up_bias_[e].data() + (p0 + i) * kPanel,
                      weights[j], hidden + m0 * KH + j * Hp + (p0 + i) * 8, KH);
  };
  auto down = [&](float* acc, int64_t job) {
    const int64_t m0 = (job / down_groups) * mb, mc = std::min(mb, m - m0);
    const int64_t q0 = (job % down_groups) * G, np = std::min(G, down_panels - q0);
    for (int64_t j = 0; j < k; ++j)
      panel_group(dot, ph[j], hidden + m0 * KH + j * Hp, KH, m0, mc, down_[ids[j]], q0, np, acc,
                  mb * kPanel, j > 0);
    for (int64_t i = 0; i < np; ++i) {
      const float* a = acc + i * mb * kPanel;
      const int64_t n0 = (q0 + i) * kPanel, nv = std::min<int64_t>(kPanel, dim_ - n0);
      for (int64_t r = 0; r < mc; ++r)
        for (int64_t c = 0; c < nv; ++c) out[(m0 + r) * dim_ + n0 + c] = a[r * kPanel + c];
    }
  };

  if (!dot) {
#pragma omp parallel num_threads(nt)
    {
      float* acc = accs + omp_get_thread_num() * per_thread;
#pragma omp for schedule(static)
      for (int64_t job = 0; job < up_jobs; ++job) up(acc, job);
      // (implicit barrier: every hidden unit is ready before the down-projection)
#pragma omp for schedule(static)
      for (int64_t job = 0; job < down_jobs; ++job) down(acc, job);
    }
    return;
  }
  // Dot layouts: the hidden activations of each chosen expert are rounded / quantised between
  // the two projections (outside the parallel regions: preparing may throw).
#pragma omp parallel num_threads(nt)
  {
    float* acc = accs + omp_get_thread_num() * per_thread;
#pragma omp for schedule(static)
    for (int64_t job = 0; job < up_jobs; ++job) up(acc, job);
    release_tiles();
  }
  for (int64_t j = 0; j < k; ++j)
    prepare_rows(hidden + j * Hp, m, KH, Hp, layout, ph[j], num_threads);
#pragma omp parallel num_threads(nt)
  {
    float* acc = accs + omp_get_thread_num() * per_thread;
#pragma omp for schedule(static)
    for (int64_t job = 0; job < down_jobs; ++job) down(acc, job);
    release_tiles();
  }
}

}  // namespace mode
