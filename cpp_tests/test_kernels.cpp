// ctest: the Eigen reference kernel against a plain triple loop, on odd sizes and thread counts,
// and its argument checks.
#include <cmath>
#include <cstdio>
#include <random>
#include <stdexcept>
#include <vector>

#include "build_info.h"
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

void run_case(const Case& c, int threads, std::mt19937& rng) {
  std::normal_distribution<float> n01(0.0f, 1.0f);
  auto fill = [&](size_t n, float scale) {
    std::vector<float> v(n);
    for (auto& f : v) f = scale * n01(rng);
    return v;
  };
  const int64_t T = c.tokens, D = c.dim, H = c.hidden, E = c.experts;
  auto x = fill(T * D, 1.0f);
  auto w_in = fill(E * 2 * H * D, 1.0f / std::sqrt(float(D)));
  auto b_in = fill(E * 2 * H, 0.1f);
  auto w_out = fill(E * D * H, 1.0f / std::sqrt(float(H)));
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
void expect_throw(F f, const char* what) {
  try {
    f();
  } catch (const std::invalid_argument&) {
    return;
  }
  check(false, what);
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
  };
  for (const auto& c : cases)
    for (int threads : {1, 2, 3}) run_case(c, threads, rng);

  std::vector<float> buf(64, 0.0f);
  std::vector<int64_t> ids{0, 2};
  std::vector<float> w{0.5f, 0.5f};
  mode::ExpertBank bank{buf.data(), buf.data(), buf.data(), 2, 2, 2};
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), 1, bank, ids.data(), w.data(), 2, buf.data(), 1); },
               "expert id out of range must throw");
  ids = {0, 1};
  w = {NAN, 0.5f};
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), 1, bank, ids.data(), w.data(), 2, buf.data(), 1); },
               "non-finite weight must throw");
  w = {0.5f, 0.5f};
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), 1, bank, ids.data(), w.data(), 3, buf.data(), 1); },
               "k > n_experts must throw");
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), -1, bank, ids.data(), w.data(), 2, buf.data(), 1); },
               "negative tokens must throw");
  bank.hidden = 0;
  expect_throw([&] { mode::swiglu_experts_ref(buf.data(), 1, bank, ids.data(), w.data(), 2, buf.data(), 1); },
               "zero hidden must throw");

  std::printf(failures ? "%d FAILURES\n" : "all passed\n", failures);
  return failures ? 1 : 0;
}
