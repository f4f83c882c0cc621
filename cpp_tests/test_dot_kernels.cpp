// ctest: the dot-product layouts (pairs: bf16 compute; quads: int8 W8A8) on every usable ISA
// against plain loops. quads must match bit for bit (exact int32 sums, one shared scaling rule);
// pairs to fp32 summation-order accuracy. Also the layouts' argument checks.
#include <cmath>
#include <cstdio>
#include <cstring>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

#include "kernels/bf16.h"
#include "kernels/isa.h"
#include "kernels/microkernels.h"
#include "kernels/packed.h"

namespace {

int failures = 0;

void report(bool ok, const std::string& what) {
  std::printf("%s %s\n", ok ? "ok  " : "FAIL", what.c_str());
  if (!ok) ++failures;
}

std::vector<float> randn(size_t n, std::mt19937& rng, float scale = 1.0f) {
  std::normal_distribution<float> d(0.0f, scale);
  std::vector<float> v(n);
  for (auto& f : v) f = d(rng);
  return v;
}

// Symmetric per-row int8, the rule of the packer and of prepare_rows.
void quantize_row(const float* x, int64_t k, int8_t* q, float* scale) {
  float amax = 0.0f;
  for (int64_t c = 0; c < k; ++c) amax = std::fmax(amax, std::fabs(x[c]));
  *scale = amax / 127.0f;
  const float inv = amax > 0.0f ? 127.0f / amax : 0.0f;
  for (int64_t c = 0; c < k; ++c)
    q[c] = static_cast<int8_t>(std::fmax(-127.0f, std::fmin(127.0f, std::nearbyint(x[c] * inv))));
}

void run_case(int64_t M, int64_t N, int64_t K, std::mt19937& rng) {
  const auto w = randn(N * K, rng), x = randn(M * K, rng);
  // pairs: bf16 weights and activations, products exact, fp32 sums.
  std::vector<double> ref(M * N, 0.0);
  for (int64_t m = 0; m < M; ++m)
    for (int64_t n = 0; n < N; ++n)
      for (int64_t k = 0; k < K; ++k)
        ref[m * N + n] += double(mode::from_bf16(mode::to_bf16(x[m * K + k]))) *
                          mode::from_bf16(mode::to_bf16(w[n * K + k]));
  // quads: the expected bits.
  std::vector<int8_t> qx(M * K), qw(N * K);
  std::vector<float> sx(M), sw(N);
  for (int64_t m = 0; m < M; ++m) quantize_row(&x[m * K], K, &qx[m * K], &sx[m]);
  for (int64_t n = 0; n < N; ++n) quantize_row(&w[n * K], K, &qw[n * K], &sw[n]);
  std::vector<float> expect(M * N);
  for (int64_t m = 0; m < M; ++m)
    for (int64_t n = 0; n < N; ++n) {
      int32_t s = 0;
      for (int64_t k = 0; k < K; ++k) s += int32_t(qx[m * K + k]) * qw[n * K + k];
      expect[m * N + n] = static_cast<float>(s) * (sx[m] * sw[n]) + 0.0f;
    }
  // Each check packs its weight under the setting it names (a weight keeps its kernels).
  auto check_pairs = [&](const std::string& label) {
    mode::PackedMatrix pairs(w.data(), N, K, mode::WeightType::kBF16, {}, mode::Compute::kBF16);
    std::vector<float> y(M * N, -1.0f);
    mode::packed_linear(x.data(), M, K, pairs, nullptr, y.data(), N, 2);
    double err = 0, mag = 0;
    for (int64_t i = 0; i < M * N; ++i) {
      err = std::fmax(err, std::fabs(y[i] - ref[i]));
      mag = std::fmax(mag, std::fabs(ref[i]));
    }
    char what[160];
    std::snprintf(what, sizeof what, "pairs %-18s M=%lld N=%lld K=%lld max_err=%.3g",
                  label.c_str(), (long long)M, (long long)N, (long long)K, err);
    report(err <= 1e-5 * (1 + mag) * std::sqrt(double(K)), what);
  };
  auto check_quads = [&](const std::string& label) {
    mode::PackedMatrix quads(w.data(), N, K, mode::WeightType::kI8, {}, mode::Compute::kI8);
    std::vector<float> y(M * N, -1.0f);
    mode::packed_linear(x.data(), M, K, quads, nullptr, y.data(), N, 2);
    int64_t diff = 0;
    for (int64_t i = 0; i < M * N; ++i) diff += std::memcmp(&y[i], &expect[i], 4) != 0;
    char what[160];
    std::snprintf(what, sizeof what, "quads %-18s M=%lld N=%lld K=%lld bit-exact (%lld differ)",
                  label.c_str(), (long long)M, (long long)N, (long long)K, (long long)diff);
    report(diff == 0, what);
  };
  // Every level with its own choice of dot kernel, then every dot kernel forced (the kernels a
  // level does not pick here, e.g. plain AVX2 int8 on a CPU with AVX-VNNI).
  for (const std::string& isa : mode::available_isas()) {
    mode::set_kernel_isa(isa);
    check_pairs("level " + isa);
    check_quads("level " + isa);
  }
  mode::set_kernel_isa("auto");
  for (const std::string& k : mode::available_dot_kernels(mode::Layout::kPairs)) {
    mode::set_dot_kernel(mode::Layout::kPairs, k);
    check_pairs("kernel " + k);
  }
  for (const std::string& k : mode::available_dot_kernels(mode::Layout::kQuads)) {
    mode::set_dot_kernel(mode::Layout::kQuads, k);
    check_quads("kernel " + k);
  }
  mode::set_dot_kernel(mode::Layout::kPairs, "auto");
  mode::set_dot_kernel(mode::Layout::kQuads, "auto");
}

// prepare_rows' row kernels against the scalar rule, bit for bit: random rows of every tail
// length, and the rows that test the rule's edges (zeros, ties of the rounding, the clamp,
// -0.0, denormals, NaN and inf, which must also clear `finite`).
void check_row_kernels(std::mt19937& rng) {
  using Quantize = float (*)(const float*, int64_t, bool, int8_t*, bool*);
  using Bf16 = void (*)(const float*, int64_t, uint16_t*);
  std::vector<std::pair<std::string, std::pair<Quantize, Bf16>>> kernels;
#ifdef MODE_X86
  if (mode::isa_usable(mode::kAvx2))
    kernels.push_back({"avx2", {mode::quantize_row_avx2, mode::bf16_row_avx2}});
  if (mode::isa_usable(mode::kAvx512))
    kernels.push_back({"avx512", {mode::quantize_row_avx512, mode::bf16_row_avx512}});
#endif
  std::vector<std::vector<float>> rows;
  for (int64_t k : {1, 7, 8, 9, 15, 16, 17, 31, 100, 1024, 4099}) rows.push_back(randn(k, rng));
  rows.push_back(std::vector<float>(37, 0.0f));
  std::vector<float> ties;                     // amax 127: x * inv = x, so .5 is a tie
  for (int i = -20; i <= 20; ++i) ties.push_back(i + 0.5f);
  ties.push_back(127.0f);
  rows.push_back(ties);
  rows.push_back({-0.0f, 1e-40f, -1e-42f, 3.0f, -3.0f, 1e-45f, 0.0f, 2.0f, 5e-39f});
  std::vector<float> nan_row = randn(40, rng), inf_row = randn(23, rng);
  nan_row[33] = NAN;
  inf_row[5] = -INFINITY;
  rows.push_back(nan_row);
  rows.push_back(inf_row);
  std::vector<float> bits_row;                 // bf16 ties and NaN payloads, as raw bits
  for (uint32_t b : {0x3f808000u, 0x3f818000u, 0xbf808000u, 0x7f7fffffu, 0x7f800000u,
                     0xff800000u, 0x7fc00001u, 0x7f800001u, 0xffbfffffu, 0x00008000u,
                     0x80018000u, 0x3f807fffu, 0x3f808001u, 0x4b000000u, 0x00000000u,
                     0x80000000u, 0x12345678u}) {
    float f;
    std::memcpy(&f, &b, 4);
    bits_row.push_back(f);
  }
  rows.push_back(bits_row);
  for (const auto& [name, fns] : kernels) {
    int64_t diffs = 0;
    for (const auto& row : rows) {
      const int64_t k = static_cast<int64_t>(row.size());
      for (bool u : {false, true}) {
        std::vector<int8_t> qr(k + 16, 7), qv(k + 16, 7);
        bool fr = false, fv = false;
        const float ar = mode::quantize_row_generic(row.data(), k, u, qr.data(), &fr);
        const float av = fns.first(row.data(), k, u, qv.data(), &fv);
        // A row refused as non-finite only needs the flag; its amax and values are never used.
        diffs += fr != fv;
        if (fr)
          diffs += std::memcmp(&ar, &av, 4) != 0 || std::memcmp(qr.data(), qv.data(), k + 16) != 0;
      }
      std::vector<uint16_t> br(k + 8, 7), bv(k + 8, 7);
      mode::bf16_row_generic(row.data(), k, br.data());
      fns.second(row.data(), k, bv.data());
      diffs += std::memcmp(br.data(), bv.data(), 2 * (k + 8)) != 0;
    }
    report(diffs == 0, "row kernels " + name + " (int8 quantisation, bf16 rounding) bit-exact on " +
                           std::to_string(rows.size()) + " rows (" + std::to_string(diffs) +
                           " differ)");
  }
  if (kernels.empty()) std::printf("skip row kernels: no AVX2 or AVX-512 on this CPU\n");
}

// f() must throw std::invalid_argument whose message contains `needle` (another error with the
// same type would otherwise pass).
template <typename F>
void expect_throw(F f, const char* needle, const char* what) {
  try {
    f();
  } catch (const std::invalid_argument& e) {
    const bool ok = std::string(e.what()).find(needle) != std::string::npos;
    if (!ok) std::printf("     message was: %s\n", e.what());
    report(ok, what);
    return;
  }
  report(false, what);
}

// A weight keeps the kernel set it was packed with: switching the level or the dot kernel later
// changes neither its kernel nor a bit of its output; weights packed afterwards get the new one.
void check_kernels_stay_with_the_weight(std::mt19937& rng) {
  const int64_t M = 5, N = 40, K = 100;
  const auto w = randn(N * K, rng), x = randn(M * K, rng);
  const std::vector<std::string> isas = mode::available_isas();
  for (auto [type, compute] : {std::pair{mode::WeightType::kF32, mode::Compute::kF32},
                               {mode::WeightType::kBF16, mode::Compute::kBF16},
                               {mode::WeightType::kI8, mode::Compute::kI8}}) {
    const mode::Layout layout = mode::layout_of(type, compute);
    mode::set_kernel_isa("generic");
    const mode::PackedMatrix early(w.data(), N, K, type, {}, compute);
    std::vector<float> before(M * N), after(M * N);
    mode::packed_linear(x.data(), M, K, early, nullptr, before.data(), N, 2);
    mode::set_kernel_isa(isas.back());
    const mode::PackedMatrix late(w.data(), N, K, type, {}, compute);
    mode::packed_linear(x.data(), M, K, early, nullptr, after.data(), N, 2);
    const std::string label = "packed at generic, run at " + isas.back() + " (" +
                              mode::compute_name(compute) + ")";
    report(std::string(early.kernels().name) == "generic" &&
               std::memcmp(before.data(), after.data(), before.size() * 4) == 0,
           (label + ": keeps the generic kernel, the same bits").c_str());
    report(std::string(late.kernels().name) == mode::dot_kernel_name(layout),
           (label + ": a weight packed after the switch runs " + mode::dot_kernel_name(layout))
               .c_str());
  }
  mode::set_kernel_isa("auto");
}

}  // namespace

