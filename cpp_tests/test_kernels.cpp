// ctest: the Eigen reference kernel against a plain triple loop, on odd sizes and thread counts,
// and its argument checks.
#include <array>
#include <cmath>
#include <cstring>
#include <cstdio>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

#include "build_info.h"
#include "kernels/cached_block.h"
#include "kernels/isa.h"
#include "kernels/packed.h"
#include "kernels/swiglu_ref.h"

namespace {

int failures = 0;

void check(bool ok, const char* what) {
  if (!ok) {
    std::printf("FAIL: %s\n", what);
    ++failures;
  }
}

struct Case {
  int64_t tokens, dim, hidden, experts;
  std::vector<int64_t> ids;
  std::vector<float> weights;
};

std::vector<float> naive(const std::vector<float>& x, const std::vector<float>& w_in,
                         const std::vector<float>& b_in, const std::vector<float>& w_out,
                         const Case& c) {
  const int64_t T = c.tokens, D = c.dim, H = c.hidden;
  std::vector<float> out(T * D, 0.0f);
  for (size_t j = 0; j < c.ids.size(); ++j) {
    const int64_t e = c.ids[j];
    for (int64_t t = 0; t < T; ++t) {
      for (int64_t h = 0; h < H; ++h) {
        double v = b_in[e * 2 * H + h], g = b_in[e * 2 * H + H + h];
        for (int64_t d = 0; d < D; ++d) {
          v += double(x[t * D + d]) * w_in[(e * 2 * H + h) * D + d];
          g += double(x[t * D + d]) * w_in[(e * 2 * H + H + h) * D + d];
        }
        const double a = c.weights[j] * v * g / (1.0 + std::exp(-g));
        for (int64_t d = 0; d < D; ++d) out[t * D + d] += float(a * w_out[(e * D + d) * H + h]);
      }
    }
  }
  return out;
}

// Random activations and expert weights for a case, scaled to keep outputs O(1).
struct Inputs {
  std::vector<float> x, w_in, b_in, w_out;
};

Inputs random_inputs(const Case& c, std::mt19937& rng) {
  std::normal_distribution<float> n01(0.0f, 1.0f);
  auto fill = [&](size_t n, float scale) {
    std::vector<float> v(n);
    for (auto& f : v) f = scale * n01(rng);
    return v;
  };
  const int64_t T = c.tokens, D = c.dim, H = c.hidden, E = c.experts;
  return {fill(T * D, 1.0f), fill(E * 2 * H * D, 1.0f / std::sqrt(float(D))),
          fill(E * 2 * H, 0.1f), fill(E * D * H, 1.0f / std::sqrt(float(H)))};
}

void run_case(const Case& c, int threads, std::mt19937& rng) {
  const int64_t T = c.tokens, D = c.dim, H = c.hidden, E = c.experts;
  auto [x, w_in, b_in, w_out] = random_inputs(c, rng);
  mode::ExpertBank bank{w_in.data(), b_in.data(), w_out.data(), E, D, H};
  std::vector<float> out(T * D, -1.0f);
  mode::swiglu_experts_ref(x.data(), T, bank, c.ids.data(), c.weights.data(),
                           static_cast<int64_t>(c.ids.size()), out.data(), threads);
  auto ref = naive(x, w_in, b_in, w_out, c);
  double max_err = 0.0, max_ref = 0.0;
  for (size_t i = 0; i < ref.size(); ++i) {
    max_err = std::fmax(max_err, std::fabs(out[i] - ref[i]));
    max_ref = std::fmax(max_ref, std::fabs(ref[i]));
  }
  const bool ok = max_err <= 1e-4 * (1.0 + max_ref);
  std::printf("%s T=%lld D=%lld H=%lld E=%lld k=%zu threads=%d max_err=%.3g\n", ok ? "ok  " : "FAIL",
              (long long)T, (long long)D, (long long)H, (long long)E, c.ids.size(), threads,
              max_err);
  if (!ok) ++failures;
}

template <typename F>
void expect_throw(F f, const char* needle, const char* what) {
  try {
    f();
  } catch (const std::invalid_argument& e) {
    if (std::string(e.what()).find(needle) == std::string::npos) {
      std::printf("     message was: %s\n", e.what());
      check(false, what);
    }
    return;
  }
  check(false, what);
}

float bf16_round(float f) {
  uint32_t bits;
  std::memcpy(&bits, &f, 4);
  bits += 0x7fffu + ((bits >> 16) & 1u);
  bits &= 0xffff0000u;
  std::memcpy(&f, &bits, 4);
  return f;
}

// Per-row symmetric int8 as the packer stores it: q = round(w * 127 / max|row|), w' = q * s.
void int8_round_rows(std::vector<float>& w, int64_t rows, int64_t cols) {
  for (int64_t r = 0; r < rows; ++r) {
    float amax = 0.0f;
    for (int64_t c = 0; c < cols; ++c) amax = std::fmax(amax, std::fabs(w[r * cols + c]));
    const float inv = amax > 0.0f ? 127.0f / amax : 0.0f, s = amax / 127.0f;
    for (int64_t c = 0; c < cols; ++c)
      w[r * cols + c] = std::fmax(-127.0f, std::fmin(127.0f, std::nearbyint(w[r * cols + c] * inv))) * s;
  }
}

// Packed kernels (both ISAs, every weight type) against the naive loops above.
void run_packed_case(const Case& c, mode::WeightType type, std::mt19937& rng) {
  const int64_t T = c.tokens, D = c.dim, H = c.hidden, E = c.experts;
  auto [x, w_in, b_in, w_out] = random_inputs(c, rng);
  const std::vector<float> w_in0 = w_in, w_out0 = w_out;   // as given (the packer rounds them)
  if (type == mode::WeightType::kBF16) {
    for (auto& f : w_in) f = bf16_round(f);
    for (auto& f : w_out) f = bf16_round(f);
  }
  if (type == mode::WeightType::kI8) {
    int8_round_rows(w_in, E * 2 * H, D);
    int8_round_rows(w_out, E * D, H);
  }
  auto ref = naive(x, w_in, b_in, w_out, c);
  for (const std::string& isa : mode::available_isas()) {
    mode::set_kernel_isa(isa);      // a weight keeps the kernels it is packed with: pack per level
    mode::PackedExperts packed(w_in0.data(), b_in.data(), w_out0.data(), E, D, H, type);
    std::vector<float> out(T * D, -1.0f);
    packed.forward(x.data(), T, c.ids.data(), c.weights.data(), static_cast<int64_t>(c.ids.size()),
                   out.data(), 2);
    double max_err = 0.0, max_ref = 0.0;
    for (size_t i = 0; i < ref.size(); ++i) {
      max_err = std::fmax(max_err, std::fabs(out[i] - ref[i]));
      max_ref = std::fmax(max_ref, std::fabs(ref[i]));
    }
    const bool ok = max_err <= 1e-4 * (1.0 + max_ref);
    std::printf("%s packed %s %s T=%lld D=%lld H=%lld max_err=%.3g\n", ok ? "ok  " : "FAIL",
                mode::weight_type_name(type).c_str(), mode::kernel_isa().c_str(), (long long)T,
                (long long)D, (long long)H, max_err);
    if (!ok) ++failures;
  }
  mode::set_kernel_isa("auto");
}

void run_packed_linear(int64_t M, int64_t N, int64_t K, std::mt19937& rng) {
  std::normal_distribution<float> n01(0.0f, 1.0f);
  std::vector<float> w(N * K), x(M * K), bias(N);
  for (auto& f : w) f = n01(rng);
  for (auto& f : x) f = n01(rng);
  for (auto& f : bias) f = n01(rng);
  mode::PackedMatrix packed(w.data(), N, K, mode::WeightType::kF32);
  std::vector<float> y(M * N);
  mode::packed_linear(x.data(), M, K, packed, bias.data(), y.data(), N, 2);
  double max_err = 0.0;
  for (int64_t m = 0; m < M; ++m)
    for (int64_t n = 0; n < N; ++n) {
      double r = bias[n];
      for (int64_t k = 0; k < K; ++k) r += double(x[m * K + k]) * w[n * K + k];
      max_err = std::fmax(max_err, std::fabs(r - y[m * N + n]));
    }
  const bool ok = max_err <= 1e-3;
  std::printf("%s packed_linear M=%lld N=%lld K=%lld max_err=%.3g\n", ok ? "ok  " : "FAIL",
              (long long)M, (long long)N, (long long)K, max_err);
  if (!ok) ++failures;
}

}  // namespace

