cmake_minimum_required(VERSION 3.18)
project(mode_kernels LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

if(DEFINED SKBUILD)
  set(MODE_BUILD_PYTHON_DEFAULT ON)
else()
  set(MODE_BUILD_PYTHON_DEFAULT OFF)
endif()
option(MODE_BUILD_PYTHON "Build the mode._C pybind11 module" ${MODE_BUILD_PYTHON_DEFAULT})
option(MODE_BUILD_TESTS "Build the C++ tests (ctest)" OFF)
option(MODE_SANITIZE "Build with AddressSanitizer + UndefinedBehaviorSanitizer" OFF)

find_package(Python 3.10 REQUIRED COMPONENTS Interpreter Development.Module)

# Eigen comes from the PyPI package cmeel-eigen; it lives in <site-packages>/cmeel.prefix,
# which we locate through the (possibly isolated) build interpreter.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
    "import os, sys; print(next((os.path.join(p, 'cmeel.prefix') for p in sys.path if os.path.isdir(os.path.join(p, 'cmeel.prefix'))), ''))"
  OUTPUT_VARIABLE MODE_CMEEL_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE)
if(MODE_CMEEL_PREFIX)
  list(APPEND CMAKE_PREFIX_PATH "${MODE_CMEEL_PREFIX}")
endif()
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
# GCC's libgomp is the runtime torch already loads, so the two share one thread pool.
find_package(OpenMP REQUIRED COMPONENTS CXX)

if(MODE_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=all)
  add_link_options(-fsanitize=address,undefined)
endif()

# One file per job: ISA detection, a scalar reference and one file per SIMD ISA (each function
# carries its own target attribute: no global -m flags, so the library runs on any x86-64 CPU),
# packing, the block and the denoiser step.
add_library(mode_kernels STATIC
  csrc/kernels/swiglu_ref.cpp
  csrc/kernels/isa.cpp
  csrc/kernels/microkernel_generic.cpp
  csrc/kernels/microkernel_avx2.cpp
  csrc/kernels/microkernel_avx2_dot.cpp
  csrc/kernels/microkernel_prepare.cpp
  csrc/kernels/microkernel_avx512.cpp
  csrc/kernels/microkernel_avx512_dot.cpp
  csrc/kernels/microkernel_amx.cpp
  csrc/kernels/peak.cpp
  csrc/kernels/kernel_set.cpp
  csrc/kernels/pack.cpp
  csrc/kernels/prepare.cpp
  csrc/kernels/packed.cpp
  csrc/kernels/cached_block.cpp
  csrc/kernels/denoiser_step.cpp
  csrc/kernels/scratch.cpp
  csrc/build_info.cpp)
target_include_directories(mode_kernels PUBLIC csrc)
target_link_libraries(mode_kernels PUBLIC Eigen3::Eigen OpenMP::OpenMP_CXX)
# The commit the extension is built from ("-dirty" when tracked files differ; "unknown" outside
# a git checkout), so that results name the code that produced them. Read when CMake configures.
execute_process(COMMAND git rev-parse HEAD WORKING_DIRECTORY "${CMAKE_SOURCE_DIR}"
  OUTPUT_VARIABLE MODE_GIT_COMMIT OUTPUT_STRIP_TRAILING_WHITESPACE ERROR_QUIET
  RESULT_VARIABLE MODE_GIT_RC)
if(MODE_GIT_RC EQUAL 0)
  execute_process(COMMAND git status --porcelain --untracked-files=no
    WORKING_DIRECTORY "${CMAKE_SOURCE_DIR}" OUTPUT_VARIABLE MODE_GIT_DIRTY ERROR_QUIET)
  if(MODE_GIT_DIRTY)
    string(APPEND MODE_GIT_COMMIT "-dirty")
  endif()
else()
  set(MODE_GIT_COMMIT "unknown")
endif()
target_compile_definitions(mode_kernels PUBLIC EIGEN_DONT_PARALLELIZE
  MODE_COMPILER_ID="${CMAKE_CXX_COMPILER_ID} ${CMAKE_CXX_COMPILER_VERSION}"
  MODE_GIT_COMMIT="${MODE_GIT_COMMIT}")
