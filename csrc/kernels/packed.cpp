#include "kernels/packed.h"

#include <omp.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <stdexcept>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <immintrin.h>
#define MODE_X86 1
#endif

namespace mode {
namespace {

void require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument(what);
}

uint16_t to_bf16(float f) {
  uint32_t bits;
  std::memcpy(&bits, &f, 4);
  if ((bits & 0x7fffffffu) > 0x7f800000u) return static_cast<uint16_t>((bits >> 16) | 0x40);
  bits += 0x7fffu + ((bits >> 16) & 1u);  // round to nearest even
  return static_cast<uint16_t>(bits >> 16);
}

inline float from_bf16(uint16_t h) {
  const uint32_t bits = static_cast<uint32_t>(h) << 16;
  float f;
  std::memcpy(&f, &bits, 4);
  return f;
}

inline float widen(float w) { return w; }
inline float widen(uint16_t w) { return from_bf16(w); }
inline float widen(int8_t w) { return static_cast<float>(w); }

size_t element_size(WeightType t) {
  return t == WeightType::kF32 ? 4 : t == WeightType::kBF16 ? 2 : 1;
}

bool cpu_has_avx2() {
#ifdef MODE_X86
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
  return false;
#endif
}

enum Isa : int { kGeneric = 0, kAvx2 = 1 };
std::atomic<int> g_isa{-1};

Isa active_isa() {
  int v = g_isa.load(std::memory_order_relaxed);
  if (v < 0) {
    v = cpu_has_avx2() ? kAvx2 : kGeneric;
    g_isa.store(v, std::memory_order_relaxed);
  }
  return static_cast<Isa>(v);
}

// ---- generic micro-kernel and epilogue (any CPU) -----------------------------------------
template <typename W>
void panel_generic(const float* x, int64_t m, int64_t ldx, const W* w, int64_t K, float* acc,
                   bool accumulate, const float* scale) {
  for (int64_t r = 0; r < m; ++r) {
    float c[kPanel] = {};
    const float* xr = x + r * ldx;
    for (int64_t k = 0; k < K; ++k) {
      const float a = xr[k];
      const W* wk = w + k * kPanel;
      for (int j = 0; j < kPanel; ++j) c[j] += a * widen(wk[j]);
    }
    for (int j = 0; j < kPanel; ++j) {
      const float v = scale ? c[j] * scale[j] : c[j];
      acc[r * kPanel + j] = accumulate ? acc[r * kPanel + j] + v : v;
    }
  }
}

// acc rows hold [8 value | 8 gate]; dst[r, 0:8] = weight * (value + bv) * silu(gate + bg).
void swiglu_epilogue_generic(const float* acc, int64_t m, const float* bias, float weight,
                             float* dst, int64_t ld) {
  for (int64_t r = 0; r < m; ++r)
    for (int j = 0; j < 8; ++j) {
      const float v = acc[r * kPanel + j] + bias[j];
      const float g = acc[r * kPanel + 8 + j] + bias[8 + j];
      dst[r * ld + j] = weight * v * g / (1.0f + std::exp(-g));
    }
}

#ifdef MODE_X86
// ---- AVX2 + FMA: 6 tokens x 16 outputs per pass, 12 accumulators in registers ---------------
__attribute__((target("avx2,fma"))) inline __m256 load8(const float* p) {
  return _mm256_loadu_ps(p);
}
__attribute__((target("avx2,fma"))) inline __m256 load8(const uint16_t* p) {
  const __m128i h = _mm_loadu_si128(reinterpret_cast<const __m128i*>(p));
  return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(h), 16));
}
__attribute__((target("avx2,fma"))) inline __m256 load8(const int8_t* p) {
  const __m128i q = _mm_loadl_epi64(reinterpret_cast<const __m128i*>(p));
  return _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(q));
}

// Rows of the panel prefetched ahead by the first tile. Measured on the small preset's 10-step
// chunk (weights of all steps 29 MB against an 8 MB L3): 41.3 ms without, 39.0-39.8 at 16-256
// rows, best at 32-64; 0 (a prefetch of the row being read) costs its issue slots and gains nothing.
constexpr int64_t kPrefetch = 64;

