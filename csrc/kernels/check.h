// Argument checks shared by every kernel: a failed check throws std::invalid_argument, which the
// bindings turn into a Python ValueError (never an abort).
#pragma once

#include <stdexcept>
#include <string>

namespace mode {

inline void require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument(what);
}

}  // namespace mode
