# arm-none-eabi.cmake - CMake toolchain file for the STM32F405 port (GNU Arm Embedded, bare metal).
#
#   cmake -S firmware -B build/stm32 -DCMAKE_TOOLCHAIN_FILE=firmware/cmake/arm-none-eabi.cmake -DMFLC_PORT=stm32f405
#
# -mfloat-abi=soft: the control core is integer-only (Q16.16 / Q3.12), so the FPU buys nothing; soft
# float means no FPU enable in start-up, no lazy FP context stacking on interrupts (shorter, fixed
# interrupt latency), and any stray float operation shows up as an __aeabi_f*/d* call in the map file
# (the build warns about them; MFLC_FORBID_FLOAT=ON makes it an error).
set(CMAKE_SYSTEM_NAME Generic)
set(CMAKE_SYSTEM_PROCESSOR arm)

set(MFLC_TOOLCHAIN_PREFIX "arm-none-eabi-" CACHE STRING "cross tool prefix")
find_program(CMAKE_C_COMPILER ${MFLC_TOOLCHAIN_PREFIX}gcc REQUIRED)
find_program(CMAKE_ASM_COMPILER ${MFLC_TOOLCHAIN_PREFIX}gcc REQUIRED)
find_program(CMAKE_OBJCOPY ${MFLC_TOOLCHAIN_PREFIX}objcopy REQUIRED)
find_program(CMAKE_SIZE ${MFLC_TOOLCHAIN_PREFIX}size REQUIRED)
find_program(CMAKE_NM ${MFLC_TOOLCHAIN_PREFIX}nm REQUIRED)

# No host libraries to find, no executables to run in try_compile.
set(CMAKE_TRY_COMPILE_TARGET_TYPE STATIC_LIBRARY)
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE ONLY)

set(MFLC_CPU_FLAGS "-mcpu=cortex-m4 -mthumb -mfloat-abi=soft")
set(CMAKE_C_FLAGS_INIT "${MFLC_CPU_FLAGS}")
set(CMAKE_ASM_FLAGS_INIT "${MFLC_CPU_FLAGS}")
set(CMAKE_EXE_LINKER_FLAGS_INIT "${MFLC_CPU_FLAGS}")

if(NOT DEFINED MFLC_PORT)
  set(MFLC_PORT stm32f405 CACHE STRING "port: posix or stm32f405")
endif()
