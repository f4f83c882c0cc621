#include "kernels/scratch.h"

#include <array>
#include <vector>

namespace mode {
namespace {
thread_local std::array<std::vector<float>, static_cast<size_t>(Slot::kCount)> pool;
}  // namespace

float* scratch(Slot slot, size_t n) {
  auto& buf = pool[static_cast<size_t>(slot)];
  if (buf.size() < n) buf.resize(n);
  return buf.data();
}

size_t scratch_bytes() {
  size_t n = 0;
  for (const auto& buf : pool) n += buf.capacity() * sizeof(float);
  return n;
}

}  // namespace mode
