// The threaded drivers over the micro-kernels: packed_linear and PackedExperts (packing itself is
// kernels/pack.cpp, activation preparation kernels/prepare.cpp, kernel choice kernels/
// kernel_set.cpp). Every call runs with the kernel set its weights were packed with.
#include "kernels/packed.h"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstring>

#include "kernels/check.h"
#include "kernels/scratch.h"

namespace mode {
namespace {

// Rows per job: large batches are cut into row blocks so a thread's slice of the activations
// stays in cache while it sweeps the weight panels (one block at batch 1). Blocks are of equal
// size (126 rows: two of 63, not 120 + 6, which gave one thread 20x the other's work).
constexpr int64_t kBlockM = 120;

// Panel jobs are handed out 4 at a time as threads come free, not split in equal halves up
// front: on a shared VM one core often runs slower for a while, and with a static split the other
// waited for it at every barrier (8.5% of a 2-thread W8A8 chunk's samples were OpenMP waits).
// Measured on the 2-core Zen 3 EPYC, paper chunk, 4 alternating runs each: W8A8 317 -> 301 ms,
// fp32 unchanged. Every job writes its own outputs in a fixed order: the bits do not change.
constexpr int kJobsPerGrab = 4;

int64_t block_rows(int64_t m) {
  const int64_t blocks = (m + kBlockM - 1) / kBlockM;
  return (m + blocks - 1) / blocks;
}

// The calling thread's prepared activations, at least n of them, kept between calls so that a warm
// call reuses their vectors' capacity (slot 0: packed_linear; 1: the experts' input; 2 + j: the
// hidden activations of chosen expert j).
std::vector<PreparedRows>& prepared_slots(size_t n) {
  thread_local std::vector<PreparedRows> slots;
  if (slots.size() < n) slots.resize(n);
  return slots;
}

int resolve_threads(int num_threads, int64_t work) {
  const int nt = num_threads > 0 ? num_threads : omp_get_max_threads();
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(nt, work)));
}

// Panels p .. p + np - 1 (np <= the set's group) into acc + i * stride: rows [r0, r0 + m) of the
// prepared activations (dot layouts) or of x (rows layout, x already offset to row r0).
void panel_group(const PreparedRows& px, const float* x, int64_t ldx, int64_t r0, int64_t m,
                 const PackedMatrix& w, int64_t p, int64_t np, float* acc, int64_t stride,
                 bool accumulate) {
  const KernelSet& ks = w.kernels();
  if (np == 2 && ks.dot2) return ks.dot2(px, r0, m, w, p, acc, acc + stride, accumulate);
  for (int64_t i = 0; i < np; ++i) {
    if (ks.rows)
      ks.rows(x, m, ldx, w, p + i, acc + i * stride, accumulate);
    else
      ks.dot(px, r0, m, w, p + i, acc + i * stride, accumulate);
  }
}

}  // namespace

void packed_linear(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w,
                   const float* bias, float* y, int64_t ldy, int num_threads) {
  require(m >= 0, "packed_linear: negative row count");
  if (m == 0) return;
  const KernelSet& ks = w.kernels();
  const int64_t N = w.rows(), panels = w.panels();
  const int64_t mb = block_rows(m), blocks = (m + mb - 1) / mb;
  PreparedRows& prepared = prepared_slots(1)[0];
  if (!ks.rows) prepare_rows(x, m, ldx, w.cols(), ks, prepared, num_threads);
  const int64_t G = ks.group, groups = (panels + G - 1) / G;
  const int nt = resolve_threads(num_threads, blocks * groups);
  // Per-thread accumulators ([G][mb][16] each) and prepared activations made here: nothing may
  // throw inside the parallel region.
  const size_t per_thread = static_cast<size_t>(G * mb * kPanel);
  float* accs = scratch(Slot::kLinearAcc, nt * per_thread);
#pragma omp parallel num_threads(nt)
  {
    float* acc = accs + omp_get_thread_num() * per_thread;
    // Jobs run row-block-major, so each thread keeps its rows of x in cache across panels.
#pragma omp for schedule(dynamic, kJobsPerGrab)
    for (int64_t job = 0; job < blocks * groups; ++job) {
      const int64_t p0 = (job % groups) * G, m0 = (job / groups) * mb;
      const int64_t mc = std::min(mb, m - m0), np = std::min(G, panels - p0);
      panel_group(prepared, x + m0 * ldx, ldx, m0, mc, w, p0, np, acc, mb * kPanel, false);
      for (int64_t i = 0; i < np; ++i) {
        const float* a = acc + i * mb * kPanel;
        const int64_t n0 = (p0 + i) * kPanel, nv = std::min<int64_t>(kPanel, N - n0);
        for (int64_t r = 0; r < mc; ++r)
          for (int64_t j = 0; j < nv; ++j)
            y[(m0 + r) * ldy + n0 + j] = a[r * kPanel + j] + (bias ? bias[n0 + j] : 0.0f);
      }
    }
    release_tiles(ks);
  }
}