template <int MR, bool Prefetch, typename W>
__attribute__((target("avx2,fma"))) void tile_avx2_body(const float* x, int64_t ldx, const W* w,
                                                        int64_t K, float* acc, bool accumulate,
                                                        const float* scale) {
  // Accumulators start at zero and the previous partial sums are added at the end, so GCC keeps
  // all 2*MR of them in registers (a conditional initial load made it spill them every k).
  __m256 c0[MR], c1[MR];
#pragma GCC unroll 8
  for (int r = 0; r < MR; ++r) c0[r] = c1[r] = _mm256_setzero_ps();
  for (int64_t k = 0; k < K; ++k) {
    const __m256 w0 = load8(w + k * kPanel), w1 = load8(w + k * kPanel + 8);
    // The first tile over a panel reads it from memory: ask for the bytes kPrefetch rows ahead
    // (into the next panel at the end: panels are contiguous, and a prefetch cannot fault).
    if (Prefetch) _mm_prefetch(reinterpret_cast<const char*>(w + (k + kPrefetch) * kPanel),
                               _MM_HINT_T0);
#pragma GCC unroll 8
    for (int r = 0; r < MR; ++r) {
      const __m256 a = _mm256_broadcast_ss(x + r * ldx + k);
      c0[r] = _mm256_fmadd_ps(a, w0, c0[r]);
      c1[r] = _mm256_fmadd_ps(a, w1, c1[r]);
    }
  }
  if (scale) {                                  // int8: per-row scales of this partial sum
    const __m256 s0 = _mm256_loadu_ps(scale), s1 = _mm256_loadu_ps(scale + 8);
#pragma GCC unroll 8
    for (int r = 0; r < MR; ++r) {
      c0[r] = _mm256_mul_ps(c0[r], s0);
      c1[r] = _mm256_mul_ps(c1[r], s1);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < MR; ++r) {
    if (accumulate) {
      c0[r] = _mm256_add_ps(c0[r], _mm256_loadu_ps(acc + r * kPanel));
      c1[r] = _mm256_add_ps(c1[r], _mm256_loadu_ps(acc + r * kPanel + 8));
    }
    _mm256_storeu_ps(acc + r * kPanel, c0[r]);
    _mm256_storeu_ps(acc + r * kPanel + 8, c1[r]);
  }
}

template <int MR, typename W>
__attribute__((target("avx2,fma"))) void tile_avx2(bool prefetch, const float* x, int64_t ldx,
                                                   const W* w, int64_t K, float* acc,
                                                   bool accumulate, const float* scale) {
  if (prefetch) return tile_avx2_body<MR, true>(x, ldx, w, K, acc, accumulate, scale);
  tile_avx2_body<MR, false>(x, ldx, w, K, acc, accumulate, scale);
}

// K is cut into blocks whose slice of the panel (16 x 256 fp32 = 16 KB) stays in L1 while every
// 6-token tile passes over it; only the first tile pays for the read from memory.
constexpr int64_t kBlockK = 256;

template <typename W>
__attribute__((target("avx2,fma"))) void panel_avx2(const float* x, int64_t m, int64_t ldx,
                                                    const W* w, int64_t K, float* acc,
                                                    bool accumulate, const float* sc) {
  for (int64_t k0 = 0; k0 < K; k0 += kBlockK) {
    const int64_t kc = std::min(kBlockK, K - k0);
    const bool acc_in = accumulate || k0 > 0;
    const float* xk = x + k0;
    const W* wk = w + k0 * kPanel;
    int64_t r = 0;
    for (; r + 6 <= m; r += 6)
      tile_avx2<6>(r == 0, xk + r * ldx, ldx, wk, kc, acc + r * kPanel, acc_in, sc);
    float* a = acc + r * kPanel;
    const float* xr = xk + r * ldx;
    const bool first = r == 0;
    switch (m - r) {
      case 5: tile_avx2<5>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      case 4: tile_avx2<4>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      case 3: tile_avx2<3>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      case 2: tile_avx2<2>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      case 1: tile_avx2<1>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      default: break;
    }
  }
}

// Cephes-style expf (relative error ~1e-7 on the clamped range).
__attribute__((target("avx2,fma"))) inline __m256 exp256(__m256 x) {
  x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-88.3762626647949f)),
                    _mm256_set1_ps(88.3762626647949f));
  __m256 fx = _mm256_floor_ps(
      _mm256_fmadd_ps(x, _mm256_set1_ps(1.44269504088896341f), _mm256_set1_ps(0.5f)));
  x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(0.693359375f), x);
  x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(-2.12194440e-4f), x);
  __m256 y = _mm256_set1_ps(1.9875691500e-4f);
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.3981999507e-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(8.3334519073e-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(4.1665795894e-2f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.6666665459e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(5.0000001201e-1f));
  y = _mm256_fmadd_ps(y, _mm256_mul_ps(x, x), x);
  y = _mm256_add_ps(y, _mm256_set1_ps(1.0f));
  __m256i e = _mm256_add_epi32(_mm256_cvttps_epi32(fx), _mm256_set1_epi32(127));
  return _mm256_mul_ps(y, _mm256_castsi256_ps(_mm256_slli_epi32(e, 23)));
}

