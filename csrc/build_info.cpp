#include "build_info.h"

#include <omp.h>

#include <Eigen/Core>
#include <string>

namespace mode {
namespace {

std::string compiled_isa() {
  std::string s;
  [[maybe_unused]] auto add = [&s](const char* name) { s += s.empty() ? name : std::string(" ") + name; };
#if defined(__SSE4_2__)
  add("sse4.2");
#endif
#if defined(__AVX2__)
  add("avx2");
#endif
#if defined(__FMA__)
  add("fma");
#endif
#if defined(__AVX512F__)
  add("avx512f");
#endif
#if defined(__AVX512BF16__)
  add("avx512bf16");
#endif
#if defined(__AMX_TILE__)
  add("amx-tile");
#endif
  return s.empty() ? "baseline" : s;
}

std::string cpu_features() {
  std::string s;
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
  __builtin_cpu_init();
  auto add = [&s](bool on, const char* name) {
    if (on) s += s.empty() ? name : std::string(" ") + name;
  };
  add(__builtin_cpu_supports("avx2"), "avx2");
  add(__builtin_cpu_supports("fma"), "fma");
  add(__builtin_cpu_supports("avx512f"), "avx512f");
  add(__builtin_cpu_supports("avx512bw"), "avx512bw");
  add(__builtin_cpu_supports("avx512vnni"), "avx512vnni");
  add(__builtin_cpu_supports("avx512bf16"), "avx512bf16");
#endif
  return s.empty() ? "unknown" : s;
}

}  // namespace

std::map<std::string, std::string> build_info() {
  return {
      {"compiler", MODE_COMPILER_ID},
      {"compiled_isa", compiled_isa()},
      {"cpu_features", cpu_features()},
      {"openmp", std::to_string(_OPENMP)},
      {"omp_max_threads", std::to_string(omp_get_max_threads())},
      {"eigen", std::to_string(EIGEN_WORLD_VERSION) + "." + std::to_string(EIGEN_MAJOR_VERSION) +
                    "." + std::to_string(EIGEN_MINOR_VERSION)},
  };
}

}  // namespace mode
