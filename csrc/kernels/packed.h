// Weights packed once for few-token inference: panels of 16 output rows, stored k-major.
//
// A Linear weight W [N, K] (PyTorch layout, out x in) becomes ceil(N/16) panels, each [K][16]
// (zero-padded), in fp32, bf16 or int8. A micro-kernel then computes 16 outputs for up to 6 tokens
// per pass with all accumulators in registers, streaming each panel once from memory (re-reads
// for more tokens hit L2). bf16 and int8 weights are widened to fp32 in registers; accumulation
// is fp32. int8 is symmetric per output row: q = round(w / s), s = max|w_row| / 127, and the
// kernel multiplies each K-block's partial sums by s before accumulating (activations stay fp32).
#pragma once

#include <cstdint>
#include <cstdlib>
#include <memory>
#include <string>
#include <vector>

namespace mode {

enum class WeightType { kF32, kBF16, kI8 };
constexpr int64_t kPanel = 16;

WeightType parse_weight_type(const std::string& name);  // "float32" | "bfloat16" | "int8"
std::string weight_type_name(WeightType t);

class PackedMatrix {
 public:
  // src: W [n, k] row-major fp32. rows: for each packed row, the source row index or -1 for a zero
  // row (empty = identity order). The packed row count is rows.size() (or n) padded to 16.
  PackedMatrix(const float* src, int64_t n, int64_t k, WeightType type,
               const std::vector<int64_t>& rows = {});
  int64_t rows() const { return rows_; }
  int64_t cols() const { return cols_; }
  int64_t panels() const { return panels_; }
  WeightType type() const { return type_; }
  size_t nbytes() const { return bytes_; }
  const void* panel(int64_t p) const;
  // int8: the 16 row scales of panel p (nullptr for fp32 / bf16).
  const float* scales(int64_t p) const {
    return scales_.empty() ? nullptr : scales_.data() + p * kPanel;
  }

 private:
  int64_t rows_, cols_, panels_;
  WeightType type_;
  size_t bytes_;
  std::unique_ptr<uint8_t, void (*)(void*)> data_{nullptr, std::free};
  std::vector<float> scales_;
};

// acc[m][16] (+)= x[m, :k] . panel, for m rows of x with leading dimension ldx.
void panel_kernel(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w, int64_t panel,
                  float* acc, bool accumulate);

// y[m, n] = x[m, k] W^T (+ bias[n]); x and y row-major with leading dimensions ldx, ldy.
void packed_linear(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w,
                   const float* bias, float* y, int64_t ldy, int num_threads);

// The experts of one MoE layer, packed. Up-projection panels interleave 8 value rows with the 8
// gate rows of the same hidden units, so SiLU(gate) * value * router weight is applied in
// registers; the chosen experts' down-projections accumulate into one output.
class PackedExperts {
 public:
  PackedExperts(const float* w_in, const float* b_in, const float* w_out, int64_t n_experts,
                int64_t dim, int64_t hidden, WeightType type);
  int64_t n_experts() const { return static_cast<int64_t>(up_.size()); }
  int64_t dim() const { return dim_; }
  int64_t hidden() const { return hidden_; }
  WeightType type() const { return type_; }
  size_t nbytes() const;
  // out[m, dim] = sum_j weights[j] * expert_{ids[j]}(x[m, dim]).
  void forward(const float* x, int64_t m, const int64_t* ids, const float* weights, int64_t k,
               float* out, int num_threads) const;

 private:
  int64_t dim_, hidden_, hidden_padded_;
  WeightType type_;
  std::vector<PackedMatrix> up_, down_;
  std::vector<std::vector<float>> up_bias_;
};

}  // namespace mode
