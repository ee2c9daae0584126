# firmware/CMakeLists.txt - builds the firmware for one port, plus the core and its host tests.
#
#   native: cmake -S firmware -B build/native -DMFLC_PORT=posix && cmake --build build/native
#   board:  cmake -S firmware -B build/stm32 -DCMAKE_TOOLCHAIN_FILE=firmware/cmake/arm-none-eabi.cmake \
#                 -DMFLC_PORT=stm32f405 && cmake --build build/stm32
#
# Targets: mflc_fw (the application: firmware/app/*.c, or the port self-test until app.c exists) and
# mflc_selftest (always the port self-test, firmware/app/selftest.c, used by tests/python/test_ports.py).
# On stm32f405 both are .elf files with a .bin, a .hex and a .map beside them, for the board named by
# MFLC_BOARD (firmware/boards/<board>.toml, turned into mflc_board.h by tools/boardgen.py).
cmake_minimum_required(VERSION 3.25)

# CMake resolves a relative toolchain path against the build and source trees only; accept the
# repository-root-relative spelling (firmware/cmake/arm-none-eabi.cmake) used throughout the docs.
if(DEFINED CMAKE_TOOLCHAIN_FILE AND NOT IS_ABSOLUTE "${CMAKE_TOOLCHAIN_FILE}")
  foreach(_base "${CMAKE_CURRENT_SOURCE_DIR}/.." "$ENV{PWD}")
    if(NOT EXISTS "${CMAKE_BINARY_DIR}/${CMAKE_TOOLCHAIN_FILE}"
       AND NOT EXISTS "${CMAKE_CURRENT_SOURCE_DIR}/${CMAKE_TOOLCHAIN_FILE}"
       AND EXISTS "${_base}/${CMAKE_TOOLCHAIN_FILE}")
      get_filename_component(_tc "${_base}/${CMAKE_TOOLCHAIN_FILE}" ABSOLUTE)
      set(CMAKE_TOOLCHAIN_FILE "${_tc}" CACHE FILEPATH "toolchain file" FORCE)
      break()
    endif()
  endforeach()
endif()

project(mflc_firmware LANGUAGES C)

if(NOT DEFINED MFLC_PORT)
  if(CMAKE_CROSSCOMPILING)
    set(MFLC_PORT stm32f405)
  else()
    set(MFLC_PORT posix)
  endif()
endif()
set(MFLC_PORT "${MFLC_PORT}" CACHE STRING "port to build: posix or stm32f405" FORCE)
set_property(CACHE MFLC_PORT PROPERTY STRINGS posix stm32f405)
if(NOT MFLC_PORT MATCHES "^(posix|stm32f405)$")
  message(FATAL_ERROR "unknown MFLC_PORT '${MFLC_PORT}': use posix or stm32f405 (see firmware/port/README.md)")
endif()
if(MFLC_PORT STREQUAL "stm32f405" AND NOT CMAKE_C_COMPILER_ID STREQUAL "GNU")
  message(FATAL_ERROR "MFLC_PORT=stm32f405 needs -DCMAKE_TOOLCHAIN_FILE=firmware/cmake/arm-none-eabi.cmake")
endif()
if(MFLC_PORT STREQUAL "posix" AND CMAKE_CROSSCOMPILING)
  message(FATAL_ERROR "MFLC_PORT=posix is a host build: drop the cross toolchain file")
endif()

if(MFLC_PORT STREQUAL "posix")
  set(_tests_default ON)
else()
  set(_tests_default OFF)
endif()
option(MFLC_BUILD_TESTS "build the host C unit tests (tests/c), posix port only" ${_tests_default})
option(MFLC_SANITIZE "build with AddressSanitizer + UndefinedBehaviorSanitizer (posix port)" OFF)
option(MFLC_STM32_CCM "stm32f405: put MFLC_CCM objects in the 64 KB CCM (board-only image: QEMU has no CCM)" OFF)
option(MFLC_FORBID_FLOAT "fail the stm32f405 link if the image calls soft-float helpers" OFF)
set(MFLC_BOARD netduinoplus2 CACHE STRING "stm32f405: board file firmware/boards/<board>.toml (or a path to one)")
set(MFLC_UART_BAUD "" CACHE STRING "stm32f405: link baud rate instead of the board file's (ignored by QEMU)")

