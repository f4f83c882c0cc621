// The emulated build of the AVX-512 and AMX kernel sources (tests only, -DMODE_EMULATED): the
// AVX-512 intrinsics come from SIMDe (Debian's libsimde-dev, headers only) and the AMX tile
// instructions from a small scalar model that also checks every configuration and operand
// shape the hardware would. The same kernel code then runs, and is tested, on any CPU.
#pragma once

#define SIMDE_ENABLE_NATIVE_ALIASES
#include <simde/x86/avx512.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>

// Conversions SIMDe 0.7.4 lacks, element by element: 16 lanes of In to 16 lanes of Out.
template <typename Out, typename In, typename VecOut, typename VecIn>
inline VecOut mode_emu_convert16(VecIn v) {
  In in[16];
  Out out[16];
  std::memcpy(in, &v, sizeof in);
  for (int i = 0; i < 16; ++i) out[i] = static_cast<Out>(in[i]);
  VecOut r;
  std::memcpy(&r, out, sizeof out);
  return r;
}
inline simde__m512i mode_emu_cvtepu16_epi32(simde__m256i h) {
  return mode_emu_convert16<int32_t, uint16_t, simde__m512i>(h);
}
inline simde__m512i mode_emu_cvtepi8_epi32(simde__m128i q) {
  return mode_emu_convert16<int32_t, int8_t, simde__m512i>(q);
}
inline simde__m512 mode_emu_cvtepi32_ps(simde__m512i a) {
  return mode_emu_convert16<float, int32_t, simde__m512>(a);
}
#undef _mm512_cvtepu16_epi32
#undef _mm512_cvtepi8_epi32
#undef _mm512_cvtepi32_ps
#define _mm512_cvtepu16_epi32(h) mode_emu_cvtepu16_epi32(h)
#define _mm512_cvtepi8_epi32(q) mode_emu_cvtepi8_epi32(q)
#define _mm512_cvtepi32_ps(a) mode_emu_cvtepi32_ps(a)

// ---- AMX: 8 tiles of up to 16 rows x 64 bytes, palette 1 ---------------------------------------
namespace amx_model {

struct Tile {
  int rows = 0, colsb = 0;
  alignas(64) uint8_t data[16 * 64] = {};
};
struct State {
  bool configured = false;
  Tile t[8];
};
inline thread_local State state;

[[noreturn]] inline void fault(const char* what) {
  std::fprintf(stderr, "AMX model: %s (the hardware would fault)\n", what);
  std::abort();
}

inline void loadconfig(const void* p) {
  const uint8_t* c = static_cast<const uint8_t*>(p);
  if (c[0] != 1) fault("palette must be 1");
  if (c[1] != 0) fault("start_row must be 0");
  for (int i = 2; i < 16; ++i)
    if (c[i]) fault("reserved config bytes must be zero");
  for (int t = 0; t < 8; ++t) {
    uint16_t colsb;
    std::memcpy(&colsb, c + 16 + 2 * t, 2);
    const int rows = c[48 + t];
    if (colsb > 64 || rows > 16 || (colsb == 0) != (rows == 0)) fault("tile shape out of range");
    state.t[t].rows = rows;
    state.t[t].colsb = colsb;
    std::memset(state.t[t].data, 0, sizeof state.t[t].data);
  }
  state.configured = true;
}
inline Tile& tile(int t) {
  if (!state.configured) fault("tile instruction before ldtilecfg");
  if (t < 0 || t > 7 || state.t[t].rows == 0) fault("tile not configured");
  return state.t[t];
}
inline void loadd(int t, const void* base, long stride) {
  Tile& x = tile(t);
  for (int r = 0; r < x.rows; ++r)
    std::memcpy(x.data + r * 64, static_cast<const uint8_t*>(base) + r * stride, x.colsb);
}
inline void stored(int t, void* base, long stride) {
  Tile& x = tile(t);
  for (int r = 0; r < x.rows; ++r)
    std::memcpy(static_cast<uint8_t*>(base) + r * stride, x.data + r * 64, x.colsb);
}
inline void zero(int t) { std::memset(tile(t).data, 0, sizeof tile(t).data); }
inline void check_dot(const Tile& c, const Tile& a, const Tile& b) {
  if (c.rows != a.rows || c.colsb != b.colsb || a.colsb != 4 * b.rows)
    fault("tile shapes do not compose (C rows = A rows, C colsb = B colsb, A colsb = 4 B rows)");
}
inline float bf16(const uint8_t* p) {
  uint32_t bits = uint32_t(p[0] | (p[1] << 8)) << 16;
  float f;
  std::memcpy(&f, &bits, 4);
  return f;
}
// C[m][n] += sum_k A[m][2k] B[k][2n] + A[m][2k+1] B[k][2n+1] (fp32 accumulate).
inline void dpbf16ps(int tc, int ta, int tb) {
  Tile &c = tile(tc), &a = tile(ta), &b = tile(tb);
  check_dot(c, a, b);
  for (int m = 0; m < c.rows; ++m)
    for (int n = 0; n < c.colsb / 4; ++n) {
      float acc;
      std::memcpy(&acc, c.data + m * 64 + 4 * n, 4);
      for (int k = 0; k < a.colsb / 4; ++k)
        acc += bf16(a.data + m * 64 + 4 * k) * bf16(b.data + k * 64 + 4 * n) +
               bf16(a.data + m * 64 + 4 * k + 2) * bf16(b.data + k * 64 + 4 * n + 2);
      std::memcpy(c.data + m * 64 + 4 * n, &acc, 4);
    }
}
// C[m][n] += sum_k sum_t A[m][4k+t] B[k][4n+t] (s8 x s8, int32 accumulate).
inline void dpbssd(int tc, int ta, int tb) {
  Tile &c = tile(tc), &a = tile(ta), &b = tile(tb);
  check_dot(c, a, b);
  for (int m = 0; m < c.rows; ++m)
    for (int n = 0; n < c.colsb / 4; ++n) {
      int32_t acc;
      std::memcpy(&acc, c.data + m * 64 + 4 * n, 4);
      for (int k = 0; k < a.colsb / 4; ++k)
        for (int t = 0; t < 4; ++t)
          acc += int32_t(int8_t(a.data[m * 64 + 4 * k + t])) *
                 int32_t(int8_t(b.data[k * 64 + 4 * n + t]));
      std::memcpy(c.data + m * 64 + 4 * n, &acc, 4);
    }
}
inline void release() { state = State{}; }

}  // namespace amx_model

#define _tile_loadconfig(p) amx_model::loadconfig(p)
#define _tile_loadd(t, base, stride) amx_model::loadd(t, base, stride)
#define _tile_stored(t, base, stride) amx_model::stored(t, base, stride)
#define _tile_zero(t) amx_model::zero(t)
#define _tile_dpbf16ps(c, a, b) amx_model::dpbf16ps(c, a, b)
#define _tile_dpbssd(c, a, b) amx_model::dpbssd(c, a, b)
#define _tile_release() amx_model::release()