PackedExperts::PackedExperts(const float* w_in, const float* b_in, const float* w_out,
                             int64_t n_experts, int64_t dim, int64_t hidden, WeightType type,
                             Compute compute)
    : dim_(dim), hidden_(hidden), hidden_padded_((hidden + 7) / 8 * 8), type_(type),
      compute_(compute) {
  require(n_experts > 0 && dim > 0 && hidden > 0, "PackedExperts: sizes must be positive");
  const int64_t H = hidden, Hp = hidden_padded_;
  // Up-projection rows, panel by panel: [value 8p..8p+7 | gate 8p..8p+7]; -1 pads past H.
  std::vector<int64_t> rows(2 * Hp);
  for (int64_t r = 0; r < 2 * Hp; ++r) {
    const int64_t p = r / kPanel, c = r % kPanel, h = 8 * p + c % 8;
    rows[r] = h >= H ? -1 : (c < 8 ? h : H + h);
  }
  std::vector<float> down_padded(static_cast<size_t>(dim) * Hp);
  for (int64_t e = 0; e < n_experts; ++e) {
    up_.emplace_back(w_in + e * 2 * H * dim, 2 * H, dim, type, rows, compute);
    std::vector<float> bias(2 * Hp);
    for (int64_t r = 0; r < 2 * Hp; ++r) bias[r] = rows[r] >= 0 ? b_in[e * 2 * H + rows[r]] : 0.0f;
    up_bias_.push_back(std::move(bias));
    std::fill(down_padded.begin(), down_padded.end(), 0.0f);
    for (int64_t d = 0; d < dim; ++d)
      std::memcpy(&down_padded[d * Hp], w_out + (e * dim + d) * H, H * sizeof(float));
    down_.emplace_back(down_padded.data(), dim, Hp, type, std::vector<int64_t>{}, compute);
  }
  // One packing, one kernel set: a level switched by another thread mid-way is refused.
  const KernelSet& first = up_[0].kernels();
  for (const auto* m : {&up_, &down_})
    for (const PackedMatrix& w : *m)
      require(w.kernels().rows == first.rows && w.kernels().dot == first.dot &&
                  w.kernels().quantize_row == first.quantize_row,
              "PackedExperts: the kernel level changed while the experts were packed");
}

size_t PackedExperts::nbytes() const {
  size_t total = 0;
  for (size_t e = 0; e < up_.size(); ++e)
    total += up_[e].nbytes() + down_[e].nbytes() + up_bias_[e].size() * sizeof(float);
  return total;
}

