// prepare_rows: activation rows rounded to bf16 (pairs) or quantised to int8 per row (quads, W8A8)
// with the row kernels of the weight's kernel set, in parallel once there is enough work.
#include <omp.h>

#include <algorithm>

#include "kernels/check.h"
#include "kernels/int8.h"
#include "kernels/packed.h"

namespace mode {

void prepare_rows(const float* x, int64_t m, int64_t ldx, int64_t k, const KernelSet& kernels,
                  PreparedRows& out, int num_threads) {
  const Layout layout = kernels.layout;
  require(layout != Layout::kRows, "prepare_rows: the rows layout reads fp32 activations");
  const int64_t kp = padded_cols(layout, k);
  out.layout = layout;
  out.m = m;
  out.kp = kp;
  // Rows in parallel once there is enough work (batch 8's down-projection: 112 x 8192 values);
  // nothing inside the loops throws: a non-finite row is flagged and refused afterwards.
  const int asked = num_threads > 0 ? num_threads : omp_get_max_threads();
  const int nt = m * k >= (1 << 16) ? static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(
                                          asked, m)))
                                    : 1;
  if (layout == Layout::kPairs) {
    out.bf16.assign(static_cast<size_t>(m * kp), 0);
#pragma omp parallel for num_threads(nt) schedule(static)
    for (int64_t r = 0; r < m; ++r) kernels.bf16_row(x + r * ldx, k, out.bf16.data() + r * kp);
    return;
  }
  // The VNNI kernels multiply u8 by s8: store q + 128 (q XOR 0x80) when one of them is to run.
  out.unsigned_q = kernels.unsigned_q;
  out.q.assign(static_cast<size_t>(m * kp), out.unsigned_q ? int8_t(-128) : int8_t(0));
  out.scale.assign(static_cast<size_t>(m), 0.0f);
  out.masked_q = kernels.masked_q;
  if (out.masked_q) {
    out.qm.resize(static_cast<size_t>(2 * m * kp));
    out.neg_sum.assign(static_cast<size_t>(m), 0);
  }
  std::vector<char>& finite = out.finite;
  finite.assign(static_cast<size_t>(m), 1);
#pragma omp parallel for num_threads(nt) schedule(static)
  for (int64_t r = 0; r < m; ++r) {
    bool ok = true;
    const float amax =
        kernels.quantize_row(x + r * ldx, k, out.unsigned_q, out.q.data() + r * kp, &ok);
    finite[r] = ok;
    out.scale[r] = int8_scale(amax);
    if (out.masked_q) {                    // |q| <= 127, and 127 kp fits an int32 (K bound)
      const int8_t* qr = out.q.data() + r * kp;
      int8_t* mr = out.qm.data() + r * 2 * kp;
      int32_t neg = 0;
      for (int64_t c = 0; c < kp; ++c) {
        const int8_t q = qr[c];
        mr[8 * (c / 4) + c % 4] = static_cast<int8_t>(q < 0 ? -1 : 0);
        mr[8 * (c / 4) + 4 + c % 4] = static_cast<int8_t>(q < 0 ? -q : q);
        if (q < 0) neg -= q;
      }
      out.neg_sum[r] = neg;
    }
  }
  for (int64_t r = 0; r < m; ++r)
    require(finite[r], [&] {
      return "int8 compute: activations must be finite (row " + std::to_string(r) + ")";
    });
}

}  // namespace mode
