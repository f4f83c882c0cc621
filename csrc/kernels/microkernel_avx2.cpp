// AVX2 + FMA micro-kernels: 6 tokens x 16 outputs per pass, 12 accumulators in registers.
// Every function carries its own target attribute (no global -m flags), so this file is safe to
// link into a build that runs on any x86-64 CPU; it runs only in the kernel sets (kernel_set.cpp) of the avx2 level and above.
#include "kernels/microkernels.h"

#ifdef MODE_X86
#include <immintrin.h>

#include <algorithm>

#include "kernels/formats.h"

namespace mode {
namespace {

__attribute__((target("avx2,fma"))) inline __m256 load8(const float* p) {
  return _mm256_loadu_ps(p);
}
__attribute__((target("avx2,fma"))) inline __m256 load8(const uint16_t* p) {
  const __m128i h = _mm_loadu_si128(reinterpret_cast<const __m128i*>(p));
  return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(h), 16));
}
__attribute__((target("avx2,fma"))) inline __m256 load8(const int8_t* p) {
  const __m128i q = _mm_loadl_epi64(reinterpret_cast<const __m128i*>(p));
  return _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(q));
}

// Rows of the panel prefetched ahead by the first tile. Measured on the small preset's 10-step
// chunk (weights of all steps 29 MB against an 8 MB L3): 41.3 ms without, 39.0-39.8 at 16-256
// rows, best at 32-64; 0 (a prefetch of the row being read) costs its issue slots and gains nothing.
constexpr int64_t kPrefetch = 64;

template <int MR, bool Prefetch, typename W>
__attribute__((target("avx2,fma"))) void tile_avx2_body(const float* x, int64_t ldx, const W* w,
                                                        int64_t K, float* acc, bool accumulate,
                                                        const float* scale) {
  // Accumulators start at zero and the previous partial sums are added at the end, so GCC keeps
  // all 2*MR of them in registers (a conditional initial load made it spill them every k).
  __m256 c0[MR], c1[MR];
#pragma GCC unroll 8
  for (int r = 0; r < MR; ++r) c0[r] = c1[r] = _mm256_setzero_ps();
  for (int64_t k = 0; k < K; ++k) {
    const __m256 w0 = load8(w + k * kPanel), w1 = load8(w + k * kPanel + 8);
    // The first tile over a panel reads it from memory: ask for the bytes kPrefetch rows ahead
    // (into the next panel at the end: panels are contiguous, and a prefetch cannot fault).
    if (Prefetch) _mm_prefetch(reinterpret_cast<const char*>(w + (k + kPrefetch) * kPanel),
                               _MM_HINT_T0);
#pragma GCC unroll 8
    for (int r = 0; r < MR; ++r) {
      const __m256 a = _mm256_broadcast_ss(x + r * ldx + k);
      c0[r] = _mm256_fmadd_ps(a, w0, c0[r]);
      c1[r] = _mm256_fmadd_ps(a, w1, c1[r]);
    }
  }
  if (scale) {                                  // int8: per-row scales of this partial sum
    const __m256 s0 = _mm256_loadu_ps(scale), s1 = _mm256_loadu_ps(scale + 8);
#pragma GCC unroll 8
    for (int r = 0; r < MR; ++r) {
      c0[r] = _mm256_mul_ps(c0[r], s0);
      c1[r] = _mm256_mul_ps(c1[r], s1);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < MR; ++r) {
    if (accumulate) {
      c0[r] = _mm256_add_ps(c0[r], _mm256_loadu_ps(acc + r * kPanel));
      c1[r] = _mm256_add_ps(c1[r], _mm256_loadu_ps(acc + r * kPanel + 8));
    }
    _mm256_storeu_ps(acc + r * kPanel, c0[r]);
    _mm256_storeu_ps(acc + r * kPanel + 8, c1[r]);
  }
}

template <int MR, typename W>
__attribute__((target("avx2,fma"))) void tile_avx2(bool prefetch, const float* x, int64_t ldx,
                                                   const W* w, int64_t K, float* acc,
                                                   bool accumulate, const float* scale) {
  if (prefetch) return tile_avx2_body<MR, true>(x, ldx, w, K, acc, accumulate, scale);
  tile_avx2_body<MR, false>(x, ldx, w, K, acc, accumulate, scale);
}

// K is cut into blocks whose slice of the panel (16 x 256 fp32 = 16 KB) stays in L1 while every
// 6-token tile passes over it; only the first tile pays for the read from memory.
constexpr int64_t kBlockK = 256;

template <typename W>
__attribute__((target("avx2,fma"))) void panel_avx2_t(const float* x, int64_t m, int64_t ldx,
                                                      const W* w, int64_t K, float* acc,
                                                    bool accumulate, const float* sc) {
  for (int64_t k0 = 0; k0 < K; k0 += kBlockK) {
    const int64_t kc = std::min(kBlockK, K - k0);
    const bool acc_in = accumulate || k0 > 0;
    const float* xk = x + k0;
    const W* wk = w + k0 * kPanel;
    int64_t r = 0;
    for (; r + 6 <= m; r += 6)
      tile_avx2<6>(r == 0, xk + r * ldx, ldx, wk, kc, acc + r * kPanel, acc_in, sc);
    float* a = acc + r * kPanel;
    const float* xr = xk + r * ldx;
    const bool first = r == 0;
    switch (m - r) {
      case 5: tile_avx2<5>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      case 4: tile_avx2<4>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      case 3: tile_avx2<3>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      case 2: tile_avx2<2>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      case 1: tile_avx2<1>(first, xr, ldx, wk, kc, a, acc_in, sc); break;
      default: break;
    }
  }
}

// Cephes-style expf (relative error ~1e-7 on the clamped range).
__attribute__((target("avx2,fma"))) inline __m256 exp256(__m256 x) {
  x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-88.3762626647949f)),
                    _mm256_set1_ps(88.3762626647949f));
  __m256 fx = _mm256_floor_ps(
      _mm256_fmadd_ps(x, _mm256_set1_ps(1.44269504088896341f), _mm256_set1_ps(0.5f)));
  x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(0.693359375f), x);
  x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(-2.12194440e-4f), x);
  __m256 y = _mm256_set1_ps(1.9875691500e-4f);
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.3981999507e-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(8.3334519073e-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(4.1665795894e-2f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.6666665459e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(5.0000001201e-1f));
  y = _mm256_fmadd_ps(y, _mm256_mul_ps(x, x), x);
  y = _mm256_add_ps(y, _mm256_set1_ps(1.0f));
  __m256i e = _mm256_add_epi32(_mm256_cvttps_epi32(fx), _mm256_set1_epi32(127));
  return _mm256_mul_ps(y, _mm256_castsi256_ps(_mm256_slli_epi32(e, 23)));
}

}  // namespace

