# tests/c - host-built unit tests of the control core (firmware/core), one executable per module.
# Built from firmware/CMakeLists.txt (MFLC_BUILD_TESTS, posix port; MFLC_SANITIZE=ON for ASan+UBSan).
# Each prints "N passed, N failed" last and exits non-zero on any failure.
set(MFLC_CORE_TESTS
    test_fixp
    test_crc32
    test_pd
    test_discretise
    test_policy
    test_qtable
    test_control
    test_failsafe
)
find_library(MFLC_LIBM m)
foreach(t ${MFLC_CORE_TESTS})
    add_executable(${t} ${t}.c)
    target_include_directories(${t} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
    # tests may use M_PI and long double maths from the C library
    target_compile_definitions(${t} PRIVATE _DEFAULT_SOURCE)
    target_link_libraries(${t} PRIVATE mflc_core)
    if(MFLC_LIBM)
        target_link_libraries(${t} PRIVATE ${MFLC_LIBM})
    endif()
    add_test(NAME core_${t} COMMAND ${t})
endforeach()

# The STM32 CAN image's bit timing and clock plan (pure arithmetic, built for the host).
add_executable(test_bxcan_timing test_bxcan_timing.c ${MFLC_FIRMWARE_DIR}/port/stm32f405/bxcan_timing.c)
target_include_directories(test_bxcan_timing PRIVATE ${CMAKE_CURRENT_SOURCE_DIR} ${MFLC_FIRMWARE_DIR}/port/stm32f405)
add_test(NAME port_bxcan_timing COMMAND test_bxcan_timing)

# Protocol codec tests live in tests/c/proto (owned with firmware/core/proto).
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/proto/CMakeLists.txt)
    if(NOT DEFINED MFLC_FIRMWARE_DIR)
        get_filename_component(MFLC_FIRMWARE_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../../firmware ABSOLUTE)
    endif()
    if(NOT DEFINED MFLC_REPO_DIR)
        get_filename_component(MFLC_REPO_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../.. ABSOLUTE)
    endif()
    add_subdirectory(proto)
endif()

# The application layer (firmware/app) on a fake port: the protocol v2 state machine, host-built under the
# sanitizers. app.c's main loop (app_run) links against the fake port's stubs but is not run.
file(GLOB MFLC_APP_TEST_SOURCES ${MFLC_FIRMWARE_DIR}/app/*.c)
list(FILTER MFLC_APP_TEST_SOURCES EXCLUDE REGEX "/selftest\\.c$")
add_executable(test_app app/test_app.c app/fake_port.c ${MFLC_APP_TEST_SOURCES})
target_include_directories(test_app PRIVATE ${CMAKE_CURRENT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/app
                           ${MFLC_FIRMWARE_DIR}/app)
target_link_libraries(test_app PRIVATE mflc_core)
add_test(NAME app_test_app COMMAND test_app)

# Stand-alone build of the application fuzz harness: replays its committed corpus and runs seeded random inputs.
add_executable(fuzz_app_standalone ${MFLC_REPO_DIR}/tests/fuzz/fuzz_app.c app/fake_port.c ${MFLC_APP_TEST_SOURCES})
target_compile_definitions(fuzz_app_standalone PRIVATE MFLC_FUZZ_STANDALONE)
target_include_directories(fuzz_app_standalone PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/app ${MFLC_FIRMWARE_DIR}/app)
target_link_libraries(fuzz_app_standalone PRIVATE mflc_core)
file(GLOB MFLC_FUZZ_APP_CORPUS ${MFLC_REPO_DIR}/tests/fuzz/corpus_app/*)
add_test(NAME fuzz_app_replay COMMAND fuzz_app_standalone -n 3000 ${MFLC_FUZZ_APP_CORPUS})
