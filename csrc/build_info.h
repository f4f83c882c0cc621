// What the extension was compiled with and what the running CPU offers.
#pragma once
#include <map>
#include <string>

namespace mode {

// Keys: compiler, compiled_isa (flags enabled at compile time), cpu_features (detected at run
// time), openmp (version macro), omp_max_threads, eigen.
std::map<std::string, std::string> build_info();

}  // namespace mode