__attribute__((target("avx2,fma"))) void swiglu_epilogue_avx2(const float* acc, int64_t m,
                                                              const float* bias, float weight,
                                                              float* dst, int64_t ld) {
  const __m256 bv = _mm256_loadu_ps(bias), bg = _mm256_loadu_ps(bias + 8);
  const __m256 w = _mm256_set1_ps(weight), one = _mm256_set1_ps(1.0f);
  for (int64_t r = 0; r < m; ++r) {
    const __m256 v = _mm256_add_ps(_mm256_loadu_ps(acc + r * kPanel), bv);
    const __m256 g = _mm256_add_ps(_mm256_loadu_ps(acc + r * kPanel + 8), bg);
    const __m256 den = _mm256_add_ps(one, exp256(_mm256_sub_ps(_mm256_setzero_ps(), g)));
    _mm256_storeu_ps(dst + r * ld, _mm256_div_ps(_mm256_mul_ps(_mm256_mul_ps(w, v), g), den));
  }
}

void panel_avx2(const float* x, int64_t m, int64_t ldx, const float* w, int64_t K, float* acc,
                bool accumulate, const float* scale) {
  panel_avx2_t(x, m, ldx, w, K, acc, accumulate, scale);
}
void panel_avx2(const float* x, int64_t m, int64_t ldx, const uint16_t* w, int64_t K, float* acc,
                bool accumulate, const float* scale) {
  panel_avx2_t(x, m, ldx, w, K, acc, accumulate, scale);
}
void panel_avx2(const float* x, int64_t m, int64_t ldx, const int8_t* w, int64_t K, float* acc,
                bool accumulate, const float* scale) {
  panel_avx2_t(x, m, ldx, w, K, acc, accumulate, scale);
}

// peak_rate's loop of the fp32 kernel's FMA (kernels/peak.h): 12 chains cover the 4-cycle
// latency at 2 per cycle with room.
__attribute__((target("avx2,fma"))) double peak_rows_fma_avx2(int64_t n) {
  __m256 a = _mm256_set1_ps(1.0f);
  const __m256 w = _mm256_set1_ps(0.5f);
  __m256 c[kPeakFmaChains];
  for (auto& v : c) v = _mm256_setzero_ps();
  for (int64_t i = 0; i < n; ++i) {
#pragma GCC unroll 12
    for (auto& v : c) v = _mm256_fmadd_ps(a, w, v);
    __asm__ volatile("" : "+x"(a));
  }
  double sum = 0;
  for (const auto& v : c) {
    alignas(32) float lanes[8];
    _mm256_store_ps(lanes, v);
    for (float l : lanes) sum += l;
  }
  return sum;
}

}  // namespace mode
#endif  // MODE_X86
