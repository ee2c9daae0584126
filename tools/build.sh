#!/usr/bin/env bash
# Builds the firmware: the native port with its C unit tests under ASan+UBSan (build/native), the same
# native firmware without sanitizers for speed (build/native-release), the STM32F405 image of the QEMU
# board (build/stm32, board netduinoplus2) and the application images of the other boards
# (build/stm32-<board>: firmware/boards/*.toml), plus the libFuzzer target (build/fuzz) when clang is there.
set -euo pipefail
cd "$(dirname "$0")/.."
gen=()
command -v ninja >/dev/null && gen=(-G Ninja)
jobs=${MFLC_JOBS:-2}

cmake -S firmware -B build/native "${gen[@]}" -DMFLC_PORT=posix -DMFLC_SANITIZE=ON >/dev/null
cmake --build build/native -j "$jobs"

cmake -S firmware -B build/native-release "${gen[@]}" -DMFLC_PORT=posix -DMFLC_BUILD_TESTS=OFF >/dev/null
cmake --build build/native-release -j "$jobs"

cmake -S firmware -B build/stm32 "${gen[@]}" -DCMAKE_TOOLCHAIN_FILE=firmware/cmake/arm-none-eabi.cmake \
      -DMFLC_PORT=stm32f405 -DMFLC_BOARD=netduinoplus2 -DMFLC_FORBID_FLOAT=ON >/dev/null
cmake --build build/stm32 -j "$jobs"

# the real boards' application images (what tools/flash.py builds): they must build, fit, and reach their
# clock-error state in QEMU (tests/python/test_board_recovery.py)
for toml in firmware/boards/*.toml; do
  board=$(basename "$toml" .toml)
  [ "$board" = netduinoplus2 ] && continue
  cmake -S firmware -B "build/stm32-$board" "${gen[@]}" -DCMAKE_TOOLCHAIN_FILE=firmware/cmake/arm-none-eabi.cmake \
        -DMFLC_PORT=stm32f405 -DMFLC_BOARD="$board" -DMFLC_FORBID_FLOAT=ON >/dev/null
  cmake --build "build/stm32-$board" -j "$jobs" --target mflc_fw >/dev/null
  echo "build: $board in build/stm32-$board ($(arm-none-eabi-size "build/stm32-$board/mflc_fw.elf" | awk 'NR==2 {print $1 + $2}') B of flash)"
  # the bxCAN image where the board file names a crystal and CAN1 pins (firmware/CMakeLists.txt)
  if cmake --build "build/stm32-$board" --target help 2>/dev/null | grep -qw mflc_fw_can; then
    cmake --build "build/stm32-$board" -j "$jobs" --target mflc_fw_can >/dev/null
    echo "build: $board CAN image build/stm32-$board/mflc_fw_can.elf ($(arm-none-eabi-size "build/stm32-$board/mflc_fw_can.elf" | awk 'NR==2 {print $1 + $2}') B of flash)"
  fi
done

# TCG plugin counting guest instructions (bench/insn_per_tick.py); QEMU loads it with -plugin
if command -v gcc >/dev/null; then
  mkdir -p build/tools
  gcc -shared -fPIC -O2 -Wall -Wextra -Werror -o build/tools/libqemu_insn.so tools/qemu_insn_plugin.c
fi

if command -v clang >/dev/null; then
  mkdir -p build/fuzz
  clang -std=c11 -g -O1 -fsanitize=fuzzer,address,undefined -Ifirmware/core/proto \
        tests/fuzz/fuzz_proto.c firmware/core/proto/frame.c firmware/core/proto/mflc_msgs.c -o build/fuzz/fuzz_proto
  # the application layer (frame feed, handshake, parameters, table transfers, ticks) on a fake port
  app_src=$(ls firmware/app/*.c | grep -v selftest.c)
  # shellcheck disable=SC2086
  clang -std=c11 -g -O1 -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=undefined -DMFLC_PORT_POSIX=1 -Ifirmware/port -Ifirmware/app \
        -Ifirmware/core -Ifirmware/core/proto -Itests/c/app tests/fuzz/fuzz_app.c tests/c/app/fake_port.c $app_src \
        firmware/core/*.c firmware/core/proto/frame.c firmware/core/proto/mflc_msgs.c firmware/core/proto/can.c \
        firmware/core/proto/slcan.c -o build/fuzz/fuzz_app
fi
# the plants' inner loops for the simulator (hil_sim/plants/native.py; the same bits as their Python code:
# no fused multiply-adds, libm's sin and cos as Python's math module calls them)
cc -std=c11 -O2 -fPIC -shared -ffp-contract=off -fno-builtin -Wall -Wextra -Werror \
   -o build/native-release/libmflc_plants.so hil_sim/plants/native.c -lm
# randomly corrupted frames into the deframer, optimised (bench/corrupt_frames.py runs 10^7)
mkdir -p build/tools
cc -std=c11 -O2 -Wall -Wextra -Werror -Ifirmware/core/proto tests/c/proto/corrupt_frames.c \
   firmware/core/proto/frame.c firmware/core/proto/mflc_msgs.c -o build/tools/corrupt_frames
echo "build: native (sanitized) in build/native, native release in build/native-release, STM32F405 image (QEMU board) in build/stm32"
