// fp32 reference fused SwiGLU over the chosen experts of one MoE layer (Eigen + OpenMP).
//
// This is the oracle every faster kernel is tested against. It reads the stacked expert weights
// in place (no per-step copies) and computes, for the k chosen experts j with router weights w_j,
//   out[t] = sum_j w_j * (value_j(x_t) * silu(gate_j(x_t))) @ W_out[e_j]^T
// where [value_j | gate_j] = x_t @ W_in[e_j]^T + b_in[e_j].
#pragma once
#include <cstdint>

namespace mode {

// Stacked expert weights in PyTorch Linear layout (out_features x in_features), row-major:
//   w_in  [n_experts, 2*hidden, dim]  rows [0, hidden) are the value half, [hidden, 2*hidden) the gate
//   b_in  [n_experts, 2*hidden]
//   w_out [n_experts, dim, hidden]
struct ExpertBank {
  const float* w_in = nullptr;
  const float* b_in = nullptr;
  const float* w_out = nullptr;
  int64_t n_experts = 0;
  int64_t dim = 0;
  int64_t hidden = 0;
};

// Throws std::invalid_argument naming the problem (bad sizes, expert id out of range,
// non-finite router weight). tokens may be 0. num_threads <= 0 means omp_get_max_threads().
void swiglu_experts_ref(const float* x, int64_t tokens, const ExpertBank& bank, const int64_t* ids,
                        const float* weights, int64_t k, float* out, int num_threads);

}  // namespace mode
