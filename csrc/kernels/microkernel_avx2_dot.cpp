// AVX2 dot-product micro-kernels for CPUs without AVX-512: the pairs layout (bf16 compute) with
// FMA, and the quads layout (int8 W8A8) with VPMADDUBSW or, where the CPU has it, AVX-VNNI.
//
// pairs_avx2: a pair's two bf16 weights are the low and high halves of one 32-bit lane, so a
// shift and a mask widen them to fp32; the products of two bf16 values are exact in fp32, so the
// FMAs (odd term first, then even: VDPBF16PS's order) give the scalar reference's bits.
// quads_avx2: VPMADDUBSW multiplies u8 by s8 and adds pairs into s16 with saturation. The u8
// operand is |q|; the weight gets q's sign by an XOR with q's sign mask m (0 or -1), which turns
// w into w for q >= 0 and ~w = -w - 1 for q < 0. So |q| (w ^ m) = q w - |q| [q < 0], and
//   sum_k q w = sum_k |q| (w ^ m) + sum_{k: q < 0} |q|,
// the last a constant of the row (PreparedRows::neg_sum) added once per output. Every pair sum
// is at most 2 * 127 * 128 = 32512 < 32767: exact, no saturation. VPMADDWD by ones then sums the
// pairs into the int32 lane of each column. The raw sum can pass 2^31 where the true one cannot
// (|~w| reaches 128 at K near kMaxInt8Cols), but VPADDD wraps modulo 2^32, so adding neg_sum
// gives the true sum exactly. Why XOR and not VPSIGNB (llama.cpp's AVX2 sign
// trick): on Zen 3 VPSIGNB, VPMADDUBSW and VPMADDWD share the two vector multiply pipes (2 a
// cycle each, and 2 a cycle for any mix of them), so the sign took a third of the multiply
// pipes' slots; VPXOR runs on all four pipes. m and |q| come prepared (prepare_rows,
// KernelSet::masked_q: each group of 4 masks then its 4 |q|, one stream per row).
// The 4-row tile is inline assembly: GCC 12 spills an accumulator and copies registers in the
// intrinsics form of this loop (16 ymm registers: 8 accumulators, 2 weight vectors, the ones,
// m, |q| and 2 products), and the assembly ran 1.2x its speed on the Zen 3 EPYC.
// quads_avxvnni: VPDPBUSD on ymm, the u8 = q + 128 form and the column sums that undo the
// offset, as the AVX512-VNNI kernel. Both give exact int32 sums, so every ISA gives the same bits.
// Own target attributes (no global -m flags); dispatched only when the CPU has AVX2 + FMA
// (and AVX-VNNI for the last), kernels/kernel_set.cpp.
#include "kernels/microkernels.h"

#ifdef MODE_X86
#include <immintrin.h>

#include <cstdlib>
#include <cstring>
#include <type_traits>

#include "kernels/formats.h"

#define MODE_AVX2 __attribute__((target("avx2,fma")))
#define MODE_AVXVNNI __attribute__((target("avx2,fma,avxvnni")))

