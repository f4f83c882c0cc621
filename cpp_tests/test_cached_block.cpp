// ctest: CachedBlock (one whole transformer block per call) against a plain double-precision loop
// of the formula in cached_block.h, for every weight format (the reference reads the weights as
// the format stores them), both ISAs, with and without a shared expert, pre-norm and the authors'
// form. (DenoiserStep, the step around the blocks, is checked against the PyTorch model in
// python_tests/inference/test_cached_block.py.)
#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <new>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "kernels/cached_block.h"
#include "kernels/scratch.h"
#include "kernels/isa.h"
#include "kernels/packed.h"

// Heap allocations made by any thread (the caller and every OpenMP worker), counted by the
// replaced global operator new below: a warm call must make none (scratch_bytes() sees only the
// scratch pool).
std::atomic<long> g_allocations{0};

namespace {

using Vec = std::vector<float>;
int failures = 0;
// bf16 / int8 compute: rows the rounding of a boundary value may move, and by how much at most.
constexpr int64_t kFlipRows = 2;
constexpr double kFlipBound = 5e-2;

Vec randn(size_t n, float scale, std::mt19937& rng) {
  std::normal_distribution<float> d(0.0f, 1.0f);
  Vec v(n);
  for (auto& f : v) f = scale * d(rng);
  return v;
}

// The weights as `type` stores them (bf16 round to nearest even; int8 symmetric per row).
Vec stored(Vec w, int64_t rows, int64_t cols, mode::WeightType type) {
  for (int64_t r = 0; r < rows; ++r) {
    float* row = &w[r * cols];
    if (type == mode::WeightType::kBF16) {
      for (int64_t c = 0; c < cols; ++c) {
        uint32_t bits;
        std::memcpy(&bits, &row[c], 4);
        bits = (bits + 0x7fffu + ((bits >> 16) & 1u)) & 0xffff0000u;
        std::memcpy(&row[c], &bits, 4);
      }
    } else if (type == mode::WeightType::kI8) {
      float amax = 0.0f;
      for (int64_t c = 0; c < cols; ++c) amax = std::fmax(amax, std::fabs(row[c]));
      const float inv = amax > 0 ? 127.0f / amax : 0.0f, s = amax / 127.0f;
      for (int64_t c = 0; c < cols; ++c)
        row[c] = std::fmax(-127.0f, std::fmin(127.0f, std::nearbyint(row[c] * inv))) * s;
    }
  }
  return w;
}

std::vector<double> rms(const double* x, int64_t n, const float* gain, const float* shift,
                        float eps) {
  double ms = 0;
  for (int64_t i = 0; i < n; ++i) ms += x[i] * x[i];
  const double inv = 1.0 / std::sqrt(std::fmax(ms / n, double(eps) * eps));
  std::vector<double> y(n);
  for (int64_t i = 0; i < n; ++i) y[i] = x[i] * inv * gain[i] + (shift ? shift[i] : 0.0);
  return y;
}

struct Weights {
  int64_t D, heads, H, E, k;
  Vec qkv, proj, w_in, b_in, w_out, s_in, s_b, s_out;   // s_*: shared expert (may be empty)
};

// An activation row as a compute precision feeds it to the weights: fp32 as is, bf16 rounded,
// int8 quantised per row (the rule of the weights, kernels/int8.h), as prepare_rows does.
std::vector<double> as_fed(const std::vector<double>& x, mode::Compute compute) {
  if (compute == mode::Compute::kF32) return x;
  Vec row(x.begin(), x.end());
  row = stored(row, 1, int64_t(row.size()), compute == mode::Compute::kBF16
                                                ? mode::WeightType::kBF16 : mode::WeightType::kI8);
  return std::vector<double>(row.begin(), row.end());
}

// One block step in double precision: the formula of cached_block.h, with every GEMM's input
// row fed at the compute precision (the normed rows, the attention output, each expert's
// weighted hidden slice).
void naive_block(std::vector<double>& h, int64_t B, int64_t T, const Weights& w,
                 const mode::BlockConstants& c, int64_t s,
                 mode::Compute compute = mode::Compute::kF32) {
  const int64_t D = w.D, hd = D / w.heads, M = B * T;
  std::vector<double> qkv(M * 3 * D), y(M * D, 0.0);
  for (int64_t m = 0; m < M; ++m) {
    auto a = as_fed(rms(&h[m * D], D, &c.attn_gain[s * D], nullptr, c.eps), compute);
    for (int64_t o = 0; o < 3 * D; ++o) {
      double acc = c.qkv_bias[s * 3 * D + o];
      for (int64_t d = 0; d < D; ++d) acc += a[d] * w.qkv[o * D + d];
      qkv[m * 3 * D + o] = acc;
    }
  }
  for (int64_t b = 0; b < B; ++b)
    for (int64_t hh = 0; hh < w.heads; ++hh)
      for (int64_t i = 0; i < T; ++i) {
        auto q = rms(&qkv[(b * T + i) * 3 * D + hh * hd], hd, c.q_gain.data(), nullptr, c.eps);
        std::vector<double> p(i + 1);
        double mx = -1e300, sum = 0;
        for (int64_t j = 0; j <= i; ++j) {
          auto kk = rms(&qkv[(b * T + j) * 3 * D + D + hh * hd], hd, c.k_gain.data(), nullptr,
                        c.eps);
          double dot = 0;
          for (int64_t d = 0; d < hd; ++d) dot += q[d] * kk[d];
          p[j] = dot / std::sqrt(double(hd));
          mx = std::fmax(mx, p[j]);
        }
        for (auto& v : p) sum += (v = std::exp(v - mx));
        for (int64_t j = 0; j <= i; ++j)
          for (int64_t d = 0; d < hd; ++d)
            y[(b * T + i) * D + hh * hd + d] += p[j] / sum * qkv[(b * T + j) * 3 * D + 2 * D + hh * hd + d];
      }
  for (int64_t m = 0; m < M; ++m) {
    const auto ym = as_fed(std::vector<double>(&y[m * D], &y[m * D] + D), compute);
    for (int64_t o = 0; o < D; ++o) {
      double acc = 0;
      for (int64_t d = 0; d < D; ++d) acc += ym[d] * w.proj[o * D + d];
      h[m * D + o] += acc;
    }
  }
  auto expert = [&](const Vec& wi, const Vec& bi, const Vec& wo, int64_t e, double weight,
                    const std::vector<double>& x, std::vector<double>& out) {
    std::vector<double> hidden(w.H);           // weighted, as the up-projection's epilogue writes it
    for (int64_t u = 0; u < w.H; ++u) {
      double v = bi[e * 2 * w.H + u], g = bi[e * 2 * w.H + w.H + u];
      for (int64_t d = 0; d < D; ++d) {
        v += x[d] * wi[(e * 2 * w.H + u) * D + d];
        g += x[d] * wi[(e * 2 * w.H + w.H + u) * D + d];
      }
      hidden[u] = weight * v * g / (1 + std::exp(-g));
    }
    hidden = as_fed(hidden, compute);
    for (int64_t u = 0; u < w.H; ++u)
      for (int64_t d = 0; d < D; ++d) out[d] += hidden[u] * wo[(e * D + d) * w.H + u];
  };
  for (int64_t m = 0; m < M; ++m) {
    const float* shift = c.mlp_shift.empty() ? nullptr : &c.mlp_shift[s * D];
    auto x = as_fed(rms(&h[m * D], D, &c.mlp_gain[s * D], shift, c.eps), compute);
    std::vector<double> out(D, 0.0);
    for (int64_t j = 0; j < c.k; ++j)
      expert(w.w_in, w.b_in, w.w_out, c.ids[s * c.k + j], c.weights[s * c.k + j], x, out);
    if (!w.s_in.empty()) expert(w.s_in, w.s_b, w.s_out, 0, 1.0, x, out);
    for (int64_t d = 0; d < D; ++d) h[m * D + d] = (c.prenorm ? h[m * D + d] : x[d]) + out[d];
  }
}

void run_block_case(mode::WeightType type, bool shared, bool prenorm, std::mt19937& rng,
                    mode::Compute compute = mode::Compute::kF32) {
  const int64_t D = 24, heads = 3, H = 40, E = 4, k = 2, S = 3, B = 2, T = 7;
  Weights w{D, heads, H, E, k, randn(3 * D * D, 0.2f, rng), randn(D * D, 0.2f, rng),
            randn(E * 2 * H * D, 0.2f, rng), randn(E * 2 * H, 0.1f, rng),
            randn(E * D * H, 0.15f, rng), {}, {}, {}};
  if (shared) {
    w.s_in = randn(2 * H * D, 0.2f, rng);
    w.s_b = randn(2 * H, 0.1f, rng);
    w.s_out = randn(D * H, 0.15f, rng);
  }
  mode::BlockConstants c;
  c.steps = S; c.dim = D; c.n_heads = heads; c.k = k; c.prenorm = prenorm;
  c.q_gain = randn(D / heads, 0.3f, rng); c.k_gain = randn(D / heads, 0.3f, rng);
  for (auto& g : c.q_gain) g += 1.0f;
  for (auto& g : c.k_gain) g += 1.0f;
  c.attn_gain = randn(S * D, 0.2f, rng); c.mlp_gain = randn(S * D, 0.2f, rng);
  for (auto& g : c.attn_gain) g += 1.0f;
  for (auto& g : c.mlp_gain) g += 1.0f;
  c.qkv_bias = randn(S * 3 * D, 0.1f, rng);
  c.mlp_shift = randn(S * D, 0.1f, rng);
  c.ids = {0, 3, 2, 1, 1, 0};
  c.weights = {0.7f, 0.3f, 0.5f, 0.5f, 0.9f, 0.1f};
  // A block keeps the kernels it is packed with: one is packed per level below.
  auto make_block = [&] {
    return mode::CachedBlock(c, mode::PackedMatrix(w.qkv.data(), 3 * D, D, type, {}, compute),
                          mode::PackedMatrix(w.proj.data(), D, D, type, {}, compute),
                          std::make_unique<mode::PackedExperts>(w.w_in.data(), w.b_in.data(),
                                                                w.w_out.data(), E, D, H, type,
                                                                compute),
                          shared ? std::make_unique<mode::PackedExperts>(
                                       w.s_in.data(), w.s_b.data(), w.s_out.data(), 1, D, H, type,
                                       compute)
                                 : nullptr);
  };
  // bf16 / int8 compute also round or quantise the activations; the reference feeds its rows
  // the same way (as_fed), so what is left is float against double, plus the rare row value
  // whose rounding the two orders of summation put on different sides of a boundary.
  const double tol = 1e-4;
  Weights r = w;                    // the reference reads the weights as stored
  r.qkv = stored(w.qkv, 3 * D, D, type);
  r.proj = stored(w.proj, D, D, type);
  r.w_in = stored(w.w_in, E * 2 * H, D, type);
  r.w_out = stored(w.w_out, E * D, H, type);
  if (shared) {
    r.s_in = stored(w.s_in, 2 * H, D, type);
    r.s_out = stored(w.s_out, D, H, type);
  }
  const Vec h0 = randn(B * T * D, 1.0f, rng);
  for (const std::string& isa : mode::available_isas()) {
    mode::set_kernel_isa(isa);
    const mode::CachedBlock block = make_block();
    for (int64_t s = 0; s < S; ++s) {
      Vec got = h0;
      block.forward(got.data(), B, T, s, 2);
      std::vector<double> ref(h0.begin(), h0.end());
      naive_block(ref, B, T, r, c, s, compute);
      double err = 0, mag = 0;
      for (size_t i = 0; i < ref.size(); ++i) mag = std::fmax(mag, std::fabs(ref[i]));
      // Token rows off by more than tol: a rounding flip moves one row (and what attends to
      // it) by about one quantisation step; a wrong rounding rule moves every row.
      int64_t off_rows = 0;
      for (int64_t m = 0; m < B * T; ++m) {
        double row = 0;
        for (int64_t d = 0; d < D; ++d)
          row = std::fmax(row, std::fabs(got[m * D + d] - ref[m * D + d]));
        err = std::fmax(err, row);
        off_rows += row > tol * (1 + mag);
      }
      const bool ok = compute == mode::Compute::kF32
                          ? off_rows == 0
                          : off_rows <= kFlipRows && err <= kFlipBound * (1 + mag);
      std::printf("%s block %s/%s %s shared=%d prenorm=%d step=%lld max_err=%.3g rows off=%lld\n",
                  ok ? "ok  " : "FAIL", mode::weight_type_name(type).c_str(),
                  mode::compute_name(compute).c_str(), mode::kernel_isa().c_str(), shared,
                  prenorm, (long long)s, err, (long long)off_rows);
      if (!ok) ++failures;
    }
    // The per-thread scratch: a warm call allocates nothing, and what a larger call left in the
    // buffers never reaches a later result (bitwise equal to a fresh thread's).
    Vec first = h0, again = h0, other = h0, big(5 * T * D, 0.5f);
    block.forward(first.data(), B, T, 1, 2);
    const size_t held = mode::scratch_bytes();
    const long allocs = g_allocations.load();
    block.forward(again.data(), B, T, 1, 2);
    const bool warm = mode::scratch_bytes() == held && g_allocations.load() == allocs;
    block.forward(big.data(), 5, T, 1, 2);
    again = h0;
    block.forward(again.data(), B, T, 1, 2);
    std::thread([&] { block.forward(other.data(), B, T, 1, 2); }).join();
    const bool same = std::memcmp(first.data(), again.data(), first.size() * 4) == 0 &&
                      std::memcmp(first.data(), other.data(), first.size() * 4) == 0;
    std::printf("%s scratch %s/%s %s: warm call allocates nothing=%d, reuse and threads bitwise "
                "equal=%d\n", warm && same ? "ok  " : "FAIL", mode::weight_type_name(type).c_str(),
                mode::compute_name(compute).c_str(), mode::kernel_isa().c_str(), warm, same);
    if (!(warm && same)) ++failures;
  }
  mode::set_kernel_isa("auto");
}

}  // namespace

int main() {
  std::mt19937 rng(1);
  for (auto type : {mode::WeightType::kF32, mode::WeightType::kBF16, mode::WeightType::kI8})
    for (bool shared : {false, true})
      for (bool prenorm : {true, false}) run_block_case(type, shared, prenorm, rng);
  for (bool shared : {false, true}) {
    run_block_case(mode::WeightType::kBF16, shared, true, rng, mode::Compute::kBF16);
    run_block_case(mode::WeightType::kI8, shared, true, rng, mode::Compute::kI8);
  }
  std::printf(failures ? "%d FAILURES\n" : "all passed\n", failures);
  return failures ? 1 : 0;
}

// The counting allocator (replaceable global allocation functions, [new.delete]).
void* operator new(std::size_t n) {
  g_allocations.fetch_add(1, std::memory_order_relaxed);
  if (void* p = std::malloc(n ? n : 1)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t n) { return operator new(n); }
void operator delete(void* p) noexcept { std::free(p); }
void operator delete[](void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t) noexcept { std::free(p); }