int main() {
  for (const auto& kv : mode::build_info()) std::printf("%s: %s\n", kv.first.c_str(), kv.second.c_str());
  std::mt19937 rng(0);
  const Case cases[] = {
      {1, 8, 32, 4, {0, 3}, {0.7f, 0.3f}},
      {14, 33, 17, 4, {2, 1}, {0.5f, 0.5f}},
      {5, 64, 256, 3, {1}, {1.0f}},
      {3, 7, 5, 2, {0, 1}, {-0.25f, 1.5f}},
      {0, 16, 16, 2, {1}, {1.0f}},
      {40, 31, 129, 4, {3, 0}, {0.9f, 0.1f}},
      // More rows than one block (kBlockM = 120): three blocks of 84 / 83 / 83 rows.
      {250, 24, 40, 3, {2, 0}, {0.6f, 0.4f}},
  };
  for (const auto& c : cases)
    for (int threads : {1, 2, 3}) run_case(c, threads, rng);

  for (const auto& c : cases)
    for (auto type : {mode::WeightType::kF32, mode::WeightType::kBF16, mode::WeightType::kI8})
      run_packed_case(c, type, rng);
  for (auto mnk : {std::array<int64_t, 3>{1, 16, 8}, {14, 33, 300}, {7, 5, 1}, {40, 70, 513},
                    {250, 33, 70}, {121, 16, 20}})
    run_packed_linear(mnk[0], mnk[1], mnk[2], rng);
  expect_throw([] { mode::parse_weight_type("float16"); }, "weight format must be", "unknown weight type must throw");
  expect_throw([] { mode::set_kernel_isa("neon"); }, "isa must be 'auto'", "unknown isa must throw");

  std::vector<float> buf(64, 0.0f);
  std::vector<int64_t> ids{0, 2};
  std::vector<float> w{0.5f, 0.5f};
  mode::ExpertBank bank{buf.data(), buf.data(), buf.data(), 2, 2, 2};
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), 1, bank, ids.data(), w.data(), 2, buf.data(), 1); },
               "expert id 2 out of range [0, 2)", "expert id out of range must throw");
  ids = {0, 1};
  w = {NAN, 0.5f};
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), 1, bank, ids.data(), w.data(), 2, buf.data(), 1); },
               "router weight 0 is not finite", "non-finite weight must throw");
  w = {0.5f, 0.5f};
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), 1, bank, ids.data(), w.data(), 3, buf.data(), 1); },
               "k must be in [1, n_experts=2], got 3", "k > n_experts must throw");
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), -1, bank, ids.data(), w.data(), 2, buf.data(), 1); },
               "tokens must be >= 0, got -1", "negative tokens must throw");
  bank.hidden = 0;
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), 1, bank, ids.data(), w.data(), 2, buf.data(), 1); },
               "hidden=0", "zero hidden must throw");

  std::printf(failures ? "%d FAILURES\n" : "all passed\n", failures);
  return failures ? 1 : 0;
}