__attribute__((target("avx2,fma"))) void swiglu_epilogue_avx2(const float* acc, int64_t m,
                                                              const float* bias, float weight,
                                                              float* dst, int64_t ld) {
  const __m256 bv = _mm256_loadu_ps(bias), bg = _mm256_loadu_ps(bias + 8);
  const __m256 w = _mm256_set1_ps(weight), one = _mm256_set1_ps(1.0f);
  for (int64_t r = 0; r < m; ++r) {
    const __m256 v = _mm256_add_ps(_mm256_loadu_ps(acc + r * kPanel), bv);
    const __m256 g = _mm256_add_ps(_mm256_loadu_ps(acc + r * kPanel + 8), bg);
    const __m256 den = _mm256_add_ps(one, exp256(_mm256_sub_ps(_mm256_setzero_ps(), g)));
    _mm256_storeu_ps(dst + r * ld, _mm256_div_ps(_mm256_mul_ps(_mm256_mul_ps(w, v), g), den));
  }
}
#endif

void swiglu_epilogue(const float* acc, int64_t m, const float* bias, float weight, float* dst,
                     int64_t ld) {
#ifdef MODE_X86
  if (active_isa() == kAvx2) return swiglu_epilogue_avx2(acc, m, bias, weight, dst, ld);
#endif
  swiglu_epilogue_generic(acc, m, bias, weight, dst, ld);
}

// Rows per job: large batches are cut into row blocks so a thread's slice of the activations
// stays in cache while it sweeps the weight panels (one block at batch 1).
constexpr int64_t kBlockM = 120;

int resolve_threads(int num_threads, int64_t work) {
  const int nt = num_threads > 0 ? num_threads : omp_get_max_threads();
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(nt, work)));
}

}  // namespace

WeightType parse_weight_type(const std::string& name) {
  if (name == "float32") return WeightType::kF32;
  if (name == "bfloat16") return WeightType::kBF16;
  if (name == "int8") return WeightType::kI8;
  throw std::invalid_argument("weight dtype must be 'float32', 'bfloat16' or 'int8', got '" +
                              name + "'");
}

std::string weight_type_name(WeightType t) {
  return t == WeightType::kF32 ? "float32" : t == WeightType::kBF16 ? "bfloat16" : "int8";
}

std::string kernel_isa() { return active_isa() == kAvx2 ? "avx2" : "generic"; }

void set_kernel_isa(const std::string& isa) {
  if (isa == "auto") {
    g_isa.store(cpu_has_avx2() ? kAvx2 : kGeneric);
  } else if (isa == "generic") {
    g_isa.store(kGeneric);
  } else if (isa == "avx2") {
    require(cpu_has_avx2(), "this CPU lacks AVX2/FMA");
    g_isa.store(kAvx2);
  } else {
    throw std::invalid_argument("isa must be 'auto', 'avx2' or 'generic', got '" + isa + "'");
  }
}

