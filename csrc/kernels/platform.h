// Where the x86 kernels exist: MODE_X86 is defined on x86-64 with GCC or Clang (each SIMD
// function carries its own target attribute), and in the emulated test build (MODE_EMULATED:
// the AVX-512 and AMX sources against SIMDe and a tile model, on any CPU). The one definition.
#pragma once

#if (defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))) || defined(MODE_EMULATED)
#define MODE_X86 1
#endif
