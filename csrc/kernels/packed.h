// Weights packed once for few-token inference: panels of 16 output rows, stored k-major.
//
// A Linear weight W [N, K] (PyTorch layout, out x in) becomes ceil(N/16) panels (zero-padded
// rows). Each panel has one of three layouts, fixed by the weight format and the compute
// precision, so the layout is a property of the packed object and the ISA is read per call:
//   rows   [K][16]        fp32, bf16 or int8 weights widened to fp32 in registers; activations and
//                         accumulation fp32 (compute "float32", every weight format);
//   pairs  [Kp/2][16][2]  bf16 weights with K interleaved in pairs, Kp = K rounded up to 32: one
//                         zmm row for VDPBF16PS, one AMX B-tile row for TDPBF16PS; activations
//                         rounded to bf16 (compute "bfloat16", weights "bfloat16");
//   quads  [Kp/4][16][4]  int8 weights with K in groups of four, Kp = K rounded up to 64: the
//                         VNNI (VPDPBUSD) and AMX-INT8 (TDPBSSD) format, with the per-column sums
//                         the u8 x s8 product needs; activations quantised per row to int8, exact
//                         int32 accumulation (compute "int8": W8A8).
// int8 is symmetric per output row: q = round(w / s), s = max|w_row| / 127. Panels are 64-byte
// aligned.
#pragma once

#include <cstdint>
#include <cstdlib>
#include <memory>
#include <string>
#include <vector>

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

// Activations in the form a pairs / quads panel multiplies: bf16 rows [m][Kp] (pairs), or int8
// rows [m][Kp] with one scale per row (quads: x ~= q * scale, q = round(x / scale) in
// [-127, 127], scale = max|row| / 127); u8 = q + 128 when the VNNI kernel runs (VPDPBUSD is
// u8 x s8). Zero-padded to Kp.
struct PreparedRows {
  Layout layout = Layout::kRows;
  int64_t m = 0, kp = 0;
  bool unsigned_q = false;
  int kernel = 0;                       // the dot kernel these rows were prepared for (packed.cpp)
  std::vector<uint16_t> bf16;           // pairs: [m][kp]
  std::vector<int8_t> q;                // quads: [m][kp] (u8 bits when unsigned_q)
  std::vector<float> scale;             // quads: [m]
  std::vector<char> finite;             // quads: whether row r was finite (prepare_rows' check)
};
// Fill `out` from x [m, k] (leading dimension ldx) for a matrix of this layout, with the row
// kernels of the active level, for the dot kernel active now (recorded in out.kernel). Call it
// outside a parallel region: it starts its own over the rows once there is enough work, with
// num_threads threads (<= 0: OpenMP's default), never more than the call asked for.
void prepare_rows(const float* x, int64_t m, int64_t ldx, int64_t k, Layout layout,
                  PreparedRows& out, int num_threads);

class PackedMatrix {
 public:
  // src: W [n, k] row-major fp32. rows: for each packed row, the source row index or -1 for a zero
  // row (empty = identity order). The packed row count is rows.size() (or n) padded to 16.
  PackedMatrix(const float* src, int64_t n, int64_t k, WeightType type,
               const std::vector<int64_t>& rows = {}, Compute compute = Compute::kF32);
  int64_t rows() const { return rows_; }
  int64_t cols() const { return cols_; }
  int64_t cols_padded() const { return kp_; }
  int64_t panels() const { return panels_; }
  WeightType type() const { return type_; }
  Layout layout() const { return layout_; }
  size_t nbytes() const { return bytes_; }
  const void* panel(int64_t p) const;
  // int8: the 16 row scales of panel p (nullptr for fp32 / bf16).
  const float* scales(int64_t p) const {
    return scales_.empty() ? nullptr : scales_.data() + p * kPanel;
  }
  // quads: the 16 column sums sum_k q[n][k] of panel p (the u8 x s8 correction).
  const int32_t* col_sums(int64_t p) const { return col_sums_.data() + p * kPanel; }

 private:
  int64_t rows_, cols_, kp_, panels_;
  WeightType type_;
  Layout layout_;
  size_t bytes_;
  std::unique_ptr<uint8_t, void (*)(void*)> data_{nullptr, std::free};
  std::vector<float> scales_;
  std::vector<int32_t> col_sums_;
};

// acc[m][16] (+)= x[m, :k] . panel, for m rows of x with leading dimension ldx (rows layout).
void panel_kernel(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w, int64_t panel,
                  float* acc, bool accumulate);
// The same for a pairs / quads panel, on rows [r0, r0 + m) of prepared activations.
void panel_kernel(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w,
                  int64_t panel, float* acc, bool accumulate);
// The kernel panel_kernel runs for a layout at the active level (the same decision as the
// dispatch): for pairs "amx", "avx512_bf16", "avx2" or "generic"; for quads "amx",
// "avx512_vnni", "avx_vnni", "avx2" or "generic"; the level's name for rows.
std::string dot_kernel_name(Layout layout);
// The dot kernels of a pairs / quads layout this CPU runs, slowest first.
std::vector<std::string> available_dot_kernels(Layout layout);
// Force one of them for every later call ("auto": back to the active level's choice); a kernel
// this CPU cannot run, or an unknown name, throws std::invalid_argument.
void set_dot_kernel(Layout layout, const std::string& name);
// Release this thread's AMX tile state if a kernel configured it (no-op otherwise); the drivers
// call it at the end of every parallel region, so a thread never keeps tiles between calls.
void release_tiles();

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
