// One MoDE transformer block compiled for a sampling schedule: a whole block per native call.
//
// Holds the block's packed weights and, for every denoising step, the folded constants (RMSNorm
// gains with FiLM folded in, the q/k/v bias carrying the noise embedding, the MLP shift) and the
// route table row (expert ids and weights). forward() updates the residual stream in place:
//   h <- h + Attn(RMSNorm(h) * g_attn[s])           (q/k/v bias per step, causal, qk-norm)
//   m  = RMSNorm(h) * g_mlp[s] + shift[s]
//   h <- (prenorm ? h : m) + sum_j w[s, j] * expert_{ids[s, j]}(m) (+ shared(m))
#pragma once

#include <cstdint>
#include <memory>
#include <vector>

#include "kernels/packed.h"

namespace mode {

// y[r] = x[r] / max(rms(x[r]), eps) * gain (+ shift) for rows x[r] of length dim: the model's RMSNorm.
void rms_norm(const float* x, int64_t rows, int64_t dim, const float* gain, const float* shift,
              float eps, float* y);

struct BlockConstants {
  int64_t steps = 0, dim = 0, n_heads = 0, k = 0;
  float eps = 1e-6f;
  bool prenorm = true;
  std::vector<float> q_gain, k_gain;          // [head_dim]
  std::vector<float> attn_gain, mlp_gain;     // [steps, dim]
  std::vector<float> qkv_bias;                // [steps, 3 dim]
  std::vector<float> mlp_shift;               // [steps, dim] or empty
  std::vector<int64_t> ids;                   // [steps, k]
  std::vector<float> weights;                 // [steps, k]
};

class CachedBlock {
 public:
  CachedBlock(BlockConstants c, PackedMatrix qkv, PackedMatrix proj,
              std::unique_ptr<PackedExperts> experts, std::unique_ptr<PackedExperts> shared);
  // h: [batch * tokens, dim] row-major, updated in place. Throws std::invalid_argument on a bad
  // step or sizes.
  void forward(float* h, int64_t batch, int64_t tokens, int64_t step, int num_threads) const;
  size_t nbytes() const;
  int64_t steps() const { return c_.steps; }
  int64_t dim() const { return c_.dim; }
  const char* kernel_name() const { return experts_->kernels().name; }

 private:
  BlockConstants c_;
  PackedMatrix qkv_, proj_;
  std::unique_ptr<PackedExperts> experts_, shared_;
};

}  // namespace mode
