#include "kernels/swiglu_ref.h"

#include <omp.h>

#include <Eigen/Core>
#include <cmath>
#include <exception>
#include <string>
#include <vector>

#include "kernels/check.h"

namespace mode {
namespace {

using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using ConstMap = Eigen::Map<const RowMat>;
using ConstStridedMap = Eigen::Map<const RowMat, 0, Eigen::OuterStride<>>;
using ConstRowVec = Eigen::Map<const Eigen::RowVectorXf>;

}  // namespace

void swiglu_experts_ref(const float* x, int64_t tokens, const ExpertBank& bank, const int64_t* ids,
                        const float* weights, int64_t k, float* out, int num_threads) {
  const int64_t D = bank.dim, H = bank.hidden, E = bank.n_experts;
  require(tokens >= 0, "tokens must be >= 0, got " + std::to_string(tokens));
  require(D > 0 && H > 0 && E > 0, "dim, hidden and n_experts must be positive, got dim=" +
                                       std::to_string(D) + " hidden=" + std::to_string(H) +
                                       " n_experts=" + std::to_string(E));
  require(k > 0 && k <= E, "k must be in [1, n_experts=" + std::to_string(E) + "], got " +
                               std::to_string(k));
  require(bank.w_in && bank.b_in && bank.w_out && ids && weights, "null weight pointer");
  for (int64_t j = 0; j < k; ++j) {
    require(ids[j] >= 0 && ids[j] < E, "expert id " + std::to_string(ids[j]) +
                                           " out of range [0, " + std::to_string(E) + ")");
    require(std::isfinite(weights[j]), "router weight " + std::to_string(j) + " is not finite");
  }
  if (tokens == 0) return;
  require(x && out, "null activation pointer");

  const int nt_max = num_threads > 0 ? num_threads : omp_get_max_threads();
  // Each thread owns a slice of the hidden dimension, so it streams a disjoint part of every
  // chosen expert's weights and accumulates a private partial output; partials are summed last.
  const int nt = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(nt_max, H)));
  // Every buffer is allocated here, before the parallel region: an exception (std::bad_alloc)
  // that leaves a parallel region ends the process. Eigen's products may still allocate their
  // blocking workspace inside, so the region also catches and rethrows after it.
  std::vector<RowMat> partial(nt, RowMat::Zero(tokens, D));
  std::vector<RowMat> values(nt), gates(nt);
  for (int t = 0; t < nt; ++t) {
    const int64_t n = H * (t + 1) / nt - H * t / nt;
    values[t].resize(tokens, n);
    gates[t].resize(tokens, n);
  }
  ConstMap X(x, tokens, D);
  std::exception_ptr error;

#pragma omp parallel num_threads(nt)
  try {
    const int t = omp_get_thread_num();
    const int64_t h0 = H * t / nt, h1 = H * (t + 1) / nt, n = h1 - h0;
    RowMat& value = values[t];
    RowMat& gate = gates[t];
    for (int64_t j = 0; j < k && n > 0; ++j) {
      const int64_t e = ids[j];
      const float* w_in = bank.w_in + e * 2 * H * D;
      const float* b_in = bank.b_in + e * 2 * H;
      ConstMap Wv(w_in + h0 * D, n, D);
      ConstMap Wg(w_in + (H + h0) * D, n, D);
      value.noalias() = X * Wv.transpose();
      value.rowwise() += ConstRowVec(b_in + h0, n);
      gate.noalias() = X * Wg.transpose();
      gate.rowwise() += ConstRowVec(b_in + H + h0, n);
      const float w = weights[j];
      value.array() *= w * gate.array() / (1.0f + (-gate.array()).exp());
      ConstStridedMap Wo(bank.w_out + e * D * H + h0, D, n, Eigen::OuterStride<>(H));
      partial[t].noalias() += value * Wo.transpose();
    }
  } catch (...) {
#pragma omp critical(mode_swiglu_ref_error)
    if (!error) error = std::current_exception();
  }
  if (error) std::rethrow_exception(error);

  Eigen::Map<RowMat> Out(out, tokens, D);
  Out = partial[0];
  for (int t = 1; t < nt; ++t) Out += partial[t];
}

}  // namespace mode
