// Run-time ISA selection: CPUID and XGETBV read once, the choice cached in an atomic.
#include "kernels/isa.h"

#include <atomic>
#include <cstdint>
#include <cstdio>
#include <cstdlib>

#include "kernels/check.h"
#include "kernels/platform.h"

#ifdef MODE_X86
#include <cpuid.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif

namespace mode {
namespace {

std::atomic<int> g_isa{-1};

#ifdef MODE_X86
uint64_t read_xcr0() {
  uint32_t eax, edx;
  __asm__ volatile("xgetbv" : "=a"(eax), "=d"(edx) : "c"(0));
  return (static_cast<uint64_t>(edx) << 32) | eax;
}
#endif

CpuFeatures detect() {
  CpuFeatures f;
#ifdef MODE_X86
  unsigned a, b, c, d;
  if (!__get_cpuid(1, &a, &b, &c, &d)) return f;
  const bool osxsave = (c >> 27) & 1, fma = (c >> 12) & 1;
  const uint64_t xcr0 = osxsave ? read_xcr0() : 0;
  f.os_ymm = (xcr0 & 0x6) == 0x6;                      // SSE + AVX state
  f.os_zmm = f.os_ymm && (xcr0 & 0xe0) == 0xe0;        // opmask, ZMM_Hi256, Hi16_ZMM
  f.os_amx = (xcr0 & 0x60000) == 0x60000;              // XTILECFG + XTILEDATA
  unsigned max_leaf = __get_cpuid_max(0, nullptr);
  if (max_leaf < 7) return f;
  __cpuid_count(7, 0, a, b, c, d);
  f.fma = fma && f.os_ymm;
  f.avx2 = ((b >> 5) & 1) && f.os_ymm;
  f.avx512f = ((b >> 16) & 1) && f.os_zmm;
  f.avx512dq = ((b >> 17) & 1) && f.os_zmm;
  f.avx512bw = ((b >> 30) & 1) && f.os_zmm;
  f.avx512vl = ((b >> 31) & 1) && f.os_zmm;
  f.avx512_vnni = ((c >> 11) & 1) && f.os_zmm;
  f.amx_bf16 = ((d >> 22) & 1) && f.os_amx;
  f.amx_tile = ((d >> 24) & 1) && f.os_amx;
  f.amx_int8 = ((d >> 25) & 1) && f.os_amx;
  __cpuid_count(7, 1, a, b, c, d);
  f.avx_vnni = ((a >> 4) & 1) && f.os_ymm;
  f.avx512_bf16 = ((a >> 5) & 1) && f.os_zmm;
#if defined(__linux__)
  if (f.amx_tile) {
    // Linux enables the 8 KB tile data state per process on request (kernel 5.16+); without
    // the grant the first tile instruction faults.
    constexpr long kArchGetXcompPerm = 0x1022, kArchReqXcompPerm = 0x1023, kXtiledata = 18;
    unsigned long mask = 0;
    if (syscall(SYS_arch_prctl, kArchReqXcompPerm, kXtiledata) == 0 &&
        syscall(SYS_arch_prctl, kArchGetXcompPerm, &mask) == 0)
      f.amx_permission = (mask >> kXtiledata) & 1;
  }
#endif
#endif
  return f;
}

bool compiled(Isa isa) {
#ifdef MODE_X86
  return isa == kGeneric || isa == kAvx2 || isa == kAvx512 || isa == kAmx;
#else
  return isa == kGeneric;
#endif
}

Isa parse(const std::string& name, const char* source) {
  if (name == "generic") return kGeneric;
  if (name == "avx2") return kAvx2;
  if (name == "avx512") return kAvx512;
  if (name == "amx") return kAmx;
  throw std::invalid_argument(std::string(source) +
                              " must be 'auto', 'amx', 'avx512', 'avx2' or 'generic', got '" +
                              name + "'");
}

Isa highest_usable() {
  for (Isa isa : {kAmx, kAvx512, kAvx2})
    if (isa_usable(isa)) return isa;
  return kGeneric;
}

Isa resolve(const std::string& name, const char* source = "isa") {
  if (name != "auto") {
    const Isa isa = parse(name, source);
    require(isa_usable(isa), std::string("this CPU (or this build) cannot run the ") + name +
                                 " kernels; available: " +
                                 [] {
                                   std::string s;
                                   for (const auto& n : available_isas()) s += n + " ";
                                   return s;
                                 }());
    return isa;
  }
  const char* env = std::getenv("MODE_KERNEL_ISA");
  if (env && *env && std::string(env) != "auto") return resolve(env, "MODE_KERNEL_ISA");
  return highest_usable();
}

}  // namespace

const CpuFeatures& cpu_features() {
  static const CpuFeatures features = detect();
  return features;
}

bool isa_usable(Isa isa) {
  if (!compiled(isa)) return false;
  const CpuFeatures& f = cpu_features();
  switch (isa) {
    case kGeneric: return true;
    case kAvx2: return f.avx2 && f.fma;
    // The avx512 level runs the AVX2 epilogue and row kernels beside its own (FMA included).
    case kAvx512:
      return isa_usable(kAvx2) && f.avx512f && f.avx512bw && f.avx512vl && f.avx512dq;
    case kAmx:
      return isa_usable(kAvx512) && f.amx_tile && f.amx_bf16 && f.amx_int8 && f.amx_permission;
  }
  return false;
}

const char* isa_name(Isa isa) {
  return isa == kAmx ? "amx" : isa == kAvx512 ? "avx512" : isa == kAvx2 ? "avx2" : "generic";
}

Isa active_isa() {
  int v = g_isa.load(std::memory_order_relaxed);
  if (v < 0) {
    Isa isa;
    try {
      isa = resolve("auto");
    } catch (const std::invalid_argument& err) {
      // Kernels may ask first from inside a parallel region, where nothing may throw. The Python
      // module resolves the level when it loads (init_kernel_isa), so a bad MODE_KERNEL_ISA is an
      // ImportError there; only a C++ program that never called init_kernel_isa gets here.
      std::fprintf(stderr, "mode: MODE_KERNEL_ISA refused (%s); running the generic kernels\n",
                   err.what());
      isa = kGeneric;
    }
    v = isa;
    g_isa.store(v, std::memory_order_relaxed);
  }
  return static_cast<Isa>(v);
}

void init_kernel_isa() {
  if (g_isa.load() < 0) g_isa.store(resolve("auto"));
}

std::vector<std::string> compiled_isas() {
  std::vector<std::string> out;
  for (Isa isa : {kGeneric, kAvx2, kAvx512, kAmx})
    if (compiled(isa)) out.push_back(isa_name(isa));
  return out;
}

std::vector<std::string> available_isas() {
  std::vector<std::string> out;
  for (Isa isa : {kGeneric, kAvx2, kAvx512, kAmx})
    if (isa_usable(isa)) out.push_back(isa_name(isa));
  return out;
}

std::string kernel_isa() { return isa_name(active_isa()); }

void set_kernel_isa(const std::string& isa) { g_isa.store(resolve(isa)); }

}  // namespace mode
