// Run-time ISA selection: CPUID through the compiler's builtins, cached in an atomic.
#include "kernels/isa.h"

#include <atomic>

#include "kernels/check.h"

namespace mode {
namespace {
std::atomic<int> g_isa{-1};
}  // namespace

bool cpu_has_avx2() {
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
  return false;
#endif
}

Isa active_isa() {
  int v = g_isa.load(std::memory_order_relaxed);
  if (v < 0) {
    v = cpu_has_avx2() ? kAvx2 : kGeneric;
    g_isa.store(v, std::memory_order_relaxed);
  }
  return static_cast<Isa>(v);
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

}  // namespace mode
