// ctest: the kernels on the inputs a caller can give that once crashed them or gave wrong answers
// (issue 30's findings), each checked for the behaviour the fix promises: a clear
// std::invalid_argument (message matched), a std::bad_alloc instead of std::terminate, exact
// zeros for rows too small to quantise, the thread count the call asked for, no tile state left.
#include <omp.h>
#include <sys/resource.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <dirent.h>
#include <new>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

#include "kernels/int8.h"
#include "kernels/isa.h"
#include "kernels/microkernels.h"
#include "kernels/packed.h"
#include "kernels/swiglu_ref.h"

namespace {

int failures = 0;

void check(bool ok, const std::string& what) {
  std::printf("%s %s\n", ok ? "ok  " : "FAIL", what.c_str());
  if (!ok) ++failures;
}

// f() must throw std::invalid_argument whose message contains `needle`.
template <typename F>
void expect_invalid(F f, const std::string& needle, const std::string& what) {
  try {
    f();
  } catch (const std::invalid_argument& e) {
    const bool ok = std::string(e.what()).find(needle) != std::string::npos;
    if (!ok) std::printf("     message was: %s\n", e.what());
    check(ok, what);
    return;
  }
  check(false, what + " (nothing thrown)");
}

std::string num(float v) {
  char b[32];
  std::snprintf(b, sizeof b, "%g", v);
  return b;
}

int process_threads() {
  int n = 0;
  if (DIR* d = opendir("/proc/self/task")) {
    while (dirent* e = readdir(d)) n += e->d_name[0] != '.';
    closedir(d);
  }
  return n;
}

#if defined(__SANITIZE_ADDRESS__)
constexpr bool kAsan = true;
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
constexpr bool kAsan = true;
#else
constexpr bool kAsan = false;
#endif
#else
constexpr bool kAsan = false;
#endif

}  // namespace

