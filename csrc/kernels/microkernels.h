// The micro-kernels behind panel_kernel and the SwiGLU epilogue, one set per ISA.
//
// panel_<isa>(x, m, ldx, w, K, acc, accumulate, scale): acc[m][16] (+)= x[m, :K] . panel, where the
// panel is [K][16] weights (fp32, bf16 bits or int8) widened to fp32 in registers; int8 partial
// sums are multiplied by the 16 row scales. swiglu_epilogue_<isa>: acc rows hold
// [8 value | 8 gate]; dst[r, 0:8] = weight * (value + bv) * silu(gate + bg).
// The generic set is the scalar reference every ISA is tested against (same numerics up to
// summation order and the vector expf).
#pragma once

#include <cstdint>

namespace mode {

void panel_generic(const float* x, int64_t m, int64_t ldx, const float* w, int64_t K, float* acc,
                   bool accumulate, const float* scale);
void panel_generic(const float* x, int64_t m, int64_t ldx, const uint16_t* w, int64_t K,
                   float* acc, bool accumulate, const float* scale);
void panel_generic(const float* x, int64_t m, int64_t ldx, const int8_t* w, int64_t K, float* acc,
                   bool accumulate, const float* scale);
void swiglu_epilogue_generic(const float* acc, int64_t m, const float* bias, float weight,
                             float* dst, int64_t ld);

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define MODE_X86 1
void panel_avx2(const float* x, int64_t m, int64_t ldx, const float* w, int64_t K, float* acc,
                bool accumulate, const float* scale);
void panel_avx2(const float* x, int64_t m, int64_t ldx, const uint16_t* w, int64_t K, float* acc,
                bool accumulate, const float* scale);
void panel_avx2(const float* x, int64_t m, int64_t ldx, const int8_t* w, int64_t K, float* acc,
                bool accumulate, const float* scale);
void swiglu_epilogue_avx2(const float* acc, int64_t m, const float* bias, float weight, float* dst,
                          int64_t ld);
// AVX-512 (F, BW, VL, DQ): up to 14 tokens x 16 outputs per pass, one zmm accumulator per token.
void panel_avx512(const float* x, int64_t m, int64_t ldx, const float* w, int64_t K, float* acc,
                  bool accumulate, const float* scale);
void panel_avx512(const float* x, int64_t m, int64_t ldx, const uint16_t* w, int64_t K,
                  float* acc, bool accumulate, const float* scale);
void panel_avx512(const float* x, int64_t m, int64_t ldx, const int8_t* w, int64_t K, float* acc,
                  bool accumulate, const float* scale);
#endif

}  // namespace mode