set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

# Same warnings for every target below (core, app, port, tests).
add_compile_options(-Wall -Wextra -Werror)
set(MFLC_OPT size CACHE STRING "stm32f405: size (-Os, the link path at -O2: a 32 KiB image) or speed (-O2 everywhere)")
set_property(CACHE MFLC_OPT PROPERTY STRINGS size speed)
if(NOT MFLC_OPT MATCHES "^(size|speed)$")
  message(FATAL_ERROR "MFLC_OPT must be size or speed, not '${MFLC_OPT}'")
endif()
set(MFLC_SIZE_OPT OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  # no NDEBUG: host tests keep their asserts
  if(MFLC_PORT STREQUAL "stm32f405" AND MFLC_OPT STREQUAL "size")
    # -Os: 41 -> 32 KB of flash; the code that runs per link byte (port, codec, memcpy) is -O2 below.
    # -flto: protocol v2 took the image to 36.3 KB; link-time optimisation across the units gives back 1.7 KB
    # and ~200 instructions per tick (calls between app, codec and port inlined); GCC keeps each unit's -O
    # level per function through LTO.
    add_compile_options(-Os -g -flto)
    add_link_options(-flto)
    set(MFLC_SIZE_OPT ON)
  else()
    add_compile_options(-O2 -g)
  endif()
endif()

set(MFLC_FW_DIR ${CMAKE_CURRENT_SOURCE_DIR})
get_filename_component(MFLC_REPO_DIR ${CMAKE_CURRENT_SOURCE_DIR}/.. ABSOLUTE)
set(MFLC_FIRMWARE_DIR ${MFLC_FW_DIR}) # the name tests/c uses

if(MFLC_PORT STREQUAL "posix")
  add_compile_definitions(MFLC_PORT_POSIX=1)
  set(CMAKE_POSITION_INDEPENDENT_CODE ON) # the core also links into the in-process library (mflc_fw_inproc)
  if(MFLC_SANITIZE)
    add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=all)
    add_link_options(-fsanitize=address,undefined)
  endif()
else()
  if(MFLC_SANITIZE)
    message(FATAL_ERROR "MFLC_SANITIZE needs the posix port")
  endif()
  add_compile_definitions(MFLC_PORT_STM32F405=1)
  # the image's codec (tools/protogen.py): encoders of what the firmware sends, decoders of what it receives,
  # no message or parameter names; every translation unit sees it (it changes two table layouts)
  add_compile_definitions(MFLC_CODEC_FIRMWARE=1)
  add_compile_options(-ffunction-sections -fdata-sections -fno-common)
endif()

# port.h and port_attr.h are visible to everything (the core uses MFLC_CCM from port_attr.h).
include_directories(${MFLC_FW_DIR}/port)

# ---- core (written separately; optional until it exists) ----
if(EXISTS ${MFLC_FW_DIR}/core/CMakeLists.txt)
  add_subdirectory(core)
  set(MFLC_HAVE_CORE ON)
  if(MFLC_PORT STREQUAL "stm32f405" AND TARGET mflc_proto)
    if(MFLC_SIZE_OPT)
      target_compile_options(mflc_proto PRIVATE -O2)
      set_source_files_properties(${MFLC_FW_DIR}/core/proto/mflc_msgs.c TARGET_DIRECTORY mflc_proto PROPERTIES COMPILE_OPTIONS "-Os")
    endif()
  endif()
else()
  message(STATUS "mflc: firmware/core/CMakeLists.txt not found, building without mflc_core")
  set(MFLC_HAVE_CORE OFF)
endif()

