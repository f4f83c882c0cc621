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

MODE_AMX inline void prefetch_slice(const uint8_t* p) {
  const char* c = reinterpret_cast<const char*>(p);
  for (int i = 0; i < 1024; i += 64) _mm_prefetch(c + i, _MM_HINT_T0);
}

}  // namespace

MODE_AMX void amx_release() {
  if (t_rows0 < 0) return;
  _tile_release();
  t_rows0 = t_rows1 = -1;
}

namespace {

// One pass of up to 32 rows over a pairs or quads panel: both layouts advance 64 bytes of A and
// 1 KB of B per K chunk, so one loop serves them; Int8 picks TDPBSSD over TDPBF16PS. The two
// accumulator tiles (fp32 or int32 bits) land in out[32][16].
template <bool Int8>
MODE_AMX void tile_pass(const uint8_t* x, int64_t ld_bytes, int64_t rows, const uint8_t* w,
                        int64_t chunks, void* out) {
  const int rows0 = static_cast<int>(std::min<int64_t>(16, rows));
  const int rows1 = static_cast<int>(std::clamp<int64_t>(rows - 16, 0, 16));
  configure(rows0, rows1);
  _tile_zero(0);
  if (rows1) _tile_zero(1);
  for (int64_t kc = 0; kc < chunks; ++kc) {
    const uint8_t* b = w + kc * 1024;                 // 16 rows of pairs / quads x 16 columns
    prefetch_slice(b + kPrefetchBytes);
    barrier();
    _tile_loadd(4, b, 64);
    _tile_loadd(2, x + kc * 64, ld_bytes);
    if constexpr (Int8) _tile_dpbssd(0, 2, 4); else _tile_dpbf16ps(0, 2, 4);
    if (rows1) {
      _tile_loadd(3, x + 16 * ld_bytes + kc * 64, ld_bytes);
      if constexpr (Int8) _tile_dpbssd(1, 3, 4); else _tile_dpbf16ps(1, 3, 4);
    }
  }
  _tile_stored(0, out, 64);
  if (rows1) _tile_stored(1, static_cast<uint8_t*>(out) + 16 * 64, 64);
  barrier();
}

}  // namespace

MODE_AMX void pairs_amx(const uint16_t* x, int64_t m, int64_t ldx, const uint16_t* w, int64_t kp,
                        float* acc, bool accumulate) {
  alignas(64) float c[32 * kPanel];
  for (int64_t r0 = 0; r0 < m; r0 += 32) {
    const int64_t mc = std::min<int64_t>(32, m - r0);
    tile_pass<false>(reinterpret_cast<const uint8_t*>(x + r0 * ldx), ldx * 2, mc,
                     reinterpret_cast<const uint8_t*>(w), kp / 32, c);
    float* a = acc + r0 * kPanel;
    for (int64_t i = 0; i < mc * kPanel; ++i) a[i] = accumulate ? a[i] + c[i] : c[i];
  }
}

MODE_AMX void quads_amx(const int8_t* x, int64_t m, int64_t ldx, const float* xscale,
                        const int8_t* w, int64_t kp, const float* wscale, float* acc,
                        bool accumulate) {
  alignas(64) int32_t s[32 * kPanel];
  for (int64_t r0 = 0; r0 < m; r0 += 32) {
    const int64_t mc = std::min<int64_t>(32, m - r0);
    tile_pass<true>(reinterpret_cast<const uint8_t*>(x + r0 * ldx), ldx, mc,
                    reinterpret_cast<const uint8_t*>(w), kp / 64, s);
    quads_scale(s, mc, xscale + r0, wscale, acc + r0 * kPanel, accumulate);
  }
}

}  // namespace mode
#endif  // MODE_X86
