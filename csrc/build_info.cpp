#include "build_info.h"

#include <omp.h>

#include <Eigen/Core>
#include <string>
#include <vector>

#include "kernels/isa.h"

namespace mode {
namespace {

// "baseline": the build itself uses no ISA flags beyond x86-64 (each SIMD kernel carries its own
// target attribute), so the library loads on any x86-64 CPU.
std::string compiled_isa() {
  std::string s;
  [[maybe_unused]] auto add = [&s](const char* name) { s += s.empty() ? name : std::string(" ") + name; };
#if defined(__AVX2__)
  add("avx2");
#endif
#if defined(__AVX512F__)
  add("avx512f");
#endif
  return s.empty() ? "baseline" : s;
}

std::string join(const std::vector<std::string>& names) {
  std::string s;
  for (const auto& n : names) s += s.empty() ? n : " " + n;
  return s;
}

// Every feature the kernels dispatch on, each checked in CPUID and (for register state) XCR0.
std::string cpu_feature_names() {
  const CpuFeatures& f = cpu_features();
  std::vector<std::string> on;
  auto add = [&on](bool v, const char* name) { if (v) on.push_back(name); };
  add(f.avx2, "avx2");
  add(f.fma, "fma");
  add(f.avx512f, "avx512f");
  add(f.avx512bw, "avx512bw");
  add(f.avx512vl, "avx512vl");
  add(f.avx512dq, "avx512dq");
  add(f.avx512_vnni, "avx512_vnni");
  add(f.avx512_bf16, "avx512_bf16");
  add(f.avx_vnni, "avx_vnni");
  add(f.amx_tile, "amx_tile");
  add(f.amx_bf16, "amx_bf16");
  add(f.amx_int8, "amx_int8");
  add(f.amx_permission, "amx_permission");
  return on.empty() ? "none" : join(on);
}

}  // namespace

std::map<std::string, std::string> build_info() {
  return {
      {"compiler", MODE_COMPILER_ID},
      {"commit", MODE_GIT_COMMIT},
      {"compiled_isa", compiled_isa()},
      {"cpu_features", cpu_feature_names()},
      {"kernel_isas_compiled", join(compiled_isas())},
      {"kernel_isas_available", join(available_isas())},
      {"openmp", std::to_string(_OPENMP)},
      {"omp_max_threads", std::to_string(omp_get_max_threads())},
      {"eigen", std::to_string(EIGEN_WORLD_VERSION) + "." + std::to_string(EIGEN_MAJOR_VERSION) +
                    "." + std::to_string(EIGEN_MINOR_VERSION)},
  };
}

}  // namespace mode