# ---- the application ----
if(NOT DEFINED MFLC_APP_SOURCES)
  file(GLOB _app_sources CONFIGURE_DEPENDS ${MFLC_FW_DIR}/app/*.c)
  list(FILTER _app_sources EXCLUDE REGEX "/selftest\\.c$")
  if(EXISTS ${MFLC_FW_DIR}/app/app.c AND _app_sources)
    set(MFLC_APP_SOURCES ${_app_sources})
  else()
    set(MFLC_APP_SOURCES ${MFLC_FW_DIR}/app/selftest.c)
  endif()
endif()
# ---- which designs the application image carries (each drops its design_*.c; the core's control code goes
# with it through --gc-sections) ----
set(MFLC_DESIGNS "D1;D2_LEAN;D2_DRONE;D3" CACHE STRING "designs built into mflc_fw: any of D1 D2_LEAN D2_DRONE D3")
set(_design_files D1 design_d1 D2_LEAN design_d2_lean D2_DRONE design_d2_drone D3 design_d3)
set(MFLC_DESIGN_DEFS "")
foreach(_d ${MFLC_DESIGNS})
  if(NOT _d MATCHES "^(D1|D2_LEAN|D2_DRONE|D3)$")
    message(FATAL_ERROR "MFLC_DESIGNS: unknown design '${_d}' (use D1, D2_LEAN, D2_DRONE, D3)")
  endif()
  list(APPEND MFLC_DESIGN_DEFS MFLC_WITH_${_d}=1)
endforeach()
if(NOT MFLC_DESIGN_DEFS)
  message(FATAL_ERROR "MFLC_DESIGNS is empty")
endif()
list(LENGTH _design_files _n)
math(EXPR _n "${_n} - 1")
foreach(_i RANGE 0 ${_n} 2)
  math(EXPR _j "${_i} + 1")
  list(GET _design_files ${_i} _d)
  list(GET _design_files ${_j} _f)
  if(NOT _d IN_LIST MFLC_DESIGNS)
    list(FILTER MFLC_APP_SOURCES EXCLUDE REGEX "/${_f}\\.c$")
  endif()
endforeach()
message(STATUS "mflc: port ${MFLC_PORT}, designs ${MFLC_DESIGNS}, app sources: ${MFLC_APP_SOURCES}")

# ---- the board (stm32f405): firmware/boards/<board>.toml -> generated/mflc_board.h ----
if(MFLC_PORT STREQUAL "stm32f405")
  find_package(Python3 3.11 REQUIRED COMPONENTS Interpreter)
  if(MFLC_BOARD MATCHES "[/.]")
    get_filename_component(MFLC_BOARD_FILE "${MFLC_BOARD}" ABSOLUTE)
  else()
    set(MFLC_BOARD_FILE ${MFLC_FW_DIR}/boards/${MFLC_BOARD}.toml)
  endif()
  set(MFLC_BOARD_H ${CMAKE_BINARY_DIR}/generated/mflc_board.h)
  set(_boardgen ${Python3_EXECUTABLE} ${MFLC_REPO_DIR}/tools/boardgen.py ${MFLC_BOARD_FILE} --out ${MFLC_BOARD_H})
  if(MFLC_UART_BAUD)
    list(APPEND _boardgen --baud ${MFLC_UART_BAUD})
  endif()
  # at configure time (a bad board file fails here, with the field named) and whenever the file changes
  execute_process(COMMAND ${_boardgen} RESULT_VARIABLE _rc ERROR_VARIABLE _err)
  if(NOT _rc EQUAL 0)
    message(FATAL_ERROR "board ${MFLC_BOARD}: ${_err}")
  endif()
  add_custom_command(OUTPUT ${MFLC_BOARD_H} COMMAND ${_boardgen}
    DEPENDS ${MFLC_BOARD_FILE} ${MFLC_REPO_DIR}/tools/boardgen.py VERBATIM)
  add_custom_target(mflc_board_h DEPENDS ${MFLC_BOARD_H})
  message(STATUS "mflc: board ${MFLC_BOARD} (${MFLC_BOARD_FILE})")
endif()

# ---- the port: an object library, so the vector table is never dropped by the linker ----
if(MFLC_PORT STREQUAL "posix")
  add_library(mflc_port OBJECT port/posix/port_posix.c port/common/slcan_link.c)
  target_include_directories(mflc_port PRIVATE ${MFLC_FW_DIR}/port/common ${MFLC_FW_DIR}/core/proto)
else()
  add_library(mflc_port OBJECT
    port/stm32f405/startup.c
    port/stm32f405/port_stm32f405.c
    port/stm32f405/link_usart.c
    port/stm32f405/semihost.c
    port/stm32f405/libc_min.c)
  add_dependencies(mflc_port mflc_board_h)
  if(MFLC_SIZE_OPT)
    target_compile_options(mflc_port PRIVATE -O2) # interrupts, rings, idle loop, memcpy: per byte
    # ... but the start-up, clock, reset-record and report code of port_stm32f405.c runs once: -Os (its per-tick
    # functions, port_idle and port_tick_due, are a few instructions either way)
    set_source_files_properties(port/stm32f405/port_stm32f405.c port/stm32f405/startup.c PROPERTIES COMPILE_OPTIONS "-Os")
  endif()
  # the port sends its clock-error TEXT through the codec (core/proto)
  target_include_directories(mflc_port PRIVATE ${CMAKE_BINARY_DIR}/generated ${MFLC_FW_DIR}/core/proto)
  # the loops in libc_min.c must stay loops (GCC would turn them into calls to memcpy/memset)
  set_source_files_properties(port/stm32f405/libc_min.c PROPERTIES
    COMPILE_OPTIONS "-fno-tree-loop-distribute-patterns;-fno-strict-aliasing")
  # the QEMU test image's port: the link through semihosting instead of the USART (port/stm32f405/link_semihost.c)
  if(MFLC_BOARD STREQUAL "netduinoplus2")
    add_library(mflc_port_semihost OBJECT
      port/stm32f405/startup.c
      port/stm32f405/port_stm32f405.c
      port/stm32f405/link_semihost.c
      port/stm32f405/semihost.c
      port/stm32f405/libc_min.c)
    add_dependencies(mflc_port_semihost mflc_board_h)
    target_compile_definitions(mflc_port_semihost PRIVATE MFLC_LINK_SEMIHOST=1)
    target_include_directories(mflc_port_semihost PRIVATE ${CMAKE_BINARY_DIR}/generated ${MFLC_FW_DIR}/core/proto)
    if(MFLC_SIZE_OPT)
      target_compile_options(mflc_port_semihost PRIVATE -O2)
    endif()
  endif()
  if(MFLC_STM32_CCM)
    set(MFLC_LDSCRIPT ${MFLC_FW_DIR}/port/stm32f405/stm32f405_ccm.ld)
  else()
    set(MFLC_LDSCRIPT ${MFLC_FW_DIR}/port/stm32f405/stm32f405.ld)
  endif()
endif()

# mflc_add_firmware(<name> <sources...>): one firmware image = port + app sources + core.
# The port objects are mflc_port's, or those of the library named by MFLC_PORT_OBJECTS where the caller sets it.
function(mflc_add_firmware name)
  if(NOT MFLC_PORT_OBJECTS)
    set(MFLC_PORT_OBJECTS mflc_port)
  endif()
  add_executable(${name} ${ARGN} $<TARGET_OBJECTS:${MFLC_PORT_OBJECTS}>)
  target_include_directories(${name} PRIVATE ${MFLC_FW_DIR}/app)
  if(MFLC_HAVE_CORE)
    target_link_libraries(${name} PRIVATE mflc_core)
  endif()
  if(MFLC_PORT STREQUAL "stm32f405")
    set_target_properties(${name} PROPERTIES SUFFIX ".elf" LINK_DEPENDS
      "${MFLC_LDSCRIPT};${MFLC_FW_DIR}/port/stm32f405/stm32f405_memory.ld;${MFLC_FW_DIR}/port/stm32f405/stm32f405_sections.ld")
    # -nostdlib: no newlib at all; libc_min.c provides memcpy/memmove/memset/memcmp, libgcc the
    # 64-bit division helpers.
    target_link_options(${name} PRIVATE -nostdlib -L${MFLC_FW_DIR}/port/stm32f405 -T${MFLC_LDSCRIPT} -Wl,--gc-sections
      -Wl,-Map=${CMAKE_CURRENT_BINARY_DIR}/${name}.map -Wl,--print-memory-usage -Wl,--no-warn-rwx-segments)
    target_link_libraries(${name} PRIVATE gcc)
    if(MFLC_FORBID_FLOAT)
      set(_float_fatal 1)
    else()
      set(_float_fatal 0)
    endif()
    add_custom_command(TARGET ${name} POST_BUILD
      COMMAND ${CMAKE_OBJCOPY} -O binary $<TARGET_FILE:${name}> ${CMAKE_CURRENT_BINARY_DIR}/${name}.bin
      COMMAND ${CMAKE_OBJCOPY} -O ihex $<TARGET_FILE:${name}> ${CMAKE_CURRENT_BINARY_DIR}/${name}.hex
      COMMAND ${CMAKE_SIZE} $<TARGET_FILE:${name}>
      COMMAND ${CMAKE_COMMAND} -DNM=${CMAKE_NM} -DELF=$<TARGET_FILE:${name}> -DFATAL=${_float_fatal}
              -P ${MFLC_FW_DIR}/cmake/check_no_float.cmake
      BYPRODUCTS ${CMAKE_CURRENT_BINARY_DIR}/${name}.bin ${CMAKE_CURRENT_BINARY_DIR}/${name}.hex
                 ${CMAKE_CURRENT_BINARY_DIR}/${name}.map
      VERBATIM)
  endif()
endfunction()

if(MFLC_PORT STREQUAL "posix")
  # one binary: --bus serial | slcan chooses the link at start
  mflc_add_firmware(mflc_fw ${MFLC_APP_SOURCES})
  target_compile_definitions(mflc_fw PRIVATE ${MFLC_DESIGN_DEFS})
  mflc_add_firmware(mflc_selftest ${MFLC_FW_DIR}/app/selftest.c)
else()
  # one image per link (the build option is the image): the board's USART with COBS frames, the same USART as
  # an SLCAN CAN bus (QEMU, a USB-serial cable), and bxCAN CAN1 (a board with a crystal and a transceiver on the
  # board file's [can] pins; see port/stm32f405/bxcan.c)
  set(_slcan ${MFLC_FW_DIR}/port/stm32f405/link_slcan.c ${MFLC_FW_DIR}/port/common/slcan_link.c)
  set(MFLC_CAN_BITRATE 1000000 CACHE STRING "stm32f405 CAN image: CAN bit rate (1000000 or 500000)")
  set(MFLC_CAN_NODE 1 CACHE STRING "CAN node of the SLCAN and CAN images (1..7)")
  mflc_add_firmware(mflc_fw ${MFLC_APP_SOURCES} ${MFLC_FW_DIR}/port/stm32f405/link_serial.c)
  target_compile_definitions(mflc_fw PRIVATE ${MFLC_DESIGN_DEFS} MFLC_APP_CAN=0) # serial only: no CAN layer
  mflc_add_firmware(mflc_fw_slcan ${MFLC_APP_SOURCES} ${_slcan})
  target_include_directories(mflc_fw_slcan PRIVATE ${MFLC_FW_DIR}/port/common ${MFLC_FW_DIR}/core/proto)
  target_compile_definitions(mflc_fw_slcan PRIVATE ${MFLC_DESIGN_DEFS} MFLC_CAN_NODE=${MFLC_CAN_NODE}u)
  # bxCAN needs the crystal's accuracy (the HSI's +-1 % is outside CAN's oscillator tolerance) and CAN1 pins:
  # the CAN image is built for boards whose file names both
  file(STRINGS ${MFLC_BOARD_H} _hse REGEX "^#define MFLC_BOARD_HSE_HZ [1-9]")
  file(STRINGS ${MFLC_BOARD_H} _can1 REGEX "^#define MFLC_CAN_UNIT 1$")
  if(_hse AND _can1)
    mflc_add_firmware(mflc_fw_can ${MFLC_APP_SOURCES} ${MFLC_FW_DIR}/port/stm32f405/bxcan.c
                      ${MFLC_FW_DIR}/port/stm32f405/bxcan_timing.c)
    add_dependencies(mflc_fw_can mflc_board_h)
    target_include_directories(mflc_fw_can PRIVATE ${CMAKE_BINARY_DIR}/generated ${MFLC_FW_DIR}/port/stm32f405)
    target_compile_definitions(mflc_fw_can PRIVATE ${MFLC_DESIGN_DEFS} MFLC_CAN_BITRATE=${MFLC_CAN_BITRATE}u
                               MFLC_CAN_NODE=${MFLC_CAN_NODE}u)
  else()
    message(STATUS "mflc: no CAN image (mflc_fw_can) for board ${MFLC_BOARD}: it needs hse_hz and CAN1 pins in [can]")
  endif()
  mflc_add_firmware(mflc_selftest ${MFLC_FW_DIR}/app/selftest.c ${MFLC_FW_DIR}/port/stm32f405/link_serial.c)
  if(TARGET mflc_port_semihost)
    # QEMU only, for tests and benchmarks: mflc_fw's application with the link through semihosting (connection
    # qemu-semihost; port/stm32f405/link_semihost.c says why)
    set(MFLC_PORT_OBJECTS mflc_port_semihost)
    mflc_add_firmware(mflc_fw_semihost ${MFLC_APP_SOURCES} ${MFLC_FW_DIR}/port/stm32f405/link_serial.c)
    target_compile_definitions(mflc_fw_semihost PRIVATE ${MFLC_DESIGN_DEFS} MFLC_APP_CAN=0)
    unset(MFLC_PORT_OBJECTS)
  endif()
endif()

# ---- the same application as a shared library inside the host process (connection "inproc",
# port/inproc/port_inproc.c): posix builds without sanitizers (a sanitized .so cannot load into Python) ----
if(MFLC_PORT STREQUAL "posix" AND NOT MFLC_SANITIZE AND MFLC_HAVE_CORE AND EXISTS ${MFLC_FW_DIR}/app/app.c)
  add_library(mflc_fw_inproc SHARED ${MFLC_APP_SOURCES} port/inproc/port_inproc.c)
  target_include_directories(mflc_fw_inproc PRIVATE ${MFLC_FW_DIR}/app)
  target_link_libraries(mflc_fw_inproc PRIVATE mflc_core)
  set_target_properties(mflc_fw_inproc PROPERTIES C_VISIBILITY_PRESET hidden)
  target_link_options(mflc_fw_inproc PRIVATE -Wl,--exclude-libs,ALL) # only the mflc_inproc_* API
endif()

# ---- host C unit tests (tests/c at the repository root) ----
if(MFLC_BUILD_TESTS)
  if(NOT MFLC_PORT STREQUAL "posix")
    message(FATAL_ERROR "MFLC_BUILD_TESTS needs the posix port")
  endif()
  enable_testing()
  if(EXISTS ${MFLC_REPO_DIR}/tests/c/CMakeLists.txt)
    add_subdirectory(${MFLC_REPO_DIR}/tests/c ${CMAKE_BINARY_DIR}/tests/c)
  else()
    message(STATUS "mflc: tests/c/CMakeLists.txt not found, no C unit tests")
  endif()
endif()