namespace mode {
namespace {

// Weight bytes prefetched ahead by the first row tile over a panel (the later tiles read the
// panel from L1): 4 KB, the AVX-512 dot kernels' distance.
constexpr int64_t kPrefetchBytes = 4096;

inline int32_t load32(const void* p) {
  int32_t v;
  std::memcpy(&v, p, 4);
  return v;
}

// acc[r][0:16] (+)= s[r][0:16] * (xscale[r] * wscale[0:16]): quads_scale's rule, vectorised.
MODE_AVX2 inline void scale_store(__m256i s0, __m256i s1, float xscale, const float* wscale,
                                  float* acc, bool accumulate) {
  const __m256 xs = _mm256_set1_ps(xscale);
  __m256 v0 = _mm256_mul_ps(_mm256_cvtepi32_ps(s0), _mm256_mul_ps(xs, _mm256_loadu_ps(wscale)));
  __m256 v1 =
      _mm256_mul_ps(_mm256_cvtepi32_ps(s1), _mm256_mul_ps(xs, _mm256_loadu_ps(wscale + 8)));
  if (accumulate) {
    v0 = _mm256_add_ps(_mm256_loadu_ps(acc), v0);
    v1 = _mm256_add_ps(_mm256_loadu_ps(acc + 8), v1);
  }
  _mm256_storeu_ps(acc, v0);
  _mm256_storeu_ps(acc + 8, v1);
}

template <int MR>
MODE_AVX2 void pairs_tile(bool prefetch, const uint16_t* x, int64_t ldx, const uint16_t* w,
                          int64_t kp, float* acc, bool accumulate) {
  __m256 c0[MR], c1[MR];
#pragma GCC unroll 4
  for (int r = 0; r < MR; ++r) c0[r] = c1[r] = _mm256_setzero_ps();
  const __m256i hi_mask = _mm256_set1_epi32(static_cast<int32_t>(0xFFFF0000u));
  for (int64_t kk = 0; kk < kp / 2; ++kk) {
    const uint16_t* wk = w + kk * 2 * kPanel;            // [16][2] bf16: 64 bytes
    if (prefetch)
      _mm_prefetch(reinterpret_cast<const char*>(wk) + kPrefetchBytes, _MM_HINT_T0);
    const __m256i v0 = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(wk));
    const __m256i v1 = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(wk + kPanel));
    const __m256 e0 = _mm256_castsi256_ps(_mm256_slli_epi32(v0, 16));     // columns 0-7, even k
    const __m256 o0 = _mm256_castsi256_ps(_mm256_and_si256(v0, hi_mask)); // columns 0-7, odd k
    const __m256 e1 = _mm256_castsi256_ps(_mm256_slli_epi32(v1, 16));
    const __m256 o1 = _mm256_castsi256_ps(_mm256_and_si256(v1, hi_mask));
#pragma GCC unroll 4
    for (int r = 0; r < MR; ++r) {
      const __m256i a = _mm256_set1_epi32(load32(x + r * ldx + 2 * kk));
      const __m256 a0 = _mm256_castsi256_ps(_mm256_slli_epi32(a, 16));
      const __m256 a1 = _mm256_castsi256_ps(_mm256_and_si256(a, hi_mask));
      c0[r] = _mm256_fmadd_ps(a0, e0, _mm256_fmadd_ps(a1, o0, c0[r]));
      c1[r] = _mm256_fmadd_ps(a0, e1, _mm256_fmadd_ps(a1, o1, c1[r]));
    }
  }
#pragma GCC unroll 4
  for (int r = 0; r < MR; ++r) {
    if (accumulate) {
      c0[r] = _mm256_add_ps(_mm256_loadu_ps(acc + r * kPanel), c0[r]);
      c1[r] = _mm256_add_ps(_mm256_loadu_ps(acc + r * kPanel + 8), c1[r]);
    }
    _mm256_storeu_ps(acc + r * kPanel, c0[r]);
    _mm256_storeu_ps(acc + r * kPanel + 8, c1[r]);
  }
}

// One row of the quads tile: broadcast the row's 4 masks and 4 |q| (X: its pointer operand),
// sign the two weight vectors, multiply, widen and accumulate into ymm C0 / C1; the pointer then
// steps to the next group of 4.
#define MODE_QUADS_ROW(X, C0, C1)                                                    \
  "vpbroadcastd (%[" X "]), %%ymm11\n\t"                                             \
  "vpbroadcastd 4(%[" X "]), %%ymm12\n\t"                                            \
  "vpxor %%ymm11, %%ymm8, %%ymm13\n\t"                                               \
  "vpxor %%ymm11, %%ymm9, %%ymm14\n\t"                                               \
  "vpmaddubsw %%ymm13, %%ymm12, %%ymm13\n\t"                                         \
  "vpmaddubsw %%ymm14, %%ymm12, %%ymm14\n\t"                                         \
  "vpmaddwd %%ymm10, %%ymm13, %%ymm13\n\t"                                           \
  "vpmaddwd %%ymm10, %%ymm14, %%ymm14\n\t"                                           \
  "vpaddd %%ymm13, %%ymm" C0 ", %%ymm" C0 "\n\t"                                     \
  "vpaddd %%ymm14, %%ymm" C1 ", %%ymm" C1 "\n\t"                                     \
  "add $8, %[" X "]\n\t"

