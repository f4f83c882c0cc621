// Packing a weight (PackedMatrix): the format names, bf16 rounding and int8 quantisation of the
// weights, the panel layouts, and the kernel set the weight keeps.
#include <algorithm>
#include <cmath>
#include <cstring>

#include "kernels/bf16.h"
#include "kernels/check.h"
#include "kernels/int8.h"
#include "kernels/packed.h"

namespace mode {
namespace {

size_t element_size(WeightType t) {
  return t == WeightType::kF32 ? 4 : t == WeightType::kBF16 ? 2 : 1;
}

}  // namespace

WeightType parse_weight_type(const std::string& name) {
  if (name == "float32") return WeightType::kF32;
  if (name == "bfloat16") return WeightType::kBF16;
  if (name == "int8") return WeightType::kI8;
  throw std::invalid_argument("weight format must be 'float32', 'bfloat16' or 'int8', got '" +
                              name + "'");
}

std::string weight_type_name(WeightType t) {
  return t == WeightType::kF32 ? "float32" : t == WeightType::kBF16 ? "bfloat16" : "int8";
}

Compute parse_compute(const std::string& name) {
  if (name == "float32") return Compute::kF32;
  if (name == "bfloat16") return Compute::kBF16;
  if (name == "int8") return Compute::kI8;
  throw std::invalid_argument("compute precision must be 'float32', 'bfloat16' or 'int8', got '" +
                              name + "'");
}

std::string compute_name(Compute c) {
  return c == Compute::kF32 ? "float32" : c == Compute::kBF16 ? "bfloat16" : "int8";
}

Layout layout_of(WeightType type, Compute compute) {
  if (compute == Compute::kF32) return Layout::kRows;
  if (compute == Compute::kBF16 && type == WeightType::kBF16) return Layout::kPairs;
  if (compute == Compute::kI8 && type == WeightType::kI8) return Layout::kQuads;
  throw std::invalid_argument("compute='" + compute_name(compute) + "' needs weights='" +
                              compute_name(compute) + "', got weights='" +
                              weight_type_name(type) + "'");
}

int64_t padded_cols(Layout layout, int64_t k) {
  const int64_t q = layout == Layout::kPairs ? 32 : layout == Layout::kQuads ? 64 : 1;
  return (k + q - 1) / q * q;
}

PackedMatrix::PackedMatrix(const float* src, int64_t n, int64_t k, WeightType type,
                           const std::vector<int64_t>& rows, Compute compute)
    : rows_(rows.empty() ? n : static_cast<int64_t>(rows.size())), cols_(k), type_(type),
      layout_(layout_of(type, compute)), kernels_(choose_kernels(type, layout_)) {
  require(n > 0 && k > 0 && rows_ > 0, "PackedMatrix: sizes must be positive");
  kp_ = padded_cols(layout_, k);
  require(layout_ != Layout::kQuads || kp_ <= kMaxInt8Cols, [&] {
    return "int8 compute: " + std::to_string(k) + " input columns exceed " +
           std::to_string(kMaxInt8Cols) + ", the most for which the int32 sums are exact";
  });
  panels_ = (rows_ + kPanel - 1) / kPanel;
  const size_t elem = element_size(type);
  bytes_ = static_cast<size_t>(panels_) * kp_ * kPanel * elem;
  const size_t alloc = (bytes_ + 63) / 64 * 64;
  data_.reset(static_cast<uint8_t*>(std::aligned_alloc(64, alloc)));
  require(data_ != nullptr, "PackedMatrix: out of memory");
  if (type == WeightType::kI8) {
    scales_.assign(static_cast<size_t>(panels_) * kPanel, 0.0f);
    bytes_ += scales_.size() * sizeof(float);
  }
  if (layout_ == Layout::kQuads) {
    col_sums_.assign(static_cast<size_t>(panels_) * kPanel, 0);
    bytes_ += col_sums_.size() * sizeof(int32_t);
  }
  std::memset(data_.get(), 0, alloc);                 // the K padding of pairs and quads
  // rows: [K][16]; pairs: [K/2][16][2]; quads: [K/4][16][4] (per panel of kp columns).
  const int64_t g = layout_ == Layout::kPairs ? 2 : layout_ == Layout::kQuads ? 4 : 1;
  for (int64_t p = 0; p < panels_; ++p) {
    for (int64_t j = 0; j < kPanel; ++j) {
      const int64_t r = p * kPanel + j;
      int64_t s = r < rows_ ? (rows.empty() ? r : rows[r]) : -1;
      require(s < n, "PackedMatrix: source row out of range");
      float inv = 0.0f;
      if (type == WeightType::kI8 && s >= 0) {
        float amax = 0.0f;
        for (int64_t c = 0; c < k; ++c) {
          // std::max drops a NaN, so every value is checked, not the maximum.
          require(std::isfinite(src[s * k + c]), [&] {
            return "PackedMatrix: int8 weights must be finite (row " + std::to_string(s) +
                   ", column " + std::to_string(c) + ")";
          });
          amax = std::max(amax, std::fabs(src[s * k + c]));
        }
        scales_[r] = int8_scale(amax);
        inv = int8_inverse_scale(amax);
      }
      for (int64_t c = 0; c < k; ++c) {
        const float v = s >= 0 ? src[s * k + c] : 0.0f;
        const size_t at = static_cast<size_t>(p) * kp_ * kPanel +
                          static_cast<size_t>(c / g) * g * kPanel + j * g + c % g;
        if (type == WeightType::kF32) {
          reinterpret_cast<float*>(data_.get())[at] = v;
        } else if (type == WeightType::kBF16) {
          reinterpret_cast<uint16_t*>(data_.get())[at] = to_bf16(v);
        } else {
          const int8_t qi = quantize_int8(v, inv);
          reinterpret_cast<int8_t*>(data_.get())[at] = qi;
          if (layout_ == Layout::kQuads) col_sums_[r] += qi;
        }
      }
    }
  }
}

const void* PackedMatrix::panel(int64_t p) const {
  return data_.get() + static_cast<size_t>(p) * kp_ * kPanel * element_size(type_);
}

}  // namespace mode
