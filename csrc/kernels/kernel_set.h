// The kernels one packed weight runs with, chosen once when it is packed and kept with it (as
// ggml's per-type traits and oneDNN's primitive descriptors do): the panel kernel of its layout
// (with the AMX two-panel form where there is one), the row kernels that prepare activations in
// the form that panel kernel multiplies, the SwiGLU epilogue, and whether tiles must be released.
//
// choose_kernels reads the two process-wide settings, the kernel level (set_kernel_isa, kernels/
// isa.h) and the forced dot kernel (set_dot_kernel below), at packing time only: changing either
// later affects the weights packed afterwards, never a weight already packed.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "kernels/formats.h"

namespace mode {

class PackedMatrix;
struct PreparedRows;

struct KernelSet {
  // rows layout: acc[m][16] (+)= x[m, :K] . panel p of w (x with leading dimension ldx).
  using RowsPanel = void (*)(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w,
                             int64_t p, float* acc, bool accumulate);
  // pairs / quads: the same on rows [r0, r0 + m) of prepared activations; the two-panel form
  // computes panels p and p + 1 into acc0 and acc1 in one pass.
  using DotPanel = void (*)(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w,
                            int64_t p, float* acc, bool accumulate);
  using DotPanel2 = void (*)(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w,
                             int64_t p, float* acc0, float* acc1, bool accumulate);
  using QuantizeRow = float (*)(const float* x, int64_t k, bool unsigned_q, int8_t* q,
                                bool* finite);
  using Bf16Row = void (*)(const float* x, int64_t k, uint16_t* out);
  using Epilogue = void (*)(const float* acc, int64_t m, const float* bias, float weight,
                            float* dst, int64_t ld);

  const char* name = "generic";  // the panel kernel: a level for rows ("generic", "avx2",
                                 // "avx512"), a dot kernel for pairs / quads ("amx", ...)
  Layout layout = Layout::kRows;
  int group = 1;                 // panels per job: 2 for the AMX kernels (two B tiles per pass)
  bool unsigned_q = false;       // quads: activations stored as u8 = q + 128 (VPDPBUSD: u8 x s8)
  bool masked_q = false;         // quads: q's sign masks interleaved with |q| (AVX2's VPMADDUBSW)
  bool tiles = false;            // the panel kernel configures AMX tiles
  RowsPanel rows = nullptr;      // rows layout
  DotPanel dot = nullptr;        // pairs / quads
  DotPanel2 dot2 = nullptr;      // the two-panel form (group 2)
  QuantizeRow quantize_row = nullptr;   // prepare_rows' row kernels (the same bits on every ISA)
  Bf16Row bf16_row = nullptr;
  Epilogue epilogue = nullptr;   // SwiGLU: [8 value | 8 gate] -> weight * value * silu(gate)
};

// The kernels a weight of this format and layout packed now runs with: at the active level, the
// fastest usable panel kernel of that level or below (or the forced dot kernel), and the row
// kernels and epilogue of the level.
KernelSet choose_kernels(WeightType type, Layout layout);

// The panel kernel a weight of `layout` packed now would run: for pairs "amx", "avx512_bf16",
// "avx2" or "generic"; for quads "amx", "avx512_vnni", "avx_vnni", "avx2" or "generic"; the
// level's name for rows.
std::string dot_kernel_name(Layout layout);
// The dot kernels of a pairs / quads layout this CPU runs, slowest first.
std::vector<std::string> available_dot_kernels(Layout layout);
// Force one of them for weights packed from now on ("auto": back to the level's choice); a
// kernel this CPU cannot run, or an unknown name, throws std::invalid_argument.
void set_dot_kernel(Layout layout, const std::string& name);
// Release this thread's AMX tile state if the set configures tiles (no-op otherwise); the
// drivers call it at the end of every parallel region, so a thread never keeps tiles between
// calls.
void release_tiles(const KernelSet& kernels);

}  // namespace mode