int main() {
  std::printf("kernel levels usable here:");
  for (const auto& i : mode::available_isas()) std::printf(" %s", i.c_str());
  std::printf("\ndot kernels usable here: pairs");
  for (const auto& k : mode::available_dot_kernels(mode::Layout::kPairs)) std::printf(" %s", k.c_str());
  std::printf("; quads");
  for (const auto& k : mode::available_dot_kernels(mode::Layout::kQuads)) std::printf(" %s", k.c_str());
  std::printf("\n");
  std::mt19937 rng(3);
  for (auto mnk : {std::vector<int64_t>{1, 16, 32}, {14, 48, 1024}, {14, 33, 100}, {3, 17, 7},
                   {40, 40, 130}, {16, 16, 64}, {6, 16, 64}, {11, 24, 192}, {17, 5, 200}, {32, 64, 96}, {33, 20, 65},
                   // past one row block (kBlockM = 120), not a multiple of it
                   {250, 40, 130}, {121, 33, 65}})
    run_case(mnk[0], mnk[1], mnk[2], rng);
  check_row_kernels(rng);
  check_kernels_stay_with_the_weight(rng);
  std::vector<float> w(64, 1.0f);
  expect_throw([&] { mode::PackedMatrix(w.data(), 8, 8, mode::WeightType::kF32, {},
                                        mode::Compute::kBF16); },
               "compute='bfloat16' needs weights='bfloat16', got weights='float32'",
               "bfloat16 compute on float32 weights is refused");
  expect_throw([&] { mode::PackedMatrix(w.data(), 8, 8, mode::WeightType::kBF16, {},
                                        mode::Compute::kI8); },
               "compute='int8' needs weights='int8', got weights='bfloat16'",
               "int8 compute on bfloat16 weights is refused");
  expect_throw([] { mode::parse_compute("float16"); }, "compute precision must be",
               "an unknown compute precision is refused");
  expect_throw([] { mode::set_dot_kernel(mode::Layout::kQuads, "avx3"); },
               "unknown dot kernel 'avx3'; choose from 'auto'", "an unknown dot kernel is refused");
  expect_throw([] { mode::set_dot_kernel(mode::Layout::kPairs, "avx_vnni"); },
               "unknown dot kernel 'avx_vnni'", "AVX-VNNI (int8 only) is refused for bfloat16 compute");
  std::vector<float> bad(16, NAN);
  mode::PackedMatrix q(w.data(), 2, 8, mode::WeightType::kI8, {}, mode::Compute::kI8);
  std::vector<float> y(4);
  expect_throw([&] { mode::packed_linear(bad.data(), 2, 8, q, nullptr, y.data(), 2, 1); },
               "int8 compute: activations must be finite (row 0)", "int8 compute refuses non-finite activations");
  std::printf(failures ? "%d FAILURES\n" : "all passed\n", failures);
  return failures ? 1 : 0;
}
