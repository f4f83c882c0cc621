// Per-thread scratch buffers, so that a warm denoising step allocates nothing: each call site
// names its own slot and reuses that slot's buffer on every call. Grow-only, one set per thread
// (a compiled model called from two threads, e.g. AsyncPolicy's worker and the caller, never
// shares a buffer); calls nest (a step runs blocks, a block runs experts), so nested call sites
// use different slots. Contents are not cleared between calls: every user writes before reading.
#pragma once

#include <cstddef>

namespace mode {

enum class Slot : int {
  kStepInput, kStepActions, kStepTokens,          // DenoiserStep::forward
  kBlockNormed, kBlockQkv, kBlockOut,             // CachedBlock::forward
  kAttention,                                     // causal_attention (per-thread q, k, p)
  kLinearAcc,                                     // packed_linear's accumulators
  kExpertHidden, kExpertAcc,                      // PackedExperts::forward
  kCount
};

// A buffer of at least n floats for `slot` on the calling thread.
float* scratch(Slot slot, size_t n);

// Bytes held by the calling thread's scratch buffers (for tests).
size_t scratch_bytes();

}  // namespace mode
