// The row kernels of prepare_rows (kernels/packed.cpp): one activation row quantised to int8
// (W8A8) or rounded to bf16, AVX2 and AVX-512, the same bits as the scalar rule
// (quantize_row_generic / bf16_row_generic). At batch 1 the scalar loops took about 0.5 ms per
// paper-preset layer, a tenth of a W8A8 step. Each function carries its own target attribute;
// prepare_rows calls them only at the level they need. Not part of the emulated build (SIMDe
// 0.7.4 lacks the masked loads and stores): ctest compares them with the scalar rule on the CPU.
#include "kernels/microkernels.h"

#ifdef MODE_X86
#include <immintrin.h>

#include <algorithm>
#include <cmath>

#include "kernels/bf16.h"
#include "kernels/int8.h"

#define MODE_AVX2 __attribute__((target("avx2,fma")))
#define MODE_AVX512_ROWS __attribute__((target("avx512f,avx512bw,avx512vl,avx512dq")))

namespace mode {

// prepare_rows' rule, 8 values at a time (the tail by the scalar rule itself). The product
// x * inv, the round to nearest even (VROUNDPS, as nearbyint in the default rounding mode) and
// the clamp are those of quantize_int8, so the bits are the same.
MODE_AVX2 float quantize_row_avx2(const float* x, int64_t k, bool unsigned_q, int8_t* q,
                                  bool* finite) {
  const __m256 sign = _mm256_set1_ps(-0.0f), inf = _mm256_set1_ps(INFINITY);
  __m256 vmax = _mm256_setzero_ps(), bad = _mm256_setzero_ps();
  int64_t c = 0;
  for (; c + 8 <= k; c += 8) {
    const __m256 a = _mm256_andnot_ps(sign, _mm256_loadu_ps(x + c));
    bad = _mm256_or_ps(bad, _mm256_cmp_ps(a, inf, _CMP_NLT_UQ));     // NaN or +-inf
    vmax = _mm256_max_ps(vmax, a);
  }
  alignas(32) float lanes[8];
  _mm256_store_ps(lanes, vmax);
  float amax = 0.0f;
  for (float v : lanes) amax = std::max(amax, v);
  bool ok = _mm256_movemask_ps(bad) == 0;
  for (int64_t t = c; t < k; ++t) {
    ok = ok && std::isfinite(x[t]);
    amax = std::max(amax, std::fabs(x[t]));
  }
  *finite = ok;
  const float inv = int8_inverse_scale(amax);
  const __m256 vinv = _mm256_set1_ps(inv), lo = _mm256_set1_ps(-127.0f),
               hi = _mm256_set1_ps(127.0f);
  const __m128i flip = _mm_set1_epi8(unsigned_q ? static_cast<char>(0x80) : 0);
  for (c = 0; c + 8 <= k; c += 8) {
    __m256 y = _mm256_round_ps(_mm256_mul_ps(_mm256_loadu_ps(x + c), vinv),
                               _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    y = _mm256_max_ps(lo, _mm256_min_ps(hi, y));
    const __m256i i = _mm256_cvtps_epi32(y);
    const __m128i w = _mm_packs_epi32(_mm256_castsi256_si128(i), _mm256_extracti128_si256(i, 1));
    _mm_storel_epi64(reinterpret_cast<__m128i*>(q + c),
                     _mm_xor_si128(_mm_packs_epi16(w, w), flip));
  }
  for (; c < k; ++c) {
    const int8_t v = quantize_int8(x[c], inv);
    q[c] = unsigned_q ? static_cast<int8_t>(v ^ 0x80) : v;
  }
  return amax;
}

// to_bf16 on 8 values: NaN keeps its top bits with the quiet bit set, the rest round to nearest
// even by adding 0x7fff + the lowest kept bit.
MODE_AVX2 void bf16_row_avx2(const float* x, int64_t k, uint16_t* out) {
  const __m256i abs_mask = _mm256_set1_epi32(0x7fffffff), exp_all = _mm256_set1_epi32(0x7f800000);
  const __m256i round = _mm256_set1_epi32(0x7fff), one = _mm256_set1_epi32(1),
                quiet = _mm256_set1_epi32(0x40);
  int64_t c = 0;
  for (; c + 8 <= k; c += 8) {
    const __m256i b = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(x + c));
    const __m256i nan = _mm256_cmpgt_epi32(_mm256_and_si256(b, abs_mask), exp_all);
    const __m256i rounded = _mm256_srli_epi32(
        _mm256_add_epi32(b, _mm256_add_epi32(round, _mm256_and_si256(_mm256_srli_epi32(b, 16),
                                                                     one))), 16);
    const __m256i kept = _mm256_or_si256(_mm256_srli_epi32(b, 16), quiet);
    const __m256i h = _mm256_blendv_epi8(rounded, kept, nan);
    // 32 -> 16 bits (values < 65536, so the unsigned saturation never bites), in order.
    const __m128i w = _mm_packus_epi32(_mm256_castsi256_si128(h), _mm256_extracti128_si256(h, 1));
    _mm_storeu_si128(reinterpret_cast<__m128i*>(out + c), w);
  }
  for (; c < k; ++c) out[c] = to_bf16(x[c]);
}

// prepare_rows' rule, 16 values at a time, the tail under a mask: the product x * inv, the round
// to nearest even (VRNDSCALEPS, as nearbyint in the default rounding mode) and the clamp are
// those of quantize_int8, so the bits are the same; VPMOVSDB narrows the in-range values.
MODE_AVX512_ROWS float quantize_row_avx512(const float* x, int64_t k, bool unsigned_q, int8_t* q,
                                      bool* finite) {
  const __m512 inf = _mm512_set1_ps(INFINITY);
  __m512 vmax = _mm512_setzero_ps();
  __mmask16 bad = 0;
  for (int64_t c = 0; c < k; c += 16) {
    const __mmask16 live = k - c >= 16 ? __mmask16(0xffff) : __mmask16((1u << (k - c)) - 1);
    const __m512 a = _mm512_abs_ps(_mm512_maskz_loadu_ps(live, x + c));
    bad |= _mm512_mask_cmp_ps_mask(live, a, inf, _CMP_NLT_UQ);       // NaN or +-inf
    vmax = _mm512_max_ps(vmax, a);
  }
  alignas(64) float lanes[16];
  _mm512_store_ps(lanes, vmax);
  float amax = 0.0f;
  for (float v : lanes) amax = std::max(amax, v);
  *finite = bad == 0;
  const float inv = int8_inverse_scale(amax);
  const __m512 vinv = _mm512_set1_ps(inv), lo = _mm512_set1_ps(-127.0f),
               hi = _mm512_set1_ps(127.0f);
  const __m128i flip = _mm_set1_epi8(unsigned_q ? static_cast<char>(0x80) : 0);
  for (int64_t c = 0; c < k; c += 16) {
    const __mmask16 live = k - c >= 16 ? __mmask16(0xffff) : __mmask16((1u << (k - c)) - 1);
    __m512 y = _mm512_roundscale_ps(_mm512_mul_ps(_mm512_maskz_loadu_ps(live, x + c), vinv),
                                    _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    y = _mm512_max_ps(lo, _mm512_min_ps(hi, y));
    const __m128i b = _mm_xor_si128(_mm512_cvtsepi32_epi8(_mm512_cvtps_epi32(y)), flip);
    _mm_mask_storeu_epi8(q + c, live, b);
  }
  return amax;
}

// to_bf16 on 16 values (see bf16_row_avx2).
MODE_AVX512_ROWS void bf16_row_avx512(const float* x, int64_t k, uint16_t* out) {
  const __m512i abs_mask = _mm512_set1_epi32(0x7fffffff), exp_all = _mm512_set1_epi32(0x7f800000);
  const __m512i round = _mm512_set1_epi32(0x7fff), one = _mm512_set1_epi32(1),
                quiet = _mm512_set1_epi32(0x40);
  for (int64_t c = 0; c < k; c += 16) {
    const __mmask16 live = k - c >= 16 ? __mmask16(0xffff) : __mmask16((1u << (k - c)) - 1);
    const __m512i b = _mm512_maskz_loadu_epi32(live, x + c);
    const __mmask16 nan = _mm512_cmpgt_epi32_mask(_mm512_and_si512(b, abs_mask), exp_all);
    const __m512i hi16 = _mm512_srli_epi32(b, 16);
    const __m512i rounded = _mm512_srli_epi32(
        _mm512_add_epi32(b, _mm512_add_epi32(round, _mm512_and_si512(hi16, one))), 16);
    const __m512i h = _mm512_mask_mov_epi32(rounded, nan, _mm512_or_si512(hi16, quiet));
    _mm256_mask_storeu_epi16(out + c, live, _mm512_cvtepi32_epi16(h));
  }
}

}  // namespace mode
#endif  // MODE_X86
