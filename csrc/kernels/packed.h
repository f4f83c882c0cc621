// Weights packed once for few-token inference (kernels/formats.h: panels of 16 output rows, one
// of three layouts), the activations prepared for them, and the threaded drivers over the
// micro-kernels: packed_linear and the experts of one MoE layer.
//
// A packed weight keeps the kernel set chosen when it was packed (kernels/kernel_set.h), so it
// always runs with the kernels that packed it. int8 is symmetric per output row: q = round(w / s),
// s = max|w_row| / 127 (kernels/int8.h). Panels are 64-byte aligned.
#pragma once

#include <cstdint>
#include <cstdlib>
#include <memory>
#include <string>
#include <vector>

#include "kernels/formats.h"
#include "kernels/kernel_set.h"

namespace mode {

// Activations in the form a pairs / quads panel multiplies: bf16 rows [m][Kp] (pairs), or int8
// rows [m][Kp] with one scale per row (quads: x ~= q * scale, q = round(x / scale) in
// [-127, 127], scale = max|row| / 127); u8 = q + 128 when the VNNI kernels run (VPDPBUSD is
// u8 x s8). Zero-padded to Kp.
struct PreparedRows {
  Layout layout = Layout::kRows;
  int64_t m = 0, kp = 0;
  bool unsigned_q = false;
  std::vector<uint16_t> bf16;           // pairs: [m][kp]
  bool masked_q = false;
  std::vector<int8_t> q;                // quads: [m][kp] (u8 bits when unsigned_q)
  // quads with masked_q: [m][kp/4][8], each 4 sign masks (q < 0 ? -1 : 0) then their 4 |q|, and
  // [m] the sum of |q| over the row's negative q (microkernel_avx2_dot.cpp says why).
  std::vector<int8_t> qm;
  std::vector<int32_t> neg_sum;
  std::vector<float> scale;             // quads: [m]
  std::vector<char> finite;             // quads: whether row r was finite (prepare_rows' check)
};
// Fill `out` from x [m, k] (leading dimension ldx) in the form the dot kernel of `kernels`
// multiplies, with its row kernels (kernels/microkernels.h: the same bits on every ISA). Call it
// outside a parallel region: it starts its own over the rows once there is enough work, with
// num_threads threads (<= 0: OpenMP's default), never more than the call asked for.
void prepare_rows(const float* x, int64_t m, int64_t ldx, int64_t k, const KernelSet& kernels,
                  PreparedRows& out, int num_threads);

class PackedMatrix {
 public:
  // src: W [n, k] row-major fp32. rows: for each packed row, the source row index or -1 for a zero
  // row (empty = identity order). The packed row count is rows.size() (or n) padded to 16. The
  // kernel set is the one choose_kernels gives now.
  PackedMatrix(const float* src, int64_t n, int64_t k, WeightType type,
               const std::vector<int64_t>& rows = {}, Compute compute = Compute::kF32);
  int64_t rows() const { return rows_; }
  int64_t cols() const { return cols_; }
  int64_t cols_padded() const { return kp_; }
  int64_t panels() const { return panels_; }
  WeightType type() const { return type_; }
  Layout layout() const { return layout_; }
  const KernelSet& kernels() const { return kernels_; }
  size_t nbytes() const { return bytes_; }
  const void* panel(int64_t p) const;
  // int8: the 16 row scales of panel p (nullptr for fp32 / bf16).
  const float* scales(int64_t p) const {
    return scales_.empty() ? nullptr : scales_.data() + p * kPanel;
  }
  // quads: the 16 column sums sum_k q[n][k] of panel p (the u8 x s8 correction).
  const int32_t* col_sums(int64_t p) const {
    return col_sums_.empty() ? nullptr : col_sums_.data() + p * kPanel;
  }

 private:
  int64_t rows_, cols_, kp_, panels_;
  WeightType type_;
  Layout layout_;
  KernelSet kernels_;
  size_t bytes_;
  std::unique_ptr<uint8_t, void (*)(void*)> data_{nullptr, std::free};
  std::vector<float> scales_;
  std::vector<int32_t> col_sums_;
};

// y[m, n] = x[m, k] W^T (+ bias[n]); x and y row-major with leading dimensions ldx, ldy.
void packed_linear(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w,
                   const float* bias, float* y, int64_t ldy, int num_threads);

// The experts of one MoE layer, packed. Up-projection panels interleave 8 value rows with the 8
// gate rows of the same hidden units, so SiLU(gate) * value * router weight is applied in
// registers; the chosen experts' down-projections accumulate into one output.
class PackedExperts {
 public:
  PackedExperts(const float* w_in, const float* b_in, const float* w_out, int64_t n_experts,
                int64_t dim, int64_t hidden, WeightType type, Compute compute = Compute::kF32);
  int64_t n_experts() const { return static_cast<int64_t>(up_.size()); }
  int64_t dim() const { return dim_; }
  int64_t hidden() const { return hidden_; }
  WeightType type() const { return type_; }
  Compute compute() const { return compute_; }
  const KernelSet& kernels() const { return up_[0].kernels(); }
  size_t nbytes() const;
  // out[m, dim] = sum_j weights[j] * expert_{ids[j]}(x[m, dim]).
  void forward(const float* x, int64_t m, const int64_t* ids, const float* weights, int64_t k,
               float* out, int num_threads) const;

 private:
  int64_t dim_, hidden_, hidden_padded_;
  WeightType type_;
  Compute compute_;
  std::vector<PackedMatrix> up_, down_;
  std::vector<std::vector<float>> up_bias_;
};

}  // namespace mode
