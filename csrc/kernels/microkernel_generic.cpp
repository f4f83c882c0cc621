// The scalar micro-kernels: any CPU, and the reference of every SIMD path.
#include <algorithm>
#include <cmath>
#include <cstdint>

#include "kernels/bf16.h"
#include "kernels/int8.h"
#include "kernels/microkernels.h"
#include "kernels/formats.h"

namespace mode {
namespace {

inline float widen(float w) { return w; }
inline float widen(uint16_t w) { return from_bf16(w); }
inline float widen(int8_t w) { return static_cast<float>(w); }

template <typename W>
void panel_generic_t(const float* x, int64_t m, int64_t ldx, const W* w, int64_t K, float* acc,
                   bool accumulate, const float* scale) {
  for (int64_t r = 0; r < m; ++r) {
    float c[kPanel] = {};
    const float* xr = x + r * ldx;
    for (int64_t k = 0; k < K; ++k) {
      const float a = xr[k];
      const W* wk = w + k * kPanel;
      for (int j = 0; j < kPanel; ++j) c[j] += a * widen(wk[j]);
    }
    for (int j = 0; j < kPanel; ++j) {
      const float v = scale ? c[j] * scale[j] : c[j];
      acc[r * kPanel + j] = accumulate ? acc[r * kPanel + j] + v : v;
    }
  }
}

// acc rows hold [8 value | 8 gate]; dst[r, 0:8] = weight * (value + bv) * silu(gate + bg).
}  // namespace

void swiglu_epilogue_generic(const float* acc, int64_t m, const float* bias, float weight,
                             float* dst, int64_t ld) {
  for (int64_t r = 0; r < m; ++r)
    for (int j = 0; j < 8; ++j) {
      const float v = acc[r * kPanel + j] + bias[j];
      const float g = acc[r * kPanel + 8 + j] + bias[8 + j];
      dst[r * ld + j] = weight * v * g / (1.0f + std::exp(-g));
    }
}

void panel_generic(const float* x, int64_t m, int64_t ldx, const float* w, int64_t K, float* acc,
                   bool accumulate, const float* scale) {
  panel_generic_t(x, m, ldx, w, K, acc, accumulate, scale);
}
void panel_generic(const float* x, int64_t m, int64_t ldx, const uint16_t* w, int64_t K,
                   float* acc, bool accumulate, const float* scale) {
  panel_generic_t(x, m, ldx, w, K, acc, accumulate, scale);
}
void panel_generic(const float* x, int64_t m, int64_t ldx, const int8_t* w, int64_t K, float* acc,
                   bool accumulate, const float* scale) {
  panel_generic_t(x, m, ldx, w, K, acc, accumulate, scale);
}

// GCC 12 at -O3 mis-vectorises this loop's stride-2 reads (seen: wrong sums on a 1 x 16 x 32
// case, right at -O2), so it is compiled without the tree vectoriser; it is the reference, not
// a fast path.
__attribute__((optimize("no-tree-vectorize")))
void pairs_generic(const uint16_t* x, int64_t m, int64_t ldx, const uint16_t* w, int64_t kp,
                   float* acc, bool accumulate) {
  for (int64_t r = 0; r < m; ++r) {
    float c[kPanel] = {};
    const uint16_t* xr = x + r * ldx;
    for (int64_t kk = 0; kk < kp / 2; ++kk) {
      const float a0 = from_bf16(xr[2 * kk]), a1 = from_bf16(xr[2 * kk + 1]);
      const uint16_t* wk = w + kk * 2 * kPanel;
      for (int j = 0; j < kPanel; ++j) {
        const float w0 = from_bf16(wk[2 * j]), w1 = from_bf16(wk[2 * j + 1]);
        c[j] = (c[j] + a1 * w1) + a0 * w0;          // VDPBF16PS order: odd, then even
      }
    }
    for (int j = 0; j < kPanel; ++j)
      acc[r * kPanel + j] = accumulate ? acc[r * kPanel + j] + c[j] : c[j];
  }
}

void quads_int32_generic(const int8_t* x, int64_t m, int64_t ldx, const int8_t* w, int64_t kp,
                         int32_t* out) {
  for (int64_t r = 0; r < m; ++r) {
    int32_t c[kPanel] = {};
    const int8_t* xr = x + r * ldx;
    for (int64_t kq = 0; kq < kp / 4; ++kq) {
      const int8_t* wk = w + kq * 4 * kPanel;
      for (int j = 0; j < kPanel; ++j)
        for (int t = 0; t < 4; ++t) c[j] += int32_t(xr[4 * kq + t]) * int32_t(wk[4 * j + t]);
    }
    for (int j = 0; j < kPanel; ++j) out[r * kPanel + j] = c[j];
  }
}

void quads_scale(const int32_t* s, int64_t m, const float* xscale, const float* wscale,
                 float* acc, bool accumulate) {
  for (int64_t r = 0; r < m; ++r)
    for (int j = 0; j < kPanel; ++j) {
      const float v = static_cast<float>(s[r * kPanel + j]) * (xscale[r] * wscale[j]);
      acc[r * kPanel + j] = accumulate ? acc[r * kPanel + j] + v : v;
    }
}

void quads_generic(const int8_t* x, int64_t m, int64_t ldx, const float* xscale, const int8_t* w,
                   int64_t kp, const float* wscale, float* acc, bool accumulate) {
  int32_t s[32 * kPanel];
  for (int64_t r0 = 0; r0 < m; r0 += 32) {
    const int64_t mc = std::min<int64_t>(32, m - r0);
    quads_int32_generic(x + r0 * ldx, mc, ldx, w, kp, s);
    quads_scale(s, mc, xscale + r0, wscale, acc + r0 * kPanel, accumulate);
  }
}

float quantize_row_generic(const float* x, int64_t k, bool unsigned_q, int8_t* q, bool* finite) {
  float amax = 0.0f;
  bool ok = true;
  for (int64_t c = 0; c < k; ++c) {
    ok = ok && std::isfinite(x[c]);
    amax = std::max(amax, std::fabs(x[c]));
  }
  *finite = ok;
  const float inv = int8_inverse_scale(amax);
  for (int64_t c = 0; c < k; ++c) {
    const int8_t v = quantize_int8(x[c], inv);
    q[c] = unsigned_q ? static_cast<int8_t>(v ^ 0x80) : v;
  }
  return amax;
}

void bf16_row_generic(const float* x, int64_t k, uint16_t* out) {
  for (int64_t c = 0; c < k; ++c) out[c] = to_bf16(x[c]);
}

}  // namespace mode
