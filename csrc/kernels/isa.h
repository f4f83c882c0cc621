// Which micro-kernels run: read from the CPU once, or forced (tests, benchmarks).
#pragma once

#include <string>

namespace mode {

enum Isa : int { kGeneric = 0, kAvx2 = 1 };

bool cpu_has_avx2();  // AVX2 and FMA
Isa active_isa();

// "avx2" (AVX2 + FMA, chosen when the CPU has them) or "generic".
std::string kernel_isa();
void set_kernel_isa(const std::string& isa);  // "auto", "avx2" or "generic"; throws if unsupported

}  // namespace mode
