#include "kernels/cached_block.h"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <string>

#include "kernels/check.h"
#include "kernels/scratch.h"

namespace mode {
namespace {

// Causal softmax attention with qk-norm over the few tokens of each sample.
// qkv: [batch * tokens, 3, heads, hd]; y: [batch * tokens, heads * hd].
void causal_attention(const float* qkv, int64_t batch, int64_t tokens, int64_t heads, int64_t hd,
                      const float* q_gain, const float* k_gain, float eps, float* y,
                      int num_threads) {
  const int64_t D = heads * hd, jobs = batch * heads;
  const float scale = 1.0f / std::sqrt(static_cast<float>(hd));
  const int nt = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(num_threads, jobs)));
  float* work = scratch(Slot::kAttention, static_cast<size_t>(nt) * (2 * tokens * hd + tokens));
#pragma omp parallel for num_threads(nt) schedule(static)
  for (int64_t job = 0; job < jobs; ++job) {
    const int64_t b = job / heads, hh = job % heads;
    float* qn = work + static_cast<size_t>(omp_get_thread_num()) * (2 * tokens * hd + tokens);
    float* kn = qn + tokens * hd;
    float* p = kn + tokens * hd;
    for (int64_t t = 0; t < tokens; ++t) {
      const float* row = qkv + (b * tokens + t) * 3 * D;
      rms_norm(row + hh * hd, 1, hd, q_gain, nullptr, eps, qn + t * hd);
      rms_norm(row + D + hh * hd, 1, hd, k_gain, nullptr, eps, kn + t * hd);
    }
    for (int64_t i = 0; i < tokens; ++i) {
      float mx = -INFINITY;
      for (int64_t j = 0; j <= i; ++j) {
        float s = 0.0f;
#pragma omp simd reduction(+ : s)
        for (int64_t d = 0; d < hd; ++d) s += qn[i * hd + d] * kn[j * hd + d];
        p[j] = s * scale;
        mx = std::max(mx, p[j]);
      }
      float sum = 0.0f;
      for (int64_t j = 0; j <= i; ++j) sum += (p[j] = std::exp(p[j] - mx));
      float* yi = y + (b * tokens + i) * D + hh * hd;
      std::fill(yi, yi + hd, 0.0f);
      for (int64_t j = 0; j <= i; ++j) {
        const float* vj = qkv + (b * tokens + j) * 3 * D + 2 * D + hh * hd;
        const float pj = p[j] / sum;
        for (int64_t d = 0; d < hd; ++d) yi[d] += pj * vj[d];
      }
    }
  }
}

}  // namespace

// y[r] = x[r] / max(rms(x[r]), eps) * gain (+ shift), the RMSNorm of the PyTorch model.
void rms_norm(const float* x, int64_t rows, int64_t dim, const float* gain, const float* shift,
              float eps, float* y) {
  for (int64_t r = 0; r < rows; ++r) {
    const float* xr = x + r * dim;
    float ms = 0.0f;
#pragma omp simd reduction(+ : ms)
    for (int64_t d = 0; d < dim; ++d) ms += xr[d] * xr[d];
    const float inv = 1.0f / std::sqrt(std::max(ms / dim, eps * eps));
    float* yr = y + r * dim;
    for (int64_t d = 0; d < dim; ++d) yr[d] = xr[d] * inv * gain[d] + (shift ? shift[d] : 0.0f);
  }
}

