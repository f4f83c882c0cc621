// The whole cached denoiser D(x; sigma_s) of one denoising step as one native call.
//
// Around the compiled blocks (cached_block.h) it runs what PyTorch would otherwise do in a dozen
// small ops per step (~0.3 ms at batch 1, 7% of the small preset's step):
//   tokens = [noise_token[s]] + cond + (c_in[s] x) W_action^T + pos_action
//   h      = blocks(tokens, s)
//   out    = c_skip[s] x + c_out[s] (RMSNorm(h[-horizon:]) * g) W_head^T + b_head)
// cond (the goal and observation tokens with their positions) is constant over a sampling and
// computed once by the caller.
#pragma once

#include <cstdint>
#include <memory>
#include <vector>

#include "kernels/cached_block.h"
#include "kernels/packed.h"

namespace mode {

struct DenoiserConstants {
  int64_t steps = 0, dim = 0, action_dim = 0, horizon = 0, n_cond = 0;
  float eps = 1e-6f;
  std::vector<float> c_skip, c_out, c_in;  // [steps] EDM scalings
  std::vector<float> noise_token;          // [steps, dim], empty without a noise token
  std::vector<float> action_pos;           // [horizon, dim] positions of the action tokens
  std::vector<float> norm_gain;            // [dim] final RMSNorm gain
  std::vector<float> head_bias;            // [action_dim]
};

class DenoiserStep {
 public:
  DenoiserStep(DenoiserConstants c, PackedMatrix action, PackedMatrix head,
                 std::vector<std::shared_ptr<const CachedBlock>> blocks);
  // x: [batch, horizon, action_dim], cond: [batch, n_cond, dim], out: [batch, horizon,
  // action_dim], all row-major. Throws std::invalid_argument on a bad step or batch.
  void forward(const float* x, const float* cond, int64_t batch, int64_t step, float* out,
               int num_threads) const;
  int64_t tokens() const { return (c_.noise_token.empty() ? 0 : 1) + c_.n_cond + c_.horizon; }
  const DenoiserConstants& constants() const { return c_; }
  size_t nbytes() const;

 private:
  DenoiserConstants c_;
  PackedMatrix action_, head_;
  std::vector<std::shared_ptr<const CachedBlock>> blocks_;
};

}  // namespace mode