// The rows' sums over kp / 4 groups (n >= 1): ymm0-7 hold rows 0-3's two accumulators, ymm8-9
// the group's weights, ymm10 the ones; each group prefetches the line pf points at.
#define MODE_QUADS_LOOP(ROWS)                                                        \
  "vpxor %%ymm0, %%ymm0, %%ymm0\n\t vpxor %%ymm1, %%ymm1, %%ymm1\n\t"                \
  "vpxor %%ymm2, %%ymm2, %%ymm2\n\t vpxor %%ymm3, %%ymm3, %%ymm3\n\t"                \
  "vpxor %%ymm4, %%ymm4, %%ymm4\n\t vpxor %%ymm5, %%ymm5, %%ymm5\n\t"                \
  "vpxor %%ymm6, %%ymm6, %%ymm6\n\t vpxor %%ymm7, %%ymm7, %%ymm7\n\t"                \
  "vmovdqu (%[ones]), %%ymm10\n\t"                                                   \
  "1:\n\t"                                                                           \
  "prefetcht0 (%[pf])\n\t"                                                           \
  "vmovdqu (%[w]), %%ymm8\n\t"                                                       \
  "vmovdqu 32(%[w]), %%ymm9\n\t"                                                     \
  ROWS                                                                               \
  "add $64, %[w]\n\t"                                                                \
  "add $64, %[pf]\n\t"                                                               \
  "dec %[n]\n\t"                                                                     \
  "jnz 1b\n\t"                                                                       \
  "vmovdqu %%ymm0, (%[out])\n\t vmovdqu %%ymm1, 32(%[out])\n\t"                       \
  "vmovdqu %%ymm2, 64(%[out])\n\t vmovdqu %%ymm3, 96(%[out])\n\t"                     \
  "vmovdqu %%ymm4, 128(%[out])\n\t vmovdqu %%ymm5, 160(%[out])\n\t"                   \
  "vmovdqu %%ymm6, 192(%[out])\n\t vmovdqu %%ymm7, 224(%[out])\n\t"

alignas(32) constexpr int16_t kOnes16[16] = {1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1};

// MR (1-4) rows of xqm (masks and magnitudes, ldx bytes apart) against one quads panel.
template <int MR>
MODE_AVX2 void quads_tile(bool prefetch, const int8_t* xqm, int64_t ldx, const float* xscale,
                          const int32_t* neg_sum, const int8_t* w, int64_t kp,
                          const float* wscale, float* acc, bool accumulate) {
  alignas(32) int32_t sums[8][8];                  // [row][accumulator 0 / 1][8 columns]
  const int8_t* x0 = xqm;
  const int8_t* x1 = xqm + (MR > 1 ? ldx : 0);
  const int8_t* x2 = xqm + (MR > 2 ? 2 * ldx : 0);
  const int8_t* x3 = xqm + (MR > 3 ? 3 * ldx : 0);
  // Only the first row tile over a panel reads it from memory; the others prefetch the line they
  // load (from L1: next to free).
  const int8_t* pf = w + (prefetch ? kPrefetchBytes : 0);
  int64_t n = kp / 4;
  // One statement for every MR: the row pointers a smaller tile leaves out of ROWS stay
  // operands, pointing at row 0 and never read.
#define MODE_QUADS_ASM(ROWS)                                                                 \
  __asm__ volatile(MODE_QUADS_LOOP(ROWS)                                                     \
                   : [n] "+r"(n), [w] "+r"(w), [pf] "+r"(pf), [x0] "+r"(x0), [x1] "+r"(x1),  \
                     [x2] "+r"(x2), [x3] "+r"(x3)                                            \
                   : [ones] "r"(kOnes16), [out] "r"(&sums[0][0])                             \
                   : "memory", "cc", "xmm0", "xmm1", "xmm2", "xmm3", "xmm4", "xmm5", "xmm6", \
                     "xmm7", "xmm8", "xmm9", "xmm10", "xmm11", "xmm12", "xmm13", "xmm14")
  static_assert(MR >= 1 && MR <= 4, "quads_tile: 1 to 4 rows");
  if (n <= 0) {
    std::memset(sums, 0, sizeof(sums));
  } else if constexpr (MR == 4) {
    MODE_QUADS_ASM(MODE_QUADS_ROW("x0", "0", "1") MODE_QUADS_ROW("x1", "2", "3")
                   MODE_QUADS_ROW("x2", "4", "5") MODE_QUADS_ROW("x3", "6", "7"));
  } else if constexpr (MR == 3) {
    MODE_QUADS_ASM(MODE_QUADS_ROW("x0", "0", "1") MODE_QUADS_ROW("x1", "2", "3")
                   MODE_QUADS_ROW("x2", "4", "5"));
  } else if constexpr (MR == 2) {
    MODE_QUADS_ASM(MODE_QUADS_ROW("x0", "0", "1") MODE_QUADS_ROW("x1", "2", "3"));
  } else {
    MODE_QUADS_ASM(MODE_QUADS_ROW("x0", "0", "1"));
  }
#undef MODE_QUADS_ASM
#pragma GCC unroll 4
  for (int r = 0; r < MR; ++r) {
    const __m256i neg = _mm256_set1_epi32(neg_sum[r]);
    const __m256i s0 = _mm256_load_si256(reinterpret_cast<const __m256i*>(sums[2 * r]));
    const __m256i s1 = _mm256_load_si256(reinterpret_cast<const __m256i*>(sums[2 * r + 1]));
    scale_store(_mm256_add_epi32(s0, neg), _mm256_add_epi32(s1, neg), xscale[r], wscale,
                acc + r * kPanel, accumulate);
  }
}
#undef MODE_QUADS_LOOP
#undef MODE_QUADS_ROW

