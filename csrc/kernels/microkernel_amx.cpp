// AMX micro-kernels: TDPBF16PS on the pairs layout and TDPBSSD on the quads layout.
//
// Tiles: tmm0-3 the fp32 / int32 accumulators C[panel][row tile] (16 columns each), tmm4-5 the
// activation tiles A0, A1 (up to 16 rows x 64 bytes: 32 bf16 or 64 int8 of K), tmm6-7 the weight
// tiles B0, B1 (16 rows x 64 bytes = one 1 KB slice of a panel, K 32 or 64 deep). A pass covers
// up to 32 rows (two row tiles, so two accumulation chains overlap) and one or two panels: with
// two, each A tile loaded serves two B tiles and each B tile two A tiles (4 tile loads per 4
// products, against 3 per 2 for one panel), which is what pays once there are many rows. One
// tile configuration serves both, depends only on the two row counts and is kept per thread;
// amx_release() returns the tile state after a parallel region.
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

#include "kernels/formats.h"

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
  // C[0][0] C[0][1] C[1][0] C[1][1] A0 A1 B0 B1
  const int rows[8] = {rows0, rows1, rows0, rows1, rows0, rows1, 16, 16};
  for (int t = 0; t < 8; ++t) {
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

bool amx_tiles_held() { return t_rows0 >= 0; }

namespace {

// One pass of up to 32 rows over one or two pairs / quads panels (w1 null: one): both layouts
// advance 64 bytes of A and 1 KB of B per K chunk, so one loop serves them; Int8 picks TDPBSSD
// over TDPBF16PS. The accumulator tiles (fp32 or int32 bits) land in out0[32][16] (and
// out1[32][16]). Only the first pass over a panel prefetches its weights (later row passes
// find them in cache).
template <bool Int8>
MODE_AMX void tile_pass(const uint8_t* x, int64_t ld_bytes, int64_t rows, const uint8_t* w0,
                        const uint8_t* w1, int64_t chunks, bool prefetch, void* out0,
                        void* out1) {
  const int rows0 = static_cast<int>(std::min<int64_t>(16, rows));
  const int rows1 = static_cast<int>(std::clamp<int64_t>(rows - 16, 0, 16));
  configure(rows0, rows1);
  _tile_zero(0);
  if (rows1) _tile_zero(1);
  if (w1) {
    _tile_zero(2);
    if (rows1) _tile_zero(3);
  }
  for (int64_t kc = 0; kc < chunks; ++kc) {
    const uint8_t* b0 = w0 + kc * 1024;               // 16 rows of pairs / quads x 16 columns
    if (prefetch) prefetch_slice(b0 + kPrefetchBytes);
    barrier();
    _tile_loadd(6, b0, 64);
    _tile_loadd(4, x + kc * 64, ld_bytes);
    if constexpr (Int8) _tile_dpbssd(0, 4, 6); else _tile_dpbf16ps(0, 4, 6);
    if (w1) {
      const uint8_t* b1 = w1 + kc * 1024;
      if (prefetch) prefetch_slice(b1 + kPrefetchBytes);
      barrier();
      _tile_loadd(7, b1, 64);
      if constexpr (Int8) _tile_dpbssd(2, 4, 7); else _tile_dpbf16ps(2, 4, 7);
    }
    if (rows1) {
      _tile_loadd(5, x + 16 * ld_bytes + kc * 64, ld_bytes);
      if constexpr (Int8) _tile_dpbssd(1, 5, 6); else _tile_dpbf16ps(1, 5, 6);
      if (w1) {
        if constexpr (Int8) _tile_dpbssd(3, 5, 7); else _tile_dpbf16ps(3, 5, 7);
      }
    }
  }
  _tile_stored(0, out0, 64);
  if (rows1) _tile_stored(1, static_cast<uint8_t*>(out0) + 16 * 64, 64);
  if (w1) {
    _tile_stored(2, out1, 64);
    if (rows1) _tile_stored(3, static_cast<uint8_t*>(out1) + 16 * 64, 64);
  }
  barrier();
}

MODE_AMX inline void add_or_store(const float* c, int64_t n, float* acc, bool accumulate) {
  for (int64_t i = 0; i < n; ++i) acc[i] = accumulate ? acc[i] + c[i] : c[i];
}

}  // namespace

MODE_AMX void pairs_amx(const uint16_t* x, int64_t m, int64_t ldx, const uint16_t* w, int64_t kp,
                        float* acc, bool accumulate) {
  pairs_amx2(x, m, ldx, w, nullptr, kp, acc, nullptr, accumulate);
}

MODE_AMX void pairs_amx2(const uint16_t* x, int64_t m, int64_t ldx, const uint16_t* w0,
                         const uint16_t* w1, int64_t kp, float* acc0, float* acc1,
                         bool accumulate) {
  alignas(64) float c0[32 * kPanel], c1[32 * kPanel];
  for (int64_t r0 = 0; r0 < m; r0 += 32) {
    const int64_t mc = std::min<int64_t>(32, m - r0);
    tile_pass<false>(reinterpret_cast<const uint8_t*>(x + r0 * ldx), ldx * 2, mc,
                     reinterpret_cast<const uint8_t*>(w0), reinterpret_cast<const uint8_t*>(w1),
                     kp / 32, r0 == 0, c0, c1);
    add_or_store(c0, mc * kPanel, acc0 + r0 * kPanel, accumulate);
    if (w1) add_or_store(c1, mc * kPanel, acc1 + r0 * kPanel, accumulate);
  }
}

MODE_AMX void quads_amx(const int8_t* x, int64_t m, int64_t ldx, const float* xscale,
                        const int8_t* w, int64_t kp, const float* wscale, float* acc,
                        bool accumulate) {
  quads_amx2(x, m, ldx, xscale, w, nullptr, kp, wscale, nullptr, acc, nullptr, accumulate);
}

MODE_AMX void quads_amx2(const int8_t* x, int64_t m, int64_t ldx, const float* xscale,
                         const int8_t* w0, const int8_t* w1, int64_t kp, const float* wscale0,
                         const float* wscale1, float* acc0, float* acc1, bool accumulate) {
  alignas(64) int32_t s0[32 * kPanel], s1[32 * kPanel];
  for (int64_t r0 = 0; r0 < m; r0 += 32) {
    const int64_t mc = std::min<int64_t>(32, m - r0);
    tile_pass<true>(reinterpret_cast<const uint8_t*>(x + r0 * ldx), ldx, mc,
                    reinterpret_cast<const uint8_t*>(w0), reinterpret_cast<const uint8_t*>(w1),
                    kp / 64, r0 == 0, s0, s1);
    quads_scale(s0, mc, xscale + r0, wscale0, acc0 + r0 * kPanel, accumulate);
    if (w1) quads_scale(s1, mc, xscale + r0, wscale1, acc1 + r0 * kPanel, accumulate);
  }
}

}  // namespace mode
#endif  // MODE_X86