# -ffp-contract=off: no implicit a * b + c fusion, so the int8 dot kernels' scaling epilogue gives
# the same bits on every ISA as its scalar reference (the FMA kernels fuse explicitly).
target_compile_options(mode_kernels PRIVATE -Wall -Wextra -ffp-contract=off)
# GCC 12's avx512fintrin.h initialises its undefined vectors from themselves (__Y = __Y), which
# -Wmaybe-uninitialized reports at every widening load; the warning is about the header.
set_source_files_properties(csrc/kernels/microkernel_avx512.cpp
  csrc/kernels/microkernel_avx512_dot.cpp csrc/kernels/microkernel_amx.cpp
  csrc/kernels/microkernel_prepare.cpp PROPERTIES
  COMPILE_OPTIONS "-Wno-maybe-uninitialized;-Wno-uninitialized")

if(MODE_BUILD_PYTHON)
  execute_process(COMMAND "${Python_EXECUTABLE}" -c "import pybind11; print(pybind11.get_cmake_dir())"
    OUTPUT_VARIABLE MODE_PYBIND11_DIR OUTPUT_STRIP_TRAILING_WHITESPACE)
  find_package(pybind11 CONFIG REQUIRED HINTS "${MODE_PYBIND11_DIR}")
  pybind11_add_module(_C MODULE csrc/bindings.cpp)
  target_link_libraries(_C PRIVATE mode_kernels)
  install(TARGETS _C LIBRARY DESTINATION mode)
endif()

option(MODE_REQUIRE_EMULATED "Fail the configure step when SIMDe is missing (CI)" OFF)
if(MODE_BUILD_TESTS)
  enable_testing()
  add_executable(test_kernels cpp_tests/test_kernels.cpp)
  target_link_libraries(test_kernels PRIVATE mode_kernels)
  add_test(NAME kernels COMMAND test_kernels)
  add_executable(test_cached_block cpp_tests/test_cached_block.cpp)
  target_link_libraries(test_cached_block PRIVATE mode_kernels)
  add_test(NAME cached_block COMMAND test_cached_block)
  add_executable(test_dot_kernels cpp_tests/test_dot_kernels.cpp)
  target_link_libraries(test_dot_kernels PRIVATE mode_kernels)
  add_test(NAME dot_kernels COMMAND test_dot_kernels)
  add_executable(test_safety cpp_tests/test_safety.cpp)
  target_link_libraries(test_safety PRIVATE mode_kernels)
  add_test(NAME safety COMMAND test_safety)
  # The AVX-512 and AMX sources once more, against SIMDe and a tile model, so their logic is
  # tested on CPUs without those instructions (Debian: apt-get install libsimde-dev).
  find_path(MODE_SIMDE_INCLUDE simde/x86/avx512.h)
  if(MODE_SIMDE_INCLUDE)
    add_executable(test_emulated cpp_tests/test_emulated.cpp csrc/kernels/microkernel_generic.cpp
      csrc/kernels/microkernel_avx512.cpp csrc/kernels/microkernel_avx512_dot.cpp
      csrc/kernels/microkernel_amx.cpp)
    target_include_directories(test_emulated PRIVATE csrc ${MODE_SIMDE_INCLUDE})
    # Its own namespace: the emulated kernels never meet the real ones.
    target_compile_definitions(test_emulated PRIVATE MODE_EMULATED mode=mode_emu)
    target_compile_options(test_emulated PRIVATE -ffp-contract=off -Wno-uninitialized)
    add_test(NAME emulated COMMAND test_emulated)
  elseif(MODE_REQUIRE_EMULATED)
    message(FATAL_ERROR "SIMDe not found and MODE_REQUIRE_EMULATED is on (CI): the emulated "
                        "AVX-512/AMX kernel test must run (apt-get install libsimde-dev)")
  else()
    message(WARNING "SIMDe not found: the emulated AVX-512/AMX kernel test is not built "
                    "(apt-get install libsimde-dev)")
  endif()
endif()
