// AMX micro-kernels: TDPBF16PS on the pairs layout and TDPBSSD on the quads layout.
//
// Tiles: C0, C1 (fp32 / int32 accumulators, 16 columns), A0, A1 (up to 16 activation rows x 64
// bytes: 32 bf16 or 64 int8 of K), B (16 rows x 64 bytes = one 1 KB slice of a panel, K 32 or 64
// deep). Two row tiles run at once so the two accumulation chains overlap; each B tile is read
// from memory once per 32 rows. The tile configuration depends only on the two row counts and is
// kept per thread; amx_release() returns the tile state after a parallel region.
// GCC 12's tile intrinsics are asm statements that do not tell the compiler they read memory,
// so a compiler barrier precedes every tile load and follows every tile store.
#include "kernels/microkernels.h"

#ifdef MODE_X86
#ifdef MODE_EMULATED
#include "kernels/emulated.h"
#else
#include <immintrin.h>
#endif

#include <algorithm>
#include <cstring>

#include "kernels/packed.h"

#ifdef MODE_EMULATED
#define MODE_AMX
#else
#define MODE_AMX \
  __attribute__((target("amx-tile,amx-bf16,amx-int8,avx512f,avx512bw,avx512vl,avx512dq")))
#endif

namespace mode {
namespace {

struct alignas(64) TileConfig {
  uint8_t palette_id;
  uint8_t start_row;
  uint8_t reserved[14];
  uint16_t colsb[16];
  uint8_t rows[16];
};

thread_local int t_rows0 = -1, t_rows1 = -1;

inline void barrier() { __asm__ __volatile__("" ::: "memory"); }

MODE_AMX void configure(int rows0, int rows1) {
  if (rows0 == t_rows0 && rows1 == t_rows1) return;
  TileConfig cfg;
  std::memset(&cfg, 0, sizeof(cfg));
  cfg.palette_id = 1;
  const int rows[5] = {rows0, rows1, rows0, rows1, 16};     // C0 C1 A0 A1 B
  for (int t = 0; t < 5; ++t) {
    cfg.rows[t] = static_cast<uint8_t>(rows[t]);
    cfg.colsb[t] = rows[t] ? 64 : 0;
  }
  barrier();
  _tile_loadconfig(&cfg);
  t_rows0 = rows0;
  t_rows1 = rows1;
}

// Bytes of the weight stream prefetched ahead of the B tile being loaded. Panels are contiguous,
// so near a panel's end the prefetch runs into the next one (and past the last it cannot fault).
// Paper preset, batch 1, a 10-step chunk on this project's Xeon: int8 W8A8 257 ms with a
// 2 KB look-ahead stopped at each panel end, 176-237 ms unconditional at 2-16 KB (noisy VM).
constexpr int64_t kPrefetchBytes = 4096;

MODE_AMX inline void prefetch_slice(const void* p) {
  const char* c = static_cast<const char*>(p);
  for (int i = 0; i < 1024; i += 64) _mm_prefetch(c + i, _MM_HINT_T0);
}

}  // namespace

MODE_AMX void amx_release() {
  if (t_rows0 < 0) return;
  _tile_release();
  t_rows0 = t_rows1 = -1;
}

MODE_AMX void pairs_amx(const uint16_t* x, int64_t m, int64_t ldx, const uint16_t* w, int64_t kp,
                        float* acc, bool accumulate) {
  alignas(64) float c[32 * kPanel];
  const int64_t chunks = kp / 32, stride = ldx * 2;
  for (int64_t r0 = 0; r0 < m; r0 += 32) {
    const int rows0 = static_cast<int>(std::min<int64_t>(16, m - r0));
    const int rows1 = static_cast<int>(std::clamp<int64_t>(m - r0 - 16, 0, 16));
    configure(rows0, rows1);
    _tile_zero(0);
    if (rows1) _tile_zero(1);
    const uint16_t* x0 = x + r0 * ldx;
    for (int64_t kc = 0; kc < chunks; ++kc) {
      const uint16_t* b = w + kc * 32 * kPanel;                 // 16 pair rows x 16 x 2
      prefetch_slice(reinterpret_cast<const char*>(b) + kPrefetchBytes);
      barrier();
      _tile_loadd(4, b, 64);
      _tile_loadd(2, x0 + kc * 32, stride);
      _tile_dpbf16ps(0, 2, 4);
      if (rows1) {
        _tile_loadd(3, x0 + 16 * ldx + kc * 32, stride);
        _tile_dpbf16ps(1, 3, 4);
      }
    }
    _tile_stored(0, c, 64);
    if (rows1) _tile_stored(1, c + 16 * kPanel, 64);
    barrier();
    const int64_t mc = rows0 + rows1;
    float* a = acc + r0 * kPanel;
    for (int64_t i = 0; i < mc * kPanel; ++i) a[i] = accumulate ? a[i] + c[i] : c[i];
  }
}

MODE_AMX void quads_amx(const int8_t* x, int64_t m, int64_t ldx, const float* xscale,
                        const int8_t* w, int64_t kp, const float* wscale, float* acc,
                        bool accumulate) {
  alignas(64) int32_t s[32 * kPanel];
  const int64_t chunks = kp / 64;
  for (int64_t r0 = 0; r0 < m; r0 += 32) {
    const int rows0 = static_cast<int>(std::min<int64_t>(16, m - r0));
    const int rows1 = static_cast<int>(std::clamp<int64_t>(m - r0 - 16, 0, 16));
    configure(rows0, rows1);
    _tile_zero(0);
    if (rows1) _tile_zero(1);
    const int8_t* x0 = x + r0 * ldx;
    for (int64_t kc = 0; kc < chunks; ++kc) {
      const int8_t* b = w + kc * 64 * kPanel;                   // 16 quad rows x 16 x 4
      prefetch_slice(reinterpret_cast<const char*>(b) + kPrefetchBytes);
      barrier();
      _tile_loadd(4, b, 64);
      _tile_loadd(2, x0 + kc * 64, ldx);
      _tile_dpbssd(0, 2, 4);
      if (rows1) {
        _tile_loadd(3, x0 + 16 * ldx + kc * 64, ldx);
        _tile_dpbssd(1, 3, 4);
      }
    }
    _tile_stored(0, s, 64);
    if (rows1) _tile_stored(1, s + 16 * kPanel, 64);
    barrier();
    quads_scale(s, rows0 + rows1, xscale + r0, wscale, acc + r0 * kPanel, accumulate);
  }
}

}  // namespace mode
#endif  // MODE_X86
