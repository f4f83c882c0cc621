// The kernel sets (kernels/kernel_set.h): which micro-kernel each layout runs at each level, the
// dot kernels this CPU offers, and the forced choice of tests and A/B benchmarks.
#include "kernels/kernel_set.h"

#include <atomic>

#include "kernels/check.h"
#include "kernels/isa.h"
#include "kernels/microkernels.h"
#include "kernels/packed.h"

namespace mode {
namespace {

// The dot kernels of the pairs / quads layouts, slowest first.
enum class DotKernel { kGeneric, kAvx2, kAvxVnni, kAvx512, kAmx };
constexpr DotKernel kAllDot[] = {DotKernel::kGeneric, DotKernel::kAvx2, DotKernel::kAvxVnni,
                                 DotKernel::kAvx512, DotKernel::kAmx};

// -1: the level's choice; otherwise the forced DotKernel, one setting per layout (pairs, quads).
std::atomic<int> g_forced_dot[2] = {-1, -1};

int layout_slot(Layout layout) {
  require(layout != Layout::kRows, "dot kernels serve the pairs and quads layouts only");
  return layout == Layout::kPairs ? 0 : 1;
}

const char* dot_name(DotKernel k, Layout layout) {
  switch (k) {
    case DotKernel::kAmx: return "amx";
    case DotKernel::kAvx512: return layout == Layout::kPairs ? "avx512_bf16" : "avx512_vnni";
    case DotKernel::kAvxVnni: return "avx_vnni";
    case DotKernel::kAvx2: return "avx2";
    case DotKernel::kGeneric: break;
  }
  return "generic";
}

// Whether kernel k exists for the layout at all: AVX-VNNI has an int8 product only.
bool dot_exists(DotKernel k, Layout layout) {
  return k != DotKernel::kAvxVnni || layout == Layout::kQuads;
}

// Whether this CPU runs kernel k on the layout.
bool dot_usable(DotKernel k, Layout layout) {
  if (!dot_exists(k, layout)) return false;
  const CpuFeatures& f = cpu_features();
  switch (k) {
    case DotKernel::kGeneric: return true;
    case DotKernel::kAvx2: return isa_usable(kAvx2);
    case DotKernel::kAvxVnni: return isa_usable(kAvx2) && f.avx_vnni;
    case DotKernel::kAvx512:
      return isa_usable(kAvx512) && (layout == Layout::kPairs ? f.avx512_bf16 : f.avx512_vnni);
    case DotKernel::kAmx: return isa_usable(kAmx);
  }
  return false;
}

// The level a dot kernel belongs to.
Isa dot_level(DotKernel k) {
  switch (k) {
    case DotKernel::kAmx: return kAmx;
    case DotKernel::kAvx512: return kAvx512;
    case DotKernel::kAvxVnni:
    case DotKernel::kAvx2: return kAvx2;
    case DotKernel::kGeneric: break;
  }
  return kGeneric;
}

DotKernel chosen_dot(Layout layout) {
  const int forced = g_forced_dot[layout_slot(layout)].load(std::memory_order_relaxed);
  if (forced >= 0) return static_cast<DotKernel>(forced);
  const Isa isa = active_isa();
  for (int i = 4; i > 0; --i)
    if (dot_level(kAllDot[i]) <= isa && dot_usable(kAllDot[i], layout)) return kAllDot[i];
  return DotKernel::kGeneric;
}

// ---- adapters: one signature per layout over the micro-kernels' own ---------------------------

template <typename W, void (*Panel)(const float*, int64_t, int64_t, const W*, int64_t, float*,
                                    bool, const float*)>
void rows_panel(const float* x, int64_t m, int64_t ldx, const PackedMatrix& w, int64_t p,
                float* acc, bool accumulate) {
  Panel(x, m, ldx, static_cast<const W*>(w.panel(p)), w.cols(), acc, accumulate, w.scales(p));
}

using PairsFn = void (*)(const uint16_t*, int64_t, int64_t, const uint16_t*, int64_t, float*,
                         bool);
template <PairsFn Fn>
void pairs_panel(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w, int64_t p,
                 float* acc, bool accumulate) {
  const int64_t kp = w.cols_padded();
  Fn(x.bf16.data() + r0 * kp, m, kp, static_cast<const uint16_t*>(w.panel(p)), kp, acc,
     accumulate);
}

// s8 activations (generic, AMX's TDPBSSD).
using QuadsFn = void (*)(const int8_t*, int64_t, int64_t, const float*, const int8_t*, int64_t,
                         const float*, float*, bool);
template <QuadsFn Fn>
void quads_panel(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w, int64_t p,
                 float* acc, bool accumulate) {
  const int64_t kp = w.cols_padded();
  Fn(x.q.data() + r0 * kp, m, kp, x.scale.data() + r0, static_cast<const int8_t*>(w.panel(p)),
     kp, w.scales(p), acc, accumulate);
}

// u8 = q + 128 activations and the column sums that undo the offset (VPDPBUSD).
using QuadsU8Fn = void (*)(const uint8_t*, int64_t, int64_t, const float*, const int8_t*, int64_t,
                           const int32_t*, const float*, float*, bool);
template <QuadsU8Fn Fn>
void quads_u8_panel(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w,
                    int64_t p, float* acc, bool accumulate) {
  const int64_t kp = w.cols_padded();
  Fn(reinterpret_cast<const uint8_t*>(x.q.data()) + r0 * kp, m, kp, x.scale.data() + r0,
     static_cast<const int8_t*>(w.panel(p)), kp, w.col_sums(p), w.scales(p), acc, accumulate);
}

#ifdef MODE_X86
// The activations' sign masks interleaved with their magnitudes, 2 kp bytes a row, and each
// row's sum of negative magnitudes (AVX2's VPMADDUBSW on |q| and w ^ mask).
void quads_masked_panel(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w,
                        int64_t p, float* acc, bool accumulate) {
  const int64_t kp = w.cols_padded();
  quads_avx2(x.qm.data() + r0 * 2 * kp, m, 2 * kp, x.scale.data() + r0, x.neg_sum.data() + r0,
             static_cast<const int8_t*>(w.panel(p)), kp, w.scales(p), acc, accumulate);
}

void pairs_amx_two(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w,
                   int64_t p, float* acc0, float* acc1, bool accumulate) {
  const int64_t kp = w.cols_padded();
  pairs_amx2(x.bf16.data() + r0 * kp, m, kp, static_cast<const uint16_t*>(w.panel(p)),
             static_cast<const uint16_t*>(w.panel(p + 1)), kp, acc0, acc1, accumulate);
}

void quads_amx_two(const PreparedRows& x, int64_t r0, int64_t m, const PackedMatrix& w,
                   int64_t p, float* acc0, float* acc1, bool accumulate) {
  const int64_t kp = w.cols_padded();
  quads_amx2(x.q.data() + r0 * kp, m, kp, x.scale.data() + r0,
             static_cast<const int8_t*>(w.panel(p)), static_cast<const int8_t*>(w.panel(p + 1)),
             kp, w.scales(p), w.scales(p + 1), acc0, acc1, accumulate);
}
#endif

// A level's rows-layout panel for the weight type, from its three panel_<isa> overloads.
template <void (*F32)(const float*, int64_t, int64_t, const float*, int64_t, float*, bool,
                      const float*),
          void (*BF16)(const float*, int64_t, int64_t, const uint16_t*, int64_t, float*, bool,
                       const float*),
          void (*I8)(const float*, int64_t, int64_t, const int8_t*, int64_t, float*, bool,
                     const float*)>
KernelSet::RowsPanel rows_of(WeightType type) {
  return type == WeightType::kF32    ? rows_panel<float, F32>
         : type == WeightType::kBF16 ? rows_panel<uint16_t, BF16>
                                     : rows_panel<int8_t, I8>;
}

// The level's own kernels: the rows-layout panels, prepare_rows' row kernels, the epilogue.
void fill_level(KernelSet& ks, WeightType type, Isa isa) {
  ks.quantize_row = quantize_row_generic;
  ks.bf16_row = bf16_row_generic;
  ks.epilogue = swiglu_epilogue_generic;
  ks.rows = rows_of<panel_generic, panel_generic, panel_generic>(type);
  ks.name = "generic";
#ifdef MODE_X86
  if (isa >= kAvx2) {
    // AVX-512 CPUs have AVX2: the 8-wide epilogue serves both (its [8 value | 8 gate] halves).
    ks.epilogue = swiglu_epilogue_avx2;
    ks.quantize_row = quantize_row_avx2;
    ks.bf16_row = bf16_row_avx2;
    ks.rows = rows_of<panel_avx2, panel_avx2, panel_avx2>(type);
    ks.name = "avx2";
  }
  if (isa >= kAvx512) {              // AMX CPUs run the rows layout on the AVX-512 kernel
    ks.quantize_row = quantize_row_avx512;
    ks.bf16_row = bf16_row_avx512;
    ks.rows = rows_of<panel_avx512, panel_avx512, panel_avx512>(type);
    ks.name = "avx512";
  }
#else
  (void)type;
  (void)isa;
#endif
}

void fill_dot(KernelSet& ks, Layout layout, DotKernel k) {
  ks.name = dot_name(k, layout);
  ks.rows = nullptr;
  const bool pairs = layout == Layout::kPairs;
  ks.dot = pairs ? pairs_panel<pairs_generic> : quads_panel<quads_generic>;
#ifdef MODE_X86
  switch (k) {
    case DotKernel::kAmx:
      ks.dot = pairs ? pairs_panel<pairs_amx> : quads_panel<quads_amx>;
      ks.dot2 = pairs ? pairs_amx_two : quads_amx_two;
      ks.group = 2;
      ks.tiles = true;
      break;
    case DotKernel::kAvx512:
      ks.dot = pairs ? pairs_panel<pairs_avx512bf16> : quads_u8_panel<quads_avx512vnni>;
      ks.unsigned_q = !pairs;
      break;
    case DotKernel::kAvxVnni:
      ks.dot = quads_u8_panel<quads_avxvnni>;
      ks.unsigned_q = true;
      break;
    case DotKernel::kAvx2:
      ks.dot = pairs ? pairs_panel<pairs_avx2> : quads_masked_panel;
      ks.masked_q = !pairs;
      break;
    case DotKernel::kGeneric: break;
  }
#endif
}

}  // namespace

KernelSet choose_kernels(WeightType type, Layout layout) {
  KernelSet ks;
  ks.layout = layout;
  fill_level(ks, type, active_isa());
  if (layout != Layout::kRows) fill_dot(ks, layout, chosen_dot(layout));
  return ks;
}

std::string dot_kernel_name(Layout layout) {
  if (layout == Layout::kRows) return isa_name(active_isa());
  return dot_name(chosen_dot(layout), layout);
}

std::vector<std::string> available_dot_kernels(Layout layout) {
  std::vector<std::string> out;
  for (DotKernel k : kAllDot)
    if (dot_usable(k, layout)) out.push_back(dot_name(k, layout));
  return out;
}

void set_dot_kernel(Layout layout, const std::string& name) {
  const int slot = layout_slot(layout);
  if (name == "auto") {
    g_forced_dot[slot].store(-1);
    return;
  }
  for (DotKernel k : kAllDot)
    if (dot_exists(k, layout) && name == dot_name(k, layout)) {
      require(dot_usable(k, layout), "this CPU cannot run the " + name + " dot kernel");
      g_forced_dot[slot].store(static_cast<int>(k));
      return;
    }
  std::string known = "'auto'";
  for (DotKernel k : kAllDot)
    if (dot_exists(k, layout)) known += std::string(", '") + dot_name(k, layout) + "'";
  require(false, "unknown dot kernel '" + name + "'; choose from " + known);
}

void release_tiles(const KernelSet& kernels) {
#ifdef MODE_X86
  if (kernels.tiles) amx_release();
#else
  (void)kernels;
#endif
}

}  // namespace mode