void PackedExperts::forward(const float* x, int64_t m, const int64_t* ids, const float* weights,
                            int64_t k, float* out, int num_threads) const {
  const int64_t E = n_experts();
  require(m >= 0, "PackedExperts: negative token count");
  require(k >= 1 && k <= E, [&] {
    return "PackedExperts: k must be in [1, n_experts=" + std::to_string(E) + "], got " +
           std::to_string(k);
  });
  for (int64_t j = 0; j < k; ++j) {
    require(ids[j] >= 0 && ids[j] < E, [&] {
      return "expert id " + std::to_string(ids[j]) + " out of range [0, " + std::to_string(E) +
             ")";
    });
    require(std::isfinite(weights[j]),
            [&] { return "router weight " + std::to_string(j) + " is not finite"; });
  }
  if (m == 0) return;
  const KernelSet& ks = kernels();
  const int64_t Hp = hidden_padded_, KH = k * Hp, up_panels = Hp / 8;
  const int64_t down_panels = down_[0].panels();
  const int64_t mb = block_rows(m), blocks = (m + mb - 1) / mb;
  const bool dot = ks.rows == nullptr;
  std::vector<PreparedRows>& slots = prepared_slots(static_cast<size_t>(2 + k));
  PreparedRows& px = slots[1];
  PreparedRows* ph = slots.data() + 2;
  if (dot) prepare_rows(x, m, dim_, dim_, ks, px, num_threads);
  const int64_t G = ks.group;
  const int64_t up_groups = (up_panels + G - 1) / G, down_groups = (down_panels + G - 1) / G;
  const int64_t up_jobs = blocks * k * up_groups, down_jobs = blocks * down_groups;
  float* hidden = scratch(Slot::kExpertHidden, static_cast<size_t>(m) * KH);
  const int nt = resolve_threads(num_threads, std::max(up_jobs, down_jobs));
  const size_t per_thread = static_cast<size_t>(G * mb * kPanel);   // [G][mb][16] accumulators
  float* accs = scratch(Slot::kExpertAcc, nt * per_thread);

  auto up = [&](float* acc, int64_t job) {
    const int64_t m0 = (job / (k * up_groups)) * mb, mc = std::min(mb, m - m0);
    const int64_t j = (job / up_groups) % k, p0 = (job % up_groups) * G, e = ids[j];
    const int64_t np = std::min(G, up_panels - p0);
    panel_group(px, x + m0 * dim_, dim_, m0, mc, up_[e], p0, np, acc, mb * kPanel, false);
    for (int64_t i = 0; i < np; ++i)
      ks.epilogue(acc + i * mb * kPanel, mc, up_bias_[e].data() + (p0 + i) * kPanel, weights[j],
                  hidden + m0 * KH + j * Hp + (p0 + i) * 8, KH);
  };
  auto down = [&](float* acc, int64_t job) {
    const int64_t m0 = (job / down_groups) * mb, mc = std::min(mb, m - m0);
    const int64_t q0 = (job % down_groups) * G, np = std::min(G, down_panels - q0);
    for (int64_t j = 0; j < k; ++j)
      panel_group(ph[j], hidden + m0 * KH + j * Hp, KH, m0, mc, down_[ids[j]], q0, np, acc,
                  mb * kPanel, j > 0);
    for (int64_t i = 0; i < np; ++i) {
      const float* a = acc + i * mb * kPanel;
      const int64_t n0 = (q0 + i) * kPanel, nv = std::min<int64_t>(kPanel, dim_ - n0);
      for (int64_t r = 0; r < mc; ++r)
        for (int64_t c = 0; c < nv; ++c) out[(m0 + r) * dim_ + n0 + c] = a[r * kPanel + c];
    }
  };

  if (!dot) {
#pragma omp parallel num_threads(nt)
    {
      float* acc = accs + omp_get_thread_num() * per_thread;
#pragma omp for schedule(dynamic, kJobsPerGrab)
      for (int64_t job = 0; job < up_jobs; ++job) up(acc, job);
      // (implicit barrier: every hidden unit is ready before the down-projection)
#pragma omp for schedule(dynamic, kJobsPerGrab)
      for (int64_t job = 0; job < down_jobs; ++job) down(acc, job);
    }
    return;
  }
  // Dot layouts: the hidden activations of each chosen expert are rounded / quantised between
  // the two projections (outside the parallel regions: preparing may throw).
#pragma omp parallel num_threads(nt)
  {
    float* acc = accs + omp_get_thread_num() * per_thread;
#pragma omp for schedule(dynamic, kJobsPerGrab)
    for (int64_t job = 0; job < up_jobs; ++job) up(acc, job);
    release_tiles(ks);
  }
  for (int64_t j = 0; j < k; ++j)
    prepare_rows(hidden + j * Hp, m, KH, Hp, ks, ph[j], num_threads);
#pragma omp parallel num_threads(nt)
  {
    float* acc = accs + omp_get_thread_num() * per_thread;
#pragma omp for schedule(dynamic, kJobsPerGrab)
    for (int64_t job = 0; job < down_jobs; ++job) down(acc, job);
    release_tiles(ks);
  }
}

}  // namespace mode
