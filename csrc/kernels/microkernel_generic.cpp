// The scalar micro-kernels: any CPU, and the reference of every SIMD path.
#include <cmath>
#include <cstdint>

#include "kernels/bf16.h"
#include "kernels/microkernels.h"
#include "kernels/packed.h"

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

}  // namespace mode
