// Weight formats, compute precisions and the panel layout each pair of them packs into.
//
// A Linear weight W [N, K] (PyTorch layout, out x in) is packed into panels of 16 output rows,
// stored k-major, in one of three layouts fixed by the weight format and the compute precision:
//   rows   [K][16]        fp32, bf16 or int8 weights widened to fp32 in registers; activations and
//                         accumulation fp32 (compute "float32", every weight format);
//   pairs  [Kp/2][16][2]  bf16 weights with K interleaved in pairs, Kp = K rounded up to 32: one
//                         zmm row for VDPBF16PS, one AMX B-tile row for TDPBF16PS; activations
//                         rounded to bf16 (compute "bfloat16", weights "bfloat16");
//   quads  [Kp/4][16][4]  int8 weights with K in groups of four, Kp = K rounded up to 64: the
//                         VNNI (VPDPBUSD) and AMX-INT8 (TDPBSSD) format, with the per-column sums
//                         the u8 x s8 product needs; activations quantised per row to int8, exact
//                         int32 accumulation (compute "int8": W8A8).
#pragma once

#include <cstdint>
#include <string>

namespace mode {

enum class WeightType { kF32, kBF16, kI8 };
enum class Compute { kF32, kBF16, kI8 };
enum class Layout { kRows, kPairs, kQuads };
constexpr int64_t kPanel = 16;

WeightType parse_weight_type(const std::string& name);  // "float32" | "bfloat16" | "int8"
std::string weight_type_name(WeightType t);
Compute parse_compute(const std::string& name);         // "float32" | "bfloat16" | "int8"
std::string compute_name(Compute c);
// The layout of (weights, compute); throws for a pair that has none (e.g. int8 weights with
// bfloat16 compute).
Layout layout_of(WeightType type, Compute compute);
int64_t padded_cols(Layout layout, int64_t k);            // K, K up to 32, K up to 64

}  // namespace mode
