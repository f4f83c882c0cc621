#!/usr/bin/env bash
# Builds that never SIGILL: only the per-ISA kernel objects may hold AVX/AVX2/AVX-512/AMX
# instructions (each function there carries its own target attribute and runs only after the
# run-time dispatch checked the CPU). Every other object of mode_kernels must be plain x86-64:
# no VEX/EVEX-encoded instruction (a mnemonic starting with "v"), no ymm/zmm/tmm register, no
# opmask; the AVX2 objects hold no AVX-512 or AMX instruction. Usage: .ci/check_isa_objects.sh <cmake build dir>
set -euo pipefail
dir="${1:?build directory}"
mapfile -t objs < <(find "$dir/CMakeFiles/mode_kernels.dir" -name "*.o" | sort)
[ "${#objs[@]}" -gt 0 ] || { echo "no mode_kernels objects under $dir"; exit 1; }
bad=0
for o in "${objs[@]}"; do
  case "$(basename "$o")" in
    microkernel_avx2.cpp.o|microkernel_avx2_dot.cpp.o)
      # Run on AVX2-only CPUs (an EPYC of this project's): no EVEX, zmm or opmask either.
      hits=$(objdump -d --no-show-raw-insn "$o" | grep -cP '%(zmm|tmm)[0-9]|%k[0-7]\b|\{evex\}' || true)
      if [ "$hits" != "0" ]; then
        echo "ISA LEAK     $(basename "$o"): $hits AVX-512/AMX instructions in an AVX2 object"; bad=1
      else
        echo "avx2 ok      $(basename "$o")"
      fi
      continue ;;
    microkernel_avx512.cpp.o|microkernel_avx512_dot.cpp.o|microkernel_amx.cpp.o|microkernel_prepare.cpp.o)
      echo "isa object   $(basename "$o")"; continue ;;
  esac
  hits=$(objdump -d --no-show-raw-insn "$o" |
         grep -cP '^\s+[0-9a-f]+:\s+v[a-z]|%(ymm|zmm|tmm)[0-9]|%k[0-7]\b' || true)
  if [ "$hits" != "0" ]; then
    echo "ISA LEAK     $(basename "$o"): $hits AVX/AVX-512/AMX instructions in a baseline object"
    objdump -d --no-show-raw-insn "$o" | grep -P '^\s+[0-9a-f]+:\s+v[a-z]|%(ymm|zmm|tmm)[0-9]' | head -5
    bad=1
  else
    echo "baseline ok  $(basename "$o")"
  fi
done
exit $bad