int main() {
  // Finding 10: an unknown MODE_KERNEL_ISA is an error naming the valid levels (first, before
  // anything resolves the level).
  setenv("MODE_KERNEL_ISA", "sse9", 1);
  expect_invalid([] { mode::init_kernel_isa(); }, "MODE_KERNEL_ISA must be 'auto', 'amx'",
                 "an unknown MODE_KERNEL_ISA is refused by name");
  unsetenv("MODE_KERNEL_ISA");
  mode::init_kernel_isa();
  check(mode::kernel_isa() == mode::available_isas().back(), "auto resolves to the highest level");

  // Finding 7: prepare_rows' threaded branch (m * k >= 65536) uses the call's thread count. The
  // first parallel region of the process decides how many threads libgomp starts: with
  // num_threads = 1 it must start none, however many OpenMP would give by default.
  omp_set_num_threads(4);
  {
    const int64_t m = 40, k = 2048;                        // 81920 values: the threaded branch
    std::vector<float> x(m * k);
    std::mt19937 rng(3);
    std::normal_distribution<float> n01;
    for (auto& v : x) v = n01(rng);
    const int before = process_threads();
    mode::PreparedRows one, many;
    const mode::KernelSet quads = mode::choose_kernels(mode::WeightType::kI8, mode::Layout::kQuads);
    const mode::KernelSet pairs =
        mode::choose_kernels(mode::WeightType::kBF16, mode::Layout::kPairs);
    mode::prepare_rows(x.data(), m, k, k, quads, one, 1);
    check(process_threads() == before, "prepare_rows(num_threads=1) starts no thread (was " +
                                           std::to_string(before) + ", now " +
                                           std::to_string(process_threads()) + ")");
    mode::prepare_rows(x.data(), m, k, k, quads, many, 4);
    check(one.q == many.q && one.scale == many.scale,
          "the threaded prepare path gives the single-thread bits (quads)");
    mode::prepare_rows(x.data(), m, k, k, pairs, one, 1);
    mode::prepare_rows(x.data(), m, k, k, pairs, many, 4);
    check(one.bf16 == many.bf16, "the threaded prepare path gives the single-thread bits (pairs)");
  }
  omp_set_num_threads(2);

  // Finding 5: NaN / inf int8 weights are refused (std::max dropped NaN from the maximum).
  for (float bad : {NAN, INFINITY, -INFINITY}) {
    std::vector<float> w(4 * 8, 0.5f);
    w[2 * 8 + 5] = bad;
    expect_invalid([&] { mode::PackedMatrix(w.data(), 4, 8, mode::WeightType::kI8); },
                   "int8 weights must be finite (row 2, column 5)",
                   "int8 packing refuses " + num(bad));
    expect_invalid(
        [&] {
          mode::PackedMatrix(w.data(), 4, 8, mode::WeightType::kI8, {}, mode::Compute::kI8);
        },
        "int8 weights must be finite", "W8A8 packing refuses " + num(bad));
  }

  // Finding 6: a row whose largest magnitude is below 2^-119 quantises to zeros with scale 0
  // (127 / amax overflowed to inf, then NaN and arbitrary int8 values), at every row kernel.
  {
    const int64_t k = 37;
    for (float tiny : {1e-37f, 3e-38f, 1e-40f /* denormal */, 0x1p-121f}) {
      std::vector<float> x(k);                          // 0 and +-tiny, +-2 tiny: max 2 tiny
      for (int64_t c = 0; c < k; ++c) x[c] = tiny * ((c % 3) - 1.0f) * (1 + c % 2);
      using Quantize = float (*)(const float*, int64_t, bool, int8_t*, bool*);
      std::vector<std::pair<const char*, Quantize>> kernels{{"generic", mode::quantize_row_generic}};
#ifdef MODE_X86
      if (mode::isa_usable(mode::kAvx2)) kernels.push_back({"avx2", mode::quantize_row_avx2});
      if (mode::isa_usable(mode::kAvx512)) kernels.push_back({"avx512", mode::quantize_row_avx512});
#endif
      for (auto [name, quantize] : kernels) {
        std::vector<int8_t> q(k, 99);
        bool finite = false;
        const float amax = quantize(x.data(), k, false, q.data(), &finite);
        bool zeros = true;
        for (int8_t v : q) zeros = zeros && v == 0;
        check(finite && zeros && mode::int8_scale(amax) == 0.0f,
              std::string(name) + ": a row of magnitude " + num(tiny) +
                  " quantises to zeros with scale 0");
      }
    }
    // Just above the bound the rule is the ordinary one: +-127 at the largest magnitude.
    std::vector<float> x{0x1p-119f, -0x1p-119f, 0.5f * 0x1p-119f};
    std::vector<int8_t> q(3);
    bool finite;
    mode::quantize_row_generic(x.data(), 3, false, q.data(), &finite);
    check(q[0] == 127 && q[1] == -127 && q[2] == 64, "a row at 2^-119 quantises as usual");
    // Through a W8A8 linear: a tiny row gives the bias exactly, a normal row beside it is intact.
    const int64_t n = 16, kk = 64;
    std::vector<float> w(n * kk), bias(n), xs(2 * kk), y(2 * n);
    std::mt19937 rng(5);
    std::normal_distribution<float> n01;
    for (auto& v : w) v = n01(rng);
    for (auto& v : bias) v = n01(rng);
    for (int64_t c = 0; c < kk; ++c) {
      xs[c] = 1e-37f * n01(rng);
      xs[kk + c] = n01(rng);
    }
    mode::PackedMatrix pw(w.data(), n, kk, mode::WeightType::kI8, {}, mode::Compute::kI8);
    mode::packed_linear(xs.data(), 2, kk, pw, bias.data(), y.data(), n, 1);
    bool exact = true, finite_row = true;
    for (int64_t j = 0; j < n; ++j) {
      exact = exact && y[j] == bias[j];
      finite_row = finite_row && std::isfinite(y[n + j]);
    }
    check(exact && finite_row, "W8A8: a row of 1e-37 gives the bias exactly");
  }

  // Finding 8: W8A8 refuses more input columns than the int32 sums hold exactly.
  {
    const int64_t k = mode::kMaxInt8Cols + 1;
    std::vector<float> w(k, 0.25f);
    expect_invalid(
        [&] {
          mode::PackedMatrix(w.data(), 1, k, mode::WeightType::kI8, {}, mode::Compute::kI8);
        },
        "input columns exceed 133120", "W8A8 refuses K = 133121");
    mode::PackedMatrix ok(w.data(), 1, mode::kMaxInt8Cols, mode::WeightType::kI8, {},
                          mode::Compute::kI8);
    check(ok.cols_padded() == mode::kMaxInt8Cols, "W8A8 takes K = 133120");
    // int8 weights with fp32 compute accumulate in fp32: no bound.
    mode::PackedMatrix rows(w.data(), 1, k, mode::WeightType::kI8);
    check(rows.cols() == k, "int8 weights with fp32 compute take K = 133121");
  }

  // Finding 9: the avx512 level needs what the avx2 level needs (FMA among it).
  check(!mode::isa_usable(mode::kAvx512) || mode::isa_usable(mode::kAvx2),
        "avx512 usable implies avx2 (and FMA) usable");

  // Finding 3: the AMX dot kernel forced below the amx level leaves no tile state behind.
#ifdef MODE_X86
  if (mode::isa_usable(mode::kAmx)) {
    mode::set_kernel_isa("avx512");
    mode::set_dot_kernel(mode::Layout::kQuads, "amx");
    const int64_t n = 64, kk = 128, m = 20;
    std::vector<float> w(n * kk, 0.01f), x(m * kk, 1.0f), y(m * n);
    mode::PackedMatrix pw(w.data(), n, kk, mode::WeightType::kI8, {}, mode::Compute::kI8);
    mode::packed_linear(x.data(), m, kk, pw, nullptr, y.data(), n, 2);
    int held = 0;
#pragma omp parallel num_threads(2) reduction(+ : held)
    held += mode::amx_tiles_held();
    check(held == 0, "no thread holds tiles after an AMX call below the amx level");
    mode::set_dot_kernel(mode::Layout::kQuads, "auto");
    mode::set_kernel_isa("auto");
  } else {
    std::printf("skip AMX below the amx level: this CPU has no AMX\n");
  }
#endif

  // Finding 2: an allocation that fails in the reference kernel is a std::bad_alloc for the
  // caller, not std::terminate from inside its parallel region. The address space is capped so
  // that the 1 GiB per-thread hidden activations cannot be had (not under ASan, which reserves
  // terabytes of shadow memory).
  if (kAsan) {
    std::printf("skip bad_alloc injection: AddressSanitizer build\n");
  } else {
    const int64_t T = 1024, D = 4, H = int64_t(1) << 19;
    std::vector<float> x(T * D, 0.1f), w_in(2 * H * D, 0.01f), b_in(2 * H), w_out(D * H, 0.01f),
        out(T * D);
    std::vector<int64_t> ids{0};
    std::vector<float> wts{1.0f};
    mode::ExpertBank bank{w_in.data(), b_in.data(), w_out.data(), 1, D, H};
    rlimit old;
    getrlimit(RLIMIT_AS, &old);
    rlimit cap = old;
    cap.rlim_cur = 1536ull << 20;   // 1.5 GiB of address space: this test uses ~70 MB
    setrlimit(RLIMIT_AS, &cap);
    bool threw = false;
    try {
      mode::swiglu_experts_ref(x.data(), T, bank, ids.data(), wts.data(), 1, out.data(), 2);
    } catch (const std::bad_alloc&) {
      threw = true;
    }
    setrlimit(RLIMIT_AS, &old);
    check(threw, "swiglu_experts_ref: an allocation failure is a std::bad_alloc");
  }

  std::printf(failures ? "%d FAILURES\n" : "all passed\n", failures);
  return failures ? 1 : 0;
}
