// Symmetric int8 with one scale per row, the rule of the packed weights and of the W8A8
// activations alike: scale = max|row| / 127, q = round(v * 127 / max|row|) clamped to
// [-127, 127] (an all-zero row has scale 0 and q = 0).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace mode {

// The multiplier q = round(v * inv) uses for a row whose largest magnitude is amax.
inline float int8_inverse_scale(float amax) { return amax > 0.0f ? 127.0f / amax : 0.0f; }

inline int8_t quantize_int8(float v, float inv) {
  return static_cast<int8_t>(std::max(-127.0f, std::min(127.0f, std::nearbyint(v * inv))));
}

}  // namespace mode
