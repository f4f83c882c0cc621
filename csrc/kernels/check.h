// Argument checks shared by every kernel: a failed check throws std::invalid_argument, which the
// bindings turn into a Python ValueError (never an abort). A check that passes costs a branch and
// allocates nothing (a warm denoising step makes no heap allocation): the message is a literal,
// or is built by a callable only when the check fails.
#pragma once

#include <stdexcept>
#include <string>
#include <type_traits>

namespace mode {

inline void require(bool ok, const char* what) {
  if (!ok) throw std::invalid_argument(what);
}

inline void require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument(what);
}

// require(ok, [&] { return "..." + std::to_string(n); }): the message built on failure only.
template <typename F, typename = std::enable_if_t<std::is_invocable_r_v<std::string, F>>>
inline void require(bool ok, F&& message) {
  if (!ok) throw std::invalid_argument(message());
}

}  // namespace mode