template <int MR>
MODE_AVXVNNI void quads_vnni_tile(bool prefetch, const uint8_t* x, int64_t ldx,
                                  const float* xscale, const int8_t* w, int64_t kp,
                                  const int32_t* col_sums, const float* wscale, float* acc,
                                  bool accumulate) {
  __m256i c0[MR], c1[MR];
#pragma GCC unroll 6
  for (int r = 0; r < MR; ++r) c0[r] = c1[r] = _mm256_setzero_si256();
  for (int64_t kq = 0; kq < kp / 4; ++kq) {
    const int8_t* wk = w + kq * 4 * kPanel;
    if (prefetch)
      _mm_prefetch(reinterpret_cast<const char*>(wk) + kPrefetchBytes, _MM_HINT_T0);
    const __m256i w0 = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(wk));
    const __m256i w1 = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(wk + 32));
#pragma GCC unroll 6
    for (int r = 0; r < MR; ++r) {
      const __m256i a = _mm256_set1_epi32(load32(x + r * ldx + 4 * kq));
      c0[r] = _mm256_dpbusd_avx_epi32(c0[r], a, w0);
      c1[r] = _mm256_dpbusd_avx_epi32(c1[r], a, w1);
    }
  }
  // sum (q + 128) w - 128 sum w = sum q w, exactly.
  const __m256i off0 = _mm256_slli_epi32(
      _mm256_loadu_si256(reinterpret_cast<const __m256i*>(col_sums)), 7);
  const __m256i off1 = _mm256_slli_epi32(
      _mm256_loadu_si256(reinterpret_cast<const __m256i*>(col_sums + 8)), 7);
#pragma GCC unroll 6
  for (int r = 0; r < MR; ++r)
    scale_store(_mm256_sub_epi32(c0[r], off0), _mm256_sub_epi32(c1[r], off1), xscale[r], wscale,
                acc + r * kPanel, accumulate);
}

// Rows in tiles of MaxRows (the accumulators that fit in 16 ymm registers beside the weights),
// then one tile of the rest; only the first tile prefetches.
template <int MaxRows, typename F>
void by_rows(int64_t m, F&& f) {
  int64_t r = 0;
  for (; r + MaxRows <= m; r += MaxRows) f(std::integral_constant<int, MaxRows>{}, r);
  switch (m - r) {
    case 5: if constexpr (MaxRows > 5) f(std::integral_constant<int, 5>{}, r); break;
    case 4: if constexpr (MaxRows > 4) f(std::integral_constant<int, 4>{}, r); break;
    case 3: f(std::integral_constant<int, 3>{}, r); break;
    case 2: f(std::integral_constant<int, 2>{}, r); break;
    case 1: f(std::integral_constant<int, 1>{}, r); break;
    default: break;
  }
}

}  // namespace

