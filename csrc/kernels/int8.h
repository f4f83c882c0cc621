// Symmetric int8 with one scale per row, the rule of the packed weights and of the W8A8
// activations alike: scale = max|row| / 127, q = round(v * 127 / max|row|) clamped to
// [-127, 127]. A row whose largest magnitude is below kInt8MinAmax = 2^-119 (about 1.5e-36;
// all-zero rows included) has scale 0 and q = 0: below it 127 / max|row| would overflow to inf
// (and 0 * inf to NaN), so such a row counts as zero, an absolute error under 1.5e-36 per value.
//
// The int32 sums of int8 x int8 products are exact while 127 * 127 * K < 2^31, K <= 133144;
// kMaxInt8Cols is the largest multiple of 64 (the quads padding) under it.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace mode {

constexpr float kInt8MinAmax = 0x1p-119f;
constexpr int64_t kMaxInt8Cols = 133120;

// The multiplier q = round(v * inv) uses for a row whose largest magnitude is amax.
inline float int8_inverse_scale(float amax) {
  return amax >= kInt8MinAmax ? 127.0f / amax : 0.0f;
}
// The row's scale (x ~= q * scale).
inline float int8_scale(float amax) { return amax >= kInt8MinAmax ? amax / 127.0f : 0.0f; }

inline int8_t quantize_int8(float v, float inv) {
  return static_cast<int8_t>(std::max(-127.0f, std::min(127.0f, std::nearbyint(v * inv))));
}

}  // namespace mode
