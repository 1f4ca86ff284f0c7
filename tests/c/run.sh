#!/usr/bin/env bash
# The real-time core alone, without Python: built with -Werror, then again under
# AddressSanitizer and UndefinedBehaviorSanitizer, and tests/c/test_loop.c and test_esc.c run on
# both builds.
#   bash tests/c/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
# every C file of the core except the CPython binding (module*.c)
src=$(find rt_ext -maxdepth 1 -name '*.c' ! -name 'module*.c' | sort | tr '\n' ' ')
# the same arithmetic flags as setup.py: the C test checks the numbers the extension computes
flags="-std=c11 -Wall -Wextra -Werror -Wno-missing-field-initializers -ffp-contract=off -fno-fast-math -Irt_ext"
# shellcheck disable=SC2086
gcc $flags -O2 tests/c/test_loop.c $src -lm -lpthread -o "$out/test_loop"
"$out/test_loop"
# shellcheck disable=SC2086
gcc $flags -O1 -g -fno-omit-frame-pointer -fsanitize=address,undefined -fno-sanitize-recover=all \
    tests/c/test_loop.c $src -lm -lpthread -o "$out/test_loop_san"
ASAN_OPTIONS=detect_leaks=1:abort_on_error=0 UBSAN_OPTIONS=print_stacktrace=1 "$out/test_loop_san"
# the EtherCAT slave emulation (ecat_esc*.c, ecat_emu*.c) against frames built from the standard
# shellcheck disable=SC2086
gcc $flags -O2 tests/c/test_esc.c $src -lm -lpthread -o "$out/test_esc" && "$out/test_esc"
# shellcheck disable=SC2086
gcc $flags -O1 -g -fno-omit-frame-pointer -fsanitize=address,undefined -fno-sanitize-recover=all \
    tests/c/test_esc.c $src -lm -lpthread -o "$out/test_esc_san"
ASAN_OPTIONS=detect_leaks=1:abort_on_error=0 UBSAN_OPTIONS=print_stacktrace=1 "$out/test_esc_san"
echo "C core: -Werror build and ASan+UBSan build clean, test_loop and test_esc passed on both"
