// ctest, any CPU: the AVX-512 (F, BF16, VNNI) and AMX kernel sources compiled against SIMDe and a
// scalar model of the tile instructions (kernels/emulated.h; built with -DMODE_EMULATED), each
// against the scalar reference of its layout. Exact where the numerics are exact (the int8
// paths), to fp32 summation order otherwise. The AMX model also checks every tile configuration
// and operand shape the kernels use, so tiling and edge tiles are tested without AMX hardware.
#include <cmath>
#include <cstdio>
#include <cstring>
#include <random>
#include <vector>

#include "kernels/bf16.h"
#include "kernels/microkernels.h"
#include "kernels/formats.h"

namespace {

int failures = 0;

void report(bool ok, const char* kind, int64_t m, int64_t k, double err) {
  std::printf("%s %-18s m=%-3lld k=%-4lld max_err=%.3g\n", ok ? "ok  " : "FAIL", kind,
              (long long)m, (long long)k, err);
  if (!ok) ++failures;
}

double max_diff(const std::vector<float>& a, const std::vector<float>& b, double* mag) {
  double e = 0;
  *mag = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    e = std::fmax(e, std::fabs(double(a[i]) - b[i]));
    *mag = std::fmax(*mag, std::fabs(double(b[i])));
  }
  return e;
}

}  // namespace

