// peak_rate (kernels/peak.h): a kernel's register-only peak loop, kept beside that kernel, run on
// every thread, with its arguments checked and its closed-form checksum.
#include "kernels/peak.h"

#include <omp.h>

#include <string>

#include "kernels/check.h"
#include "kernels/isa.h"
#include "kernels/microkernels.h"

namespace mode {
namespace {

// The loops live beside the kernels they model (microkernel_avx2_dot.cpp, microkernel_avx2.cpp),
// compiled for their ISA; their constants (kernels/microkernels.h) give the closed forms here.
constexpr int64_t kMaxIterations = int64_t{1} << 24;

struct Mix {
  const char* name;
  int64_t macs_per_iteration;
  double (*loop)(int64_t);
};

const Mix* find_mix(const std::string& name) {
#ifdef MODE_X86
  static const Mix mixes[] = {{"quads_avx2", kPeakQuadsRows * 64, peak_quads_avx2},
                              {"rows_fma_avx2", kPeakFmaChains * 8, peak_rows_fma_avx2}};
  for (const Mix& m : mixes)
    if (name == m.name) return &m;
#endif
  return nullptr;
}

std::string mix_names() {
  std::string out;
  for (const auto& n : peak_mixes()) out += (out.empty() ? "" : ", ") + n;
  return out.empty() ? "none on this CPU" : out;
}

}  // namespace

std::vector<std::string> peak_mixes() {
  if (!isa_usable(kAvx2)) return {};
  return {"quads_avx2", "rows_fma_avx2"};
}

double peak_checksum(const std::string& mix, int64_t iterations, int threads) {
  const double n = static_cast<double>(iterations) * threads;
  if (mix == "quads_avx2") {
    double per_lane = 0;                     // 8 int32 lanes per accumulator, 2 per row
    for (int r = 0; r < kPeakQuadsRows; ++r)
      per_lane += 4.0 * peak_quads_a(r) * (kPeakQuadsW0 + kPeakQuadsW1);
    return n * 8 * per_lane;
  }
  require(mix == "rows_fma_avx2", [&] { return "unknown peak mix '" + mix + "'"; });
  return n * kPeakFmaChains * 8 * 0.5;
}

PeakRate peak_rate(const std::string& mix, int64_t iterations, int num_threads) {
  const Mix* m = find_mix(mix);
  require(m != nullptr && isa_usable(kAvx2), [&] {
    return "peak mix '" + mix + "' is not one this CPU runs; choose from: " + mix_names();
  });
  // The checksum stays exact (int32 lanes, fp32 half-integers) up to 2^24 iterations.
  require(iterations >= 1 && iterations <= kMaxIterations, [&] {
    return "iterations must be in [1, " + std::to_string(kMaxIterations) + "], got " +
           std::to_string(iterations);
  });
  require(num_threads >= 0, "num_threads must be >= 0 (0: OpenMP's default)");
  const int threads = num_threads > 0 ? num_threads : omp_get_max_threads();
  double checksum = 0;
  int team = 0;
  const double t0 = omp_get_wtime();
#pragma omp parallel num_threads(threads) reduction(+ : checksum)
  {
#pragma omp single nowait
    team = omp_get_num_threads();          // OpenMP may give fewer threads than asked
    checksum += m->loop(iterations);
  }
  const double seconds = omp_get_wtime() - t0;
  PeakRate r;
  r.threads = team;
  r.seconds = seconds;
  r.macs_per_iteration = m->macs_per_iteration;
  r.macs_per_s = static_cast<double>(m->macs_per_iteration) * iterations * team / seconds;
  r.checksum = checksum;
  return r;
}

}  // namespace mode