MODE_AVX2 void pairs_avx2(const uint16_t* x, int64_t m, int64_t ldx, const uint16_t* w,
                          int64_t kp, float* acc, bool accumulate) {
  by_rows<4>(m, [&](auto mr, int64_t r) {
    pairs_tile<decltype(mr)::value>(r == 0, x + r * ldx, ldx, w, kp, acc + r * kPanel,
                                    accumulate);
  });
}

MODE_AVX2 void quads_avx2(const int8_t* xqm, int64_t m, int64_t ldx, const float* xscale,
                          const int32_t* neg_sum, const int8_t* w, int64_t kp,
                          const float* wscale, float* acc, bool accumulate) {
  by_rows<4>(m, [&](auto mr, int64_t r) {
    quads_tile<decltype(mr)::value>(r == 0, xqm + r * ldx, ldx, xscale + r, neg_sum + r, w, kp,
                                    wscale, acc + r * kPanel, accumulate);
  });
}

MODE_AVXVNNI void quads_avxvnni(const uint8_t* x, int64_t m, int64_t ldx, const float* xscale,
                                const int8_t* w, int64_t kp, const int32_t* col_sums,
                                const float* wscale, float* acc, bool accumulate) {
  by_rows<6>(m, [&](auto mr, int64_t r) {
    quads_vnni_tile<decltype(mr)::value>(r == 0, x + r * ldx, ldx, xscale + r, w, kp, col_sums,
                                         wscale, acc + r * kPanel, accumulate);
  });
}

// peak_rate's loop of this kernel's mix (kernels/peak.h): 2 rows (the masks, |q|, the weights and
// 4 accumulators fit in registers; with 3 or 4 rows GCC spills and the loop measures the stack).
MODE_AVX2 double peak_quads_avx2(int64_t n) {
  const __m256i w0 = _mm256_set1_epi8(kPeakQuadsW0), w1 = _mm256_set1_epi8(kPeakQuadsW1);
  const __m256i ones = _mm256_set1_epi16(1);
  __m256i a[kPeakQuadsRows], u[kPeakQuadsRows], c[2 * kPeakQuadsRows];
  for (int r = 0; r < kPeakQuadsRows; ++r) {       // a: the sign mask of q, u: |q|
    a[r] = _mm256_set1_epi8(peak_quads_a(r) < 0 ? -1 : 0);
    u[r] = _mm256_set1_epi8(static_cast<int8_t>(std::abs(peak_quads_a(r))));
  }
  for (auto& v : c) v = _mm256_setzero_si256();
  for (int64_t i = 0; i < n; ++i) {
#pragma GCC unroll 2
    for (int r = 0; r < kPeakQuadsRows; ++r) {
      const __m256i p0 = _mm256_maddubs_epi16(u[r], _mm256_xor_si256(w0, a[r]));
      const __m256i p1 = _mm256_maddubs_epi16(u[r], _mm256_xor_si256(w1, a[r]));
      c[2 * r] = _mm256_add_epi32(c[2 * r], _mm256_madd_epi16(p0, ones));
      c[2 * r + 1] = _mm256_add_epi32(c[2 * r + 1], _mm256_madd_epi16(p1, ones));
    }
    // The activations become opaque each iteration, so no product is hoisted out of the loop.
    __asm__ volatile("" : "+x"(a[0]), "+x"(a[1]), "+x"(u[0]), "+x"(u[1]));
  }
  double sum = 0;
  for (const auto& v : c) {
    alignas(32) int32_t lanes[8];
    _mm256_store_si256(reinterpret_cast<__m256i*>(lanes), v);
    for (int32_t l : lanes) sum += l;
  }
  return sum;
}

}  // namespace mode
#endif  // MODE_X86