int main() {
  std::mt19937 rng(7);
  std::normal_distribution<float> n01(0.0f, 1.0f);
  std::uniform_int_distribution<int> i8(-127, 127);
  constexpr int64_t P = mode::kPanel;
  for (int64_t m : {1, 5, 14, 16, 17, 31, 32, 33, 40}) {
    for (int64_t kp : {64, 192, 1024}) {
      // rows layout: [K][16] fp32 / bf16 / int8 panels, fp32 activations.
      std::vector<float> x(m * kp), wf(kp * P), scale(P);
      for (auto& v : x) v = n01(rng);
      for (auto& v : wf) v = n01(rng);
      for (auto& v : scale) v = 0.01f + std::fabs(n01(rng));
      std::vector<uint16_t> wb(kp * P);
      std::vector<int8_t> wq(kp * P);
      for (int64_t i = 0; i < kp * P; ++i) {
        wb[i] = mode::to_bf16(wf[i]);
        wq[i] = static_cast<int8_t>(i8(rng));
      }
      std::vector<float> ref(m * P), got(m * P, -1.0f);
      double mag;
      mode::panel_generic(x.data(), m, kp, wf.data(), kp, ref.data(), false, nullptr);
      mode::panel_avx512(x.data(), m, kp, wf.data(), kp, got.data(), false, nullptr);
      double e = max_diff(got, ref, &mag);
      report(e <= 1e-5 * (1 + mag), "avx512 rows fp32", m, kp, e);
      mode::panel_generic(x.data(), m, kp, wb.data(), kp, ref.data(), false, nullptr);
      mode::panel_avx512(x.data(), m, kp, wb.data(), kp, got.data(), false, nullptr);
      e = max_diff(got, ref, &mag);
      report(e <= 1e-5 * (1 + mag), "avx512 rows bf16", m, kp, e);
      mode::panel_generic(x.data(), m, kp, wq.data(), kp, ref.data(), true, scale.data());
      std::vector<float> got2 = ref;            // accumulate onto the same starting values
      mode::panel_generic(x.data(), m, kp, wq.data(), kp, ref.data(), true, scale.data());
      mode::panel_avx512(x.data(), m, kp, wq.data(), kp, got2.data(), true, scale.data());
      e = max_diff(got2, ref, &mag);
      report(e <= 1e-5 * (1 + mag), "avx512 rows int8+acc", m, kp, e);

      // pairs: [kp/2][16][2] bf16 with bf16 activations.
      std::vector<uint16_t> xb(m * kp), wp(kp * P);
      for (auto& v : xb) v = mode::to_bf16(n01(rng));
      for (auto& v : wp) v = mode::to_bf16(n01(rng));
      mode::pairs_generic(xb.data(), m, kp, wp.data(), kp, ref.data(), false);
      mode::pairs_avx512bf16(xb.data(), m, kp, wp.data(), kp, got.data(), false);
      e = max_diff(got, ref, &mag);
      report(e <= 1e-5 * (1 + mag) * std::sqrt(double(kp)), "avx512_bf16 pairs", m, kp, e);
      mode::pairs_amx(xb.data(), m, kp, wp.data(), kp, got.data(), false);
      e = max_diff(got, ref, &mag);
      report(e <= 1e-5 * (1 + mag) * std::sqrt(double(kp)), "amx pairs", m, kp, e);
      {  // two panels per pass (the second one the first reversed), accumulating
        std::vector<uint16_t> wp2(wp.rbegin(), wp.rend());
        std::vector<float> ref2(m * P), got0(m * P, 0.5f), got1(m * P, -0.5f);
        std::vector<float> ref0(m * P, 0.5f);
        ref2.assign(m * P, -0.5f);
        mode::pairs_generic(xb.data(), m, kp, wp.data(), kp, ref0.data(), true);
        mode::pairs_generic(xb.data(), m, kp, wp2.data(), kp, ref2.data(), true);
        mode::pairs_amx2(xb.data(), m, kp, wp.data(), wp2.data(), kp, got0.data(), got1.data(),
                         true);
        e = std::fmax(max_diff(got0, ref0, &mag), max_diff(got1, ref2, &mag));
        report(e <= 1e-5 * (1 + mag) * std::sqrt(double(kp)), "amx pairs, 2 panels", m, kp, e);
      }

      // quads: [kp/4][16][4] int8 with int8 activations (u8 = q + 128 for VNNI): exact.
      std::vector<int8_t> xq(m * kp), xu(m * kp), wk(kp * P);
      std::vector<float> xs(m);
      std::vector<int32_t> col(P, 0);
      for (int64_t i = 0; i < m * kp; ++i) {
        xq[i] = static_cast<int8_t>(i8(rng));
        xu[i] = static_cast<int8_t>(xq[i] ^ 0x80);
      }
      for (int64_t i = 0; i < kp * P; ++i) {
        wk[i] = static_cast<int8_t>(i8(rng));
        col[(i / 4) % P] += wk[i];
      }
      for (auto& v : xs) v = 0.001f + std::fabs(n01(rng)) / 127.0f;
      mode::quads_generic(xq.data(), m, kp, xs.data(), wk.data(), kp, scale.data(), ref.data(),
                          false);
      mode::quads_avx512vnni(reinterpret_cast<const uint8_t*>(xu.data()), m, kp, xs.data(),
                             wk.data(), kp, col.data(), scale.data(), got.data(), false);
      report(std::memcmp(got.data(), ref.data(), got.size() * 4) == 0, "avx512_vnni quads",
             m, kp, max_diff(got, ref, &mag));
      mode::quads_amx(xq.data(), m, kp, xs.data(), wk.data(), kp, scale.data(), got.data(),
                      false);
      report(std::memcmp(got.data(), ref.data(), got.size() * 4) == 0, "amx quads", m, kp,
             max_diff(got, ref, &mag));
      {  // two panels per pass, the second with its own weights and scales
        std::vector<int8_t> wk2(wk.rbegin(), wk.rend());
        std::vector<float> scale2(scale.rbegin(), scale.rend());
        std::vector<float> ref2(m * P), got0(m * P), got1(m * P);
        mode::quads_generic(xq.data(), m, kp, xs.data(), wk2.data(), kp, scale2.data(),
                            ref2.data(), false);
        mode::quads_amx2(xq.data(), m, kp, xs.data(), wk.data(), wk2.data(), kp, scale.data(),
                         scale2.data(), got0.data(), got1.data(), false);
        report(std::memcmp(got0.data(), ref.data(), got0.size() * 4) == 0 &&
                   std::memcmp(got1.data(), ref2.data(), got1.size() * 4) == 0,
               "amx quads, 2 panels", m, kp, max_diff(got1, ref2, &mag));
      }
      mode::amx_release();
    }
  }
  std::printf(failures ? "%d FAILURES\n" : "all passed\n", failures);
  return failures ? 1 : 0;
}
