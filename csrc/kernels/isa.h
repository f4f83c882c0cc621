// Which micro-kernels run: read from the CPU and the OS once, or forced (tests, benchmarks).
//
// A level is usable when the CPU reports its instructions (CPUID) and the OS saves the registers
// they use (XGETBV: YMM for AVX2, opmask + ZMM for AVX-512, tile state for AMX). Levels, lowest
// first: "generic" (scalar, any CPU); "avx2" (AVX2 + FMA; its int8 dot kernel uses AVX-VNNI
// where the CPU has it); "avx512" (AVX-512 F/BW/VL/DQ on top of avx2; its dot-product kernels
// use AVX512_BF16 / AVX512_VNNI where the CPU has them, the AVX2 ones otherwise); "amx"
// (AMX-TILE/BF16/INT8 on top of avx512, after the kernel granted this process the tile data
// state through arch_prctl(ARCH_REQ_XCOMP_PERM)). The active level is the highest usable one
// unless MODE_KERNEL_ISA or set_kernel_isa() names a lower one; naming a level the CPU cannot
// run, or an unknown one, is an error, never a silent fallback.
#pragma once

#include <string>
#include <vector>

namespace mode {

enum Isa : int { kGeneric = 0, kAvx2 = 1, kAvx512 = 2, kAmx = 3 };

// What this CPU and OS offer, each feature checked in CPUID and, where it needs register state,
// in XCR0. Cached after the first call.
struct CpuFeatures {
  bool avx2 = false, fma = false;
  bool avx512f = false, avx512bw = false, avx512vl = false, avx512dq = false;
  bool avx512_vnni = false, avx512_bf16 = false, avx_vnni = false;
  bool os_ymm = false, os_zmm = false, os_amx = false;
  bool amx_tile = false, amx_bf16 = false, amx_int8 = false;
  bool amx_permission = false;    // ARCH_REQ_XCOMP_PERM(XTILEDATA) granted to this process
};
const CpuFeatures& cpu_features();

bool isa_usable(Isa isa);
Isa active_isa();
const char* isa_name(Isa isa);

// The levels compiled into this build, lowest first, and those this CPU can run.
std::vector<std::string> compiled_isas();
std::vector<std::string> available_isas();

std::string kernel_isa();                     // the active level's name
// Resolve the active level now if nothing has yet ("auto": MODE_KERNEL_ISA or the highest
// usable); throws std::invalid_argument for an unknown or unusable MODE_KERNEL_ISA. The Python
// module calls it when it loads, so a bad setting fails the import instead of running silently
// on another level.
void init_kernel_isa();
// "auto" (the highest usable, or MODE_KERNEL_ISA when set) or a level's name; throws
// std::invalid_argument for an unknown name or one this CPU cannot run.
void set_kernel_isa(const std::string& isa);

}  // namespace mode
