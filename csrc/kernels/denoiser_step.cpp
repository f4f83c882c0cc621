#include "kernels/denoiser_step.h"

#include <omp.h>

#include <algorithm>
#include <cstring>
#include <string>

#include "kernels/check.h"
#include "kernels/scratch.h"

namespace mode {

DenoiserStep::DenoiserStep(DenoiserConstants c, PackedMatrix action, PackedMatrix head,
                               std::vector<std::shared_ptr<const CachedBlock>> blocks)
    : c_(std::move(c)), action_(std::move(action)), head_(std::move(head)),
      blocks_(std::move(blocks)) {
  const int64_t S = c_.steps, D = c_.dim, A = c_.action_dim, H = c_.horizon;
  require(S > 0 && D > 0 && A > 0 && H > 0 && c_.n_cond >= 0, "DenoiserStep: bad sizes");
  require(c_.c_skip.size() == size_t(S) && c_.c_out.size() == size_t(S) &&
              c_.c_in.size() == size_t(S), "DenoiserStep: scalings must be [steps]");
  require(c_.noise_token.empty() || c_.noise_token.size() == size_t(S * D),
          "DenoiserStep: noise_token must be [steps, dim]");
  require(c_.action_pos.size() == size_t(H * D), "DenoiserStep: action_pos must be [horizon, dim]");
  require(c_.norm_gain.size() == size_t(D), "DenoiserStep: norm_gain must be [dim]");
  require(c_.head_bias.size() == size_t(A), "DenoiserStep: head_bias must be [action_dim]");
  require(action_.rows() == D && action_.cols() == A,
          "DenoiserStep: action weight must be [dim, action_dim]");
  require(head_.rows() == A && head_.cols() == D,
          "DenoiserStep: head weight must be [action_dim, dim]");
  require(!blocks_.empty(), "DenoiserStep: needs at least one block");
  for (const auto& b : blocks_)
    require(b && b->dim() == D && b->steps() == S,
            "DenoiserStep: every block must have dim " + std::to_string(D) + " and " +
                std::to_string(S) + " steps");
}

size_t DenoiserStep::nbytes() const {
  size_t n = action_.nbytes() + head_.nbytes();
  for (const auto& b : blocks_) n += b->nbytes();
  return n + sizeof(float) * (c_.noise_token.size() + c_.action_pos.size() +
                              c_.norm_gain.size() + c_.head_bias.size() + 3 * c_.c_in.size());
}

void DenoiserStep::forward(const float* x, const float* cond, int64_t batch, int64_t step,
                             float* out, int num_threads) const {
  require(step >= 0 && step < c_.steps, [&] {
    return "DenoiserStep: step " + std::to_string(step) + " outside [0, " +
           std::to_string(c_.steps) + ")";
  });
  require(batch >= 0, "DenoiserStep: negative batch");
  if (batch == 0) return;
  const int64_t D = c_.dim, A = c_.action_dim, H = c_.horizon, T = tokens();
  const int64_t lead = T - H;                     // noise token + conditioning tokens
  const int nt = num_threads > 0 ? num_threads : omp_get_max_threads();
  float* xin = scratch(Slot::kStepInput, batch * H * A);
  float* act = scratch(Slot::kStepActions, batch * H * D);
  float* h = scratch(Slot::kStepTokens, batch * T * D);

  const float c_in = c_.c_in[step];
  for (int64_t i = 0; i < batch * H * A; ++i) xin[i] = c_in * x[i];
  packed_linear(xin, batch * H, A, action_, nullptr, act, D, nt);
  for (int64_t b = 0; b < batch; ++b) {
    float* row = h + b * T * D;
    if (!c_.noise_token.empty()) {
      std::memcpy(row, &c_.noise_token[step * D], D * sizeof(float));
      row += D;
    }
    std::memcpy(row, cond + b * c_.n_cond * D, c_.n_cond * D * sizeof(float));
    row += c_.n_cond * D;
    const float* a = act + b * H * D;
    for (int64_t i = 0; i < H * D; ++i) row[i] = a[i] + c_.action_pos[i];
  }

  for (const auto& block : blocks_) block->forward(h, batch, T, step, nt);

  // The head reads the action tokens only; their normalised rows reuse `act`.
  for (int64_t b = 0; b < batch; ++b)
    rms_norm(h + (b * T + lead) * D, H, D, c_.norm_gain.data(), nullptr, c_.eps,
             act + b * H * D);
  packed_linear(act, batch * H, D, head_, c_.head_bias.data(), xin, A, nt);
  const float c_skip = c_.c_skip[step], c_out = c_.c_out[step];
  for (int64_t i = 0; i < batch * H * A; ++i) out[i] = c_skip * x[i] + c_out * xin[i];
}

}  // namespace mode