CachedBlock::CachedBlock(BlockConstants c, PackedMatrix qkv, PackedMatrix proj,
                         std::unique_ptr<PackedExperts> experts,
                         std::unique_ptr<PackedExperts> shared)
    : c_(std::move(c)), qkv_(std::move(qkv)), proj_(std::move(proj)),
      experts_(std::move(experts)), shared_(std::move(shared)) {
  const int64_t S = c_.steps, D = c_.dim;
  require(S > 0 && D > 0 && c_.n_heads > 0 && D % c_.n_heads == 0 && c_.k > 0,
          "CachedBlock: bad sizes");
  const size_t hd = static_cast<size_t>(D / c_.n_heads);
  require(c_.q_gain.size() == hd && c_.k_gain.size() == hd, "CachedBlock: qk gains size");
  require(c_.attn_gain.size() == size_t(S * D) && c_.mlp_gain.size() == size_t(S * D),
          "CachedBlock: gains must be [steps, dim]");
  require(c_.qkv_bias.size() == size_t(S * 3 * D), "CachedBlock: qkv_bias must be [steps, 3 dim]");
  require(c_.mlp_shift.empty() || c_.mlp_shift.size() == size_t(S * D),
          "CachedBlock: mlp_shift must be [steps, dim]");
  require(c_.ids.size() == size_t(S * c_.k) && c_.weights.size() == size_t(S * c_.k),
          "CachedBlock: route table rows must be [steps, k]");
  require(qkv_.rows() == 3 * D && qkv_.cols() == D, "CachedBlock: qkv weight must be [3D, D]");
  require(proj_.rows() == D && proj_.cols() == D, "CachedBlock: proj weight must be [D, D]");
  require(experts_ && experts_->dim() == D, "CachedBlock: experts must have dim D");
  require(!shared_ || shared_->dim() == D, "CachedBlock: shared expert must have dim D");
  for (size_t i = 0; i < c_.ids.size(); ++i)
    require(c_.ids[i] >= 0 && c_.ids[i] < experts_->n_experts(),
            "CachedBlock: route table expert id out of range");
}

size_t CachedBlock::nbytes() const {
  size_t n = qkv_.nbytes() + proj_.nbytes() + experts_->nbytes() + (shared_ ? shared_->nbytes() : 0);
  n += sizeof(float) * (c_.attn_gain.size() + c_.mlp_gain.size() + c_.qkv_bias.size() +
                        c_.mlp_shift.size() + c_.weights.size() + c_.q_gain.size() * 2);
  return n + sizeof(int64_t) * c_.ids.size();
}

void CachedBlock::forward(float* h, int64_t batch, int64_t tokens, int64_t step,
                          int num_threads) const {
  require(step >= 0 && step < c_.steps, [&] {
    return "CachedBlock: step " + std::to_string(step) + " outside [0, " +
           std::to_string(c_.steps) + ")";
  });
  require(batch >= 0 && tokens > 0, "CachedBlock: bad batch or token count");
  const int64_t M = batch * tokens, D = c_.dim;
  if (M == 0) return;
  const int nt = num_threads > 0 ? num_threads : omp_get_max_threads();
  float* a = scratch(Slot::kBlockNormed, M * D);
  float* qkv = scratch(Slot::kBlockQkv, M * 3 * D);
  float* out = scratch(Slot::kBlockOut, M * D);

  rms_norm(h, M, D, &c_.attn_gain[step * D], nullptr, c_.eps, a);
  packed_linear(a, M, D, qkv_, &c_.qkv_bias[step * 3 * D], qkv, 3 * D, nt);
  causal_attention(qkv, batch, tokens, c_.n_heads, D / c_.n_heads, c_.q_gain.data(),
                   c_.k_gain.data(), c_.eps, a, nt);
  packed_linear(a, M, D, proj_, nullptr, out, D, nt);
  for (int64_t i = 0; i < M * D; ++i) h[i] += out[i];

  const float* shift = c_.mlp_shift.empty() ? nullptr : &c_.mlp_shift[step * D];
  rms_norm(h, M, D, &c_.mlp_gain[step * D], shift, c_.eps, a);
  experts_->forward(a, M, &c_.ids[step * c_.k], &c_.weights[step * c_.k], c_.k, out, nt);
  if (shared_) {
    const int64_t zero = 0;
    const float one = 1.0f;
    shared_->forward(a, M, &zero, &one, 1, qkv, nt);
    for (int64_t i = 0; i < M * D; ++i) out[i] += qkv[i];
  }
  const float* base = c_.prenorm ? h : a;
  for (int64_t i = 0; i < M * D; ++i) h[i] = base[i] + out[i];
}

}  // namespace mode