PackedMatrix::PackedMatrix(const float* src, int64_t n, int64_t k, WeightType type,
                           const std::vector<int64_t>& rows)
    : rows_(rows.empty() ? n : static_cast<int64_t>(rows.size())), cols_(k), type_(type) {
  require(n > 0 && k > 0 && rows_ > 0, "PackedMatrix: sizes must be positive");
  panels_ = (rows_ + kPanel - 1) / kPanel;
  const size_t elem = element_size(type);
  bytes_ = static_cast<size_t>(panels_) * k * kPanel * elem;
  const size_t alloc = (bytes_ + 63) / 64 * 64;
  data_.reset(static_cast<uint8_t*>(std::aligned_alloc(64, alloc)));
  require(data_ != nullptr, "PackedMatrix: out of memory");
  if (type == WeightType::kI8) {
    scales_.assign(static_cast<size_t>(panels_) * kPanel, 0.0f);
    bytes_ += scales_.size() * sizeof(float);
  }
  for (int64_t p = 0; p < panels_; ++p) {
    for (int64_t j = 0; j < kPanel; ++j) {
      const int64_t r = p * kPanel + j;
      int64_t s = r < rows_ ? (rows.empty() ? r : rows[r]) : -1;
      require(s < n, "PackedMatrix: source row out of range");
      float inv = 0.0f;
      if (type == WeightType::kI8 && s >= 0) {
        float amax = 0.0f;
        for (int64_t c = 0; c < k; ++c) amax = std::max(amax, std::fabs(src[s * k + c]));
        require(std::isfinite(amax), "PackedMatrix: weights must be finite for int8");
        scales_[r] = amax / 127.0f;
        inv = amax > 0.0f ? 127.0f / amax : 0.0f;
      }
      for (int64_t c = 0; c < k; ++c) {
        const float v = s >= 0 ? src[s * k + c] : 0.0f;
        const size_t at = (static_cast<size_t>(p) * k + c) * kPanel + j;
        if (type == WeightType::kF32) {
          reinterpret_cast<float*>(data_.get())[at] = v;
        } else if (type == WeightType::kBF16) {
          reinterpret_cast<uint16_t*>(data_.get())[at] = to_bf16(v);
        } else {
          const float q = std::nearbyint(v * inv);
          reinterpret_cast<int8_t*>(data_.get())[at] =
              static_cast<int8_t>(std::max(-127.0f, std::min(127.0f, q)));
        }
      }
    }
  }
}

const void* PackedMatrix::panel(int64_t p) const {
  return data_.get() + static_cast<size_t>(p) * cols_ * kPanel * element_size(type_);
}

void panel_kernel(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w, int64_t panel,
                  float* acc, bool accumulate) {
  const int64_t K = w.cols();
  const void* p = w.panel(panel);
  const float* sc = w.scales(panel);
#ifdef MODE_X86
  if (active_isa() == kAvx2) {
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

void packed_linear(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w,
                   const float* bias, float* y, int64_t ldy, int num_threads) {
  require(m >= 0, "packed_linear: negative row count");
  if (m == 0) return;
  const int64_t N = w.rows(), panels = w.panels();
  const int64_t mb = std::min(m, kBlockM), blocks = (m + kBlockM - 1) / kBlockM;
  const int nt = resolve_threads(num_threads, blocks * panels);
  // Per-thread accumulators allocated here: nothing may throw inside the parallel region.
  std::vector<float> accs(static_cast<size_t>(nt) * mb * kPanel);
#pragma omp parallel num_threads(nt)
  {
    float* acc = accs.data() + static_cast<size_t>(omp_get_thread_num()) * mb * kPanel;
    // Jobs run row-block-major, so each thread keeps its rows of x in cache across panels.
#pragma omp for schedule(static)
    for (int64_t job = 0; job < blocks * panels; ++job) {
      const int64_t p = job % panels, m0 = (job / panels) * kBlockM;
      const int64_t mc = std::min(kBlockM, m - m0);
      panel_kernel(x + m0 * ldx, mc, ldx, w, p, acc, false);
      const int64_t n0 = p * kPanel, nv = std::min<int64_t>(kPanel, N - n0);
      for (int64_t r = 0; r < mc; ++r)
        for (int64_t j = 0; j < nv; ++j)
          y[(m0 + r) * ldy + n0 + j] = acc[r * kPanel + j] + (bias ? bias[n0 + j] : 0.0f);
    }
  }
}

PackedExperts::PackedExperts(const float* w_in, const float* b_in, const float* w_out,
                             int64_t n_experts, int64_t dim, int64_t hidden, WeightType type)
    : dim_(dim), hidden_(hidden), hidden_padded_((hidden + 7) / 8 * 8), type_(type) {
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
    up_.emplace_back(w_in + e * 2 * H * dim, 2 * H, dim, type, rows);
    std::vector<float> bias(2 * Hp);
    for (int64_t r = 0; r < 2 * Hp; ++r) bias[r] = rows[r] >= 0 ? b_in[e * 2 * H + rows[r]] : 0.0f;
    up_bias_.push_back(std::move(bias));
    std::fill(down_padded.begin(), down_padded.end(), 0.0f);
    for (int64_t d = 0; d < dim; ++d)
      std::memcpy(&down_padded[d * Hp], w_out + (e * dim + d) * H, H * sizeof(float));
    down_.emplace_back(down_padded.data(), dim, Hp, type);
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
  require(k >= 1 && k <= E, "PackedExperts: k must be in [1, n_experts=" + std::to_string(E) +
                                "], got " + std::to_string(k));
  for (int64_t j = 0; j < k; ++j) {
    require(ids[j] >= 0 && ids[j] < E, "expert id " + std::to_string(ids[j]) +
                                           " out of range [0, " + std::to_string(E) + ")");
    require(std::isfinite(weights[j]), "router weight " + std::to_string(j) + " is not finite");
  }
  if (m == 0) return;
  const int64_t Hp = hidden_padded_, KH = k * Hp, up_panels = Hp / 8;
  const int64_t down_panels = down_[0].panels();
  const int64_t mb = std::min(m, kBlockM), blocks = (m + kBlockM - 1) / kBlockM;
  const int64_t up_jobs = blocks * k * up_panels, down_jobs = blocks * down_panels;
  std::vector<float> hidden(static_cast<size_t>(m) * KH);
  const int nt = resolve_threads(num_threads, std::max(up_jobs, down_jobs));
  std::vector<float> accs(static_cast<size_t>(nt) * mb * kPanel);
#pragma omp parallel num_threads(nt)
  {
    float* acc = accs.data() + static_cast<size_t>(omp_get_thread_num()) * mb * kPanel;
#pragma omp for schedule(static)
    for (int64_t job = 0; job < up_jobs; ++job) {
      const int64_t m0 = (job / (k * up_panels)) * kBlockM, mc = std::min(kBlockM, m - m0);
      const int64_t j = (job / up_panels) % k, p = job % up_panels, e = ids[j];
      panel_kernel(x + m0 * dim_, mc, dim_, up_[e], p, acc, false);
      swiglu_epilogue(acc, mc, up_bias_[e].data() + p * kPanel, weights[j],
                      hidden.data() + m0 * KH + j * Hp + p * 8, KH);
    }
    // (implicit barrier: every hidden unit is ready before the down-projection)
#pragma omp for schedule(static)
    for (int64_t job = 0; job < down_jobs; ++job) {
      const int64_t m0 = (job / down_panels) * kBlockM, mc = std::min(kBlockM, m - m0);
      const int64_t q = job % down_panels;
      for (int64_t j = 0; j < k; ++j)
        panel_kernel(hidden.data() + m0 * KH + j * Hp, mc, KH, down_[ids[j]], q, acc, j > 0);
      const int64_t n0 = q * kPanel, nv = std::min<int64_t>(kPanel, dim_ - n0);
      for (int64_t r = 0; r < mc; ++r)
        for (int64_t c = 0; c < nv; ++c) out[(m0 + r) * dim_ + n0 + c] = acc[r * kPanel + c];
    }
  }
}

}  // namespace mode
